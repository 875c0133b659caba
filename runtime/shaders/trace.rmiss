#version 460
#extension GL_EXT_ray_tracing : require
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_buffer_reference_uvec2 : require
#include "common.glsl"

layout(location = 0) rayPayloadInEXT Payload payload;

void main() {
    payload.hit = 0u;
    payload.instance = 0xFFFFFFFFu;
    payload.custom_index = 0xFFFFFFFFu;
    payload.geometry = 0xFFFFFFFFu;
    payload.primitive = 0xFFFFFFFFu;
    payload.t = -1.0;
    payload.uv = vec2(0.0);
    payload.normal = vec3(0.0);
}
