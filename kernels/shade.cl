/* shade.cl: Blinn's bump mapping per pixel, in image space over the visibility buffer.
 *
 * Options: -DHAS_BUMP (a height map; without it plain Lambert of N^),
 * -DLIGHT_POINT (else directional), -DWRAP_CLAMP (else repeat),
 * -DOUT_ACCUM (supersampling: add value / k^2 into an accumulation buffer).
 */
#include "clbump.h"

/* Interpolated unit shading normal N^; where the three vertex normals cancel,
 * the triangle's geometric normal (never NaN). */
inline float3 shading_normal(float3 b, float3 n0, float3 n1, float3 n2, __global const float4 *pos, int4 f) {
    float3 n = n0 * b.x + n1 * b.y + n2 * b.z;
    float len2 = dot3(n, n);
    if (len2 > 1e-12f) return n * (1.0f / SQRT(len2));
    float3 g = cross3(pos[f.y].xyz - pos[f.x].xyz, pos[f.z].xyz - pos[f.x].xyz);
    float g2 = dot3(g, g);
    return g2 > 0.0f ? g * (1.0f / SQRT(g2)) : (float3)(0.0f, 0.0f, 1.0f);
}

/* Unit vector toward the light at local point P (light.xyz: direction, or
 * position relative to the mesh centre for a point light). */
inline float3 light_vector(float4 light, float3 P) {
#ifdef LIGHT_POINT
    float3 d = light.xyz - P;
    float len2 = dot3(d, d);
    /* a point light on the surface: no direction, so no light (n.L = 0) */
    return len2 > 0.0f ? d * (1.0f / SQRT(len2)) : (float3)(0.0f, 0.0f, 0.0f);
#else
    return light.xyz;
#endif
}

__kernel void shade_blinn(__global const ulong *vis, __global const float4 *local_edges, __global const int4 *faces,
                          __global const float4 *pos, __global const float4 *normals, __global const float2 *uvs,
                          __global const float4 *tri_pu, __global const float4 *tri_pv, __global const float2 *hdiff,
                          int hw, int hh, float bump_scale, int width, int height, float ox, float oy,
                          float4 light, float albedo, float ambient, float intensity, float background,
                          float weight, __global float *out) {
    PIXEL_OR_RETURN(width, height)
    Hit hit;
    if (!visible_hit(vis, local_edges, faces, c, r, width, ox, oy, &hit)) {
        put_pixel(out, i, background, weight);
        return;
    }
    float3 N = shading_normal(hit.b, normals[hit.f.x].xyz, normals[hit.f.y].xyz, normals[hit.f.z].xyz, pos, hit.f);
    float3 n = N;
#ifdef HAS_BUMP
    if (hit.f.w == 0) { /* P_u, P_v exist: the triangle's UV area is not (near) zero */
        float4 pu = tri_pu[hit.t], pv = tri_pv[hit.t];
        float2 F = height_gradient_fast(hdiff, hw, hh, INTERP(uvs, hit)) * bump_scale; /* (F_u, F_v) */
        float3 Pu = pu.xyz, Pv = pv.xyz;
        float sigma = dot3(cross3(Pu, Pv), N) < 0.0f ? -1.0f : 1.0f; /* -1 where UVs are mirrored */
        /* Blinn 1978 with the shading normal:
         * N' = |P_u x P_v| N^ + sigma (F_u (N^ x P_v) + F_v (P_u x N^)).
         * Every term scales as |P|^2, so float32 holds at any scene scale. */
        float3 Np = N * pv.w + (cross3(N, Pv) * F.x + cross3(Pu, N) * F.y) * sigma;
        n = unit3(Np);
    }
#endif
#ifdef LIGHT_POINT
    float3 L = light_vector(light, INTERP(pos, hit).xyz);
#else
    float3 L = light.xyz;
#endif
    float ndotl = dot3(n, L) * hit.side;
    put_pixel(out, i, shade_value(ndotl, albedo, ambient, intensity), weight);
}
