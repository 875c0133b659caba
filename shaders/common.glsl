// Shared declarations of the trace pipeline (raygen, closest-hit, miss).
// Every address is a uvec2 (low, high): GL_EXT_buffer_reference_uvec2 turns it into a reference
// without needing the shaderInt64 feature.

struct Payload {
    uint hit;
    uint instance;
    uint custom_index;
    uint geometry;
    uint primitive;
    float t;
    vec2 uv;
    vec3 normal;
};

// The GPU-side records below are runtime/format.py's dtypes of the same name (GeometryInfo:
// GEOMETRY_INFO_DTYPE, Push: PUSH_CONSTANTS_DTYPE; Ray and Hit in trace.rgen), member for member;
// tests/test_shader_records.py checks names, types and std430 offsets against them.

// A geometry's record, at gl_InstanceCustomIndexEXT + gl_GeometryIndexEXT.
struct GeometryInfo {
    uvec2 vertex_address;  // the mesh's first vertex
    uvec2 index_address;   // the mesh's first index
    uint material;
    uint pad;
};

layout(push_constant) uniform Push {
    uvec2 rays;           // Ray[count]
    uvec2 hits;           // Hit[count]
    uvec2 geometry_info;  // GeometryInfo[geometry count]
    uint count;
    uint width;           // launch width: ray index = y * width + x
} pc;

// The cooked vertex (runtime/format.py VERTEX_DTYPE) in floats: its stride and the first float
// of the position and of the normal.
const uint VERTEX_FLOATS = 14u;
const uint VERTEX_POSITION = 0u;
const uint VERTEX_NORMAL = 3u;
