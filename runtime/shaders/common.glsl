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

// The GPU-side records below are runtime/format.py's dtypes of the same name (Push:
// PUSH_CONSTANTS_DTYPE; Ray and Hit in trace.rgen; GeometryInfo and the vertex layout in the
// generated hscene.glsl), member for member; tests/test_shader_records.py checks names, types
// and std430 offsets against them.

layout(push_constant) uniform Push {
    uvec2 rays;           // Ray[count]
    uvec2 hits;           // Hit[count]
    uvec2 geometry_info;  // GeometryInfo[geometry count]
    uint count;
    uint width;           // launch width: ray index = y * width + x
} pc;
