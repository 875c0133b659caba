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

// Matches runtime.device's 24-byte record: {u64 vertex address, u64 index address, u32 material,
// u32 pad}. A shader finds a geometry's record at gl_InstanceCustomIndexEXT + gl_GeometryIndexEXT.
struct GeometryInfo {
    uvec2 vertices;
    uvec2 indices;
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

const uint VERTEX_FLOATS = 14u;  // 56-byte cooked vertex: position 0..2, normal 3..5, ...
