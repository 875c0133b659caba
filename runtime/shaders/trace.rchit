#version 460
#extension GL_EXT_ray_tracing : require
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_buffer_reference_uvec2 : require
#extension GL_GOOGLE_include_directive : require
#include "hscene.glsl"
#include "common.glsl"

// The renderer's indirection, exactly: geometry record at custom index + geometry index, then
// the triangle's three local indices, then the vertices at a 56-byte stride from the record's
// vertex address (already offset to the mesh's first vertex).

layout(buffer_reference, std430, buffer_reference_align = 8) readonly buffer GeometryInfos {
    GeometryInfo g[];
};
layout(buffer_reference, std430, buffer_reference_align = 4) readonly buffer Floats { float f[]; };
layout(buffer_reference, std430, buffer_reference_align = 4) readonly buffer Uints { uint u[]; };

layout(location = 0) rayPayloadInEXT Payload payload;
hitAttributeEXT vec2 bary;

vec3 fetch3(Floats v, uint vertex, uint first) {
    uint b = vertex * VERTEX_FLOATS + first;
    return vec3(v.f[b], v.f[b + 1u], v.f[b + 2u]);
}

void main() {
    GeometryInfo gi =
        GeometryInfos(pc.geometry_info).g[gl_InstanceCustomIndexEXT + gl_GeometryIndexEXT];
    Uints idx = Uints(gi.index_address);
    Floats verts = Floats(gi.vertex_address);
    uint base = 3u * uint(gl_PrimitiveID);
    uint i0 = idx.u[base];
    uint i1 = idx.u[base + 1u];
    uint i2 = idx.u[base + 2u];
    float w = 1.0 - bary.x - bary.y;
    vec3 n = w * fetch3(verts, i0, VERTEX_NORMAL) + bary.x * fetch3(verts, i1, VERTEX_NORMAL)
        + bary.y * fetch3(verts, i2, VERTEX_NORMAL);
    if (dot(n, n) < 1e-20) {
        // Normals that cancel out: fall back to the geometric normal so the result is a unit vector.
        vec3 p0 = fetch3(verts, i0, VERTEX_POSITION);
        n = cross(fetch3(verts, i1, VERTEX_POSITION) - p0, fetch3(verts, i2, VERTEX_POSITION) - p0);
    }
    // Object to world for a normal: the transpose of the world-to-object linear part.
    vec3 nw = n * mat3(gl_WorldToObjectEXT);
    payload.hit = 1u;
    payload.instance = uint(gl_InstanceID);
    payload.custom_index = uint(gl_InstanceCustomIndexEXT);
    payload.geometry = uint(gl_GeometryIndexEXT);
    payload.primitive = uint(gl_PrimitiveID);
    payload.t = gl_HitTEXT;
    payload.uv = bary;
    payload.normal = dot(nw, nw) > 0.0 ? normalize(nw) : vec3(0.0);
}
