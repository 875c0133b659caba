#version 460
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_buffer_reference_uvec2 : require

// TLAS instances patched on the device: each record's group id (the low word of the field
// Vulkan reads as accelerationStructureReference) becomes that group's BLAS address. The host
// checked every group id against the group table before the table was copied here; the
// address table holds one (low, high) address per group. The push constants are
// runtime/format.py's TLAS_PATCH_PUSH_DTYPE (tests/test_shader_records.py checks them).

layout(local_size_x = 256) in;

layout(buffer_reference, std430, buffer_reference_align = 4) buffer Words { uint w[]; };

layout(push_constant) uniform PatchPush {
    uvec2 instances;      // TLAS_INSTANCE_DTYPE[instance_count], as 32-bit words
    uvec2 addresses;      // u64 BLAS address per group, as (low, high) words
    uint instance_count;
    uint stride_words;    // 32-bit words per instance record
    uint field_word;      // the group id's word within a record
    uint pad;
} pc;

void main() {
    uint i = (gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x) * 256u
        + gl_LocalInvocationID.x;
    if (i >= pc.instance_count) {
        return;
    }
    Words inst = Words(pc.instances);
    Words addr = Words(pc.addresses);
    uint k = i * pc.stride_words + pc.field_word;
    uint group = inst.w[k];
    inst.w[k] = addr.w[2u * group];
    inst.w[k + 1u] = addr.w[2u * group + 1u];
}
