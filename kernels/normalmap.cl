/* normalmap.cl: Peercy et al. 1997's other texture method, a tangent-space normal map.
 *
 * Blinn's perturbed normal in the tangent frame (T, B, N), when P_u is along T and P_v
 * along B, with the mesh's mean |P_u|, |P_v| (SCENE.md, "Normal map"):
 *   N' = (-F_u / |P_u|, -F_v / |P_v|, 1),  n = N' / |N'|.
 * derive_normal_map runs once per (height map, mesh) and stores it at each texel centre
 * in its partial-derivative encoding, the two slopes (N'.x, N'.y) with N'.z = 1 implied:
 * a normal texture whose bilinear filtering is the filtering of the slopes, so the
 * fetched normal is exactly Blinn's from bilinear heights' central differences wherever
 * the mean lengths are the triangle's own. (A map of unit normals, filtered and then
 * renormalised, departs from that by the filtering of a non-linear function: on the
 * default cylinder it took max |normalmap - blinn| from 0.0004 to 0.0036, and it costs
 * four float4 taps instead of four float2s.) Texel centres sit on the bilinear's nodes,
 * so the contract's central differences there are (h[x+1] - h[x-1]) W / 2 exactly.
 * derive_inverse_length stores 1/|N'| for emboss --normalize.
 *
 * shade_normalmap is the one pass: the interpolated tangent-space light dotted with the
 * fetched normal, both normalised; -DLANES as in shade.cl.
 */
#include "clbump.h"

/* A slope held to +-2^60: the shading squares the normal (sx, sy, 1), and 2^121 + 1 is still a
 * float32. Slopes past 1e19 come of UVs repeated that often across the mesh (a mean |P_u| of
 * 1e-20). Held, the normal still lies in the tangent plane to 2^-60; unheld, its square had
 * overflowed and the pixel had gone black. Any realistic slope is far below it: the same bits. */
#define SLOPE_CLAMP(s) CLAMPF((s), -0x1p60f, 0x1p60f)

/* Blinn's N' in the tangent frame at padded texel i, and whether i is in the texture.
 * The padded layout is written directly: padded texel (px, py) holds the value of source
 * texel (wrap(px - TEX_PAD), wrap(py - TEX_PAD)), so the maps wrap or clamp like h. An
 * empty texture has no texels (the helper's launches on zeros, clbump/warmup.py: its
 * padding's would wrap by a zero width). */
static inline bool tangent_normal_at(int i, __global const float *hmap, int hw, int hh, float bump_scale, float mean_pu,
                                     float mean_pv, float3 *N) {
    int stride = hw + 2 * TEX_PAD;
    if (hw < 1 || hh < 1 || i >= stride * (hh + 2 * TEX_PAD)) return false;
    int x = wrap_texel(i % stride - TEX_PAD, hw), y = wrap_texel(i / stride - TEX_PAD, hh);
    float Fu = (texel(hmap, hw, x + 1, y) - texel(hmap, hw, x - 1, y)) * (0.5f * (float)hw) * bump_scale;
    float Fv = (texel(hmap, hw, x, y - 1) - texel(hmap, hw, x, y + 1)) * (0.5f * (float)hh) * bump_scale;
    *N = (float3)(SLOPE_CLAMP(-Fu / mean_pu), SLOPE_CLAMP(-Fv / mean_pv), 1.0f);
    return true;
}

/* The normal map: (N'.x, N'.y) per padded texel, N'.z = 1 implied. float32 keeps the
 * slopes to 1e-7 relative, whatever their size: the normal built from them is exact
 * to that at any bump scale. */
__kernel void derive_normal_map(__global const float *hmap, int hw, int hh, float bump_scale, float mean_pu,
                                float mean_pv, __global float2 *normal_map) {
    float3 N;
    if (tangent_normal_at(get_global_id(0), hmap, hw, hh, bump_scale, mean_pu, mean_pv, &N)) {
        normal_map[get_global_id(0)] = N.xy;
    }
}

/* 1/|N'| per padded texel: emboss --normalize's GL_MULT texture. */
__kernel void derive_inverse_length(__global const float *hmap, int hw, int hh, float bump_scale, float mean_pu,
                                    float mean_pv, __global float *inverse_length) {
    float3 N;
    if (tangent_normal_at(get_global_id(0), hmap, hw, hh, bump_scale, mean_pu, mean_pv, &N)) {
        inverse_length[get_global_id(0)] = 1.0f / SQRT(dot3(N, N));
    }
}

/* lights: the per-frame pass's per-vertex tangent-space light; with -DLIGHT_AT_CORNERS it is
 * computed at the visits instead, from pos, normals, tangents, bitangents and light (clbump.h). */
__kernel void shade_normalmap(__global const ulong *vis, __global const float4 *local_edges, __global const float2 *uvs,
                              __global const float4 *lights, __global const float2 *normal_map, int hw, int hh,
                              int width, int height, float ox, float oy, float albedo, float ambient,
                              float intensity, float background, float weight, __global float *out,
                              __global const float4 *pos, __global const float4 *normals,
                              __global const float4 *tangents, __global const float4 *bitangents, float4 light) {
    Run run; /* LANES pixels at a time (clbump.h, runs) */
    if (!run_at(vis, width, height, &run)) return;
    lanef value = background;
    RunHit hit;
    while (run_next(&run, local_edges, ox, oy, &hit)) {
#if defined(GATHER) && defined(LIGHT_AT_CORNERS)
        Lanes3 L = interp3_lanes(corner_tangent_light(&hit, 0, pos, normals, tangents, bitangents, light),
                                 corner_tangent_light(&hit, 1, pos, normals, tangents, bitangents, light),
                                 corner_tangent_light(&hit, 2, pos, normals, tangents, bitangents, light), hit.b);
#else
        Lanes3 L = INTERP3_CORNERS(lights, &hit);
#endif
        Lanes3 n = {0.0f, 0.0f, 1.0f};
        if (ANY_BUMP(hit)) { /* UV-degenerate triangles: no P_u, P_v, so no bump (n = N, as blinn) */
            lanef u, v;
            texture_coords(hit, uvs, &u, &v);
            Lanes4 m = sample_bilinear2_lanes(normal_map, hw, hh, u, v);
            n.x = hit.bump ? m.x : 0.0f;
            n.y = hit.bump ? m.y : 0.0f;
        }
        /* n^.L^ = n.L / sqrt(|n|^2 |L|^2): one square root for both normalisations. |n| >= 1
         * (its z is 1); |L| is ~1 (unit corners interpolated), 0 only where the corners cancel,
         * and then the light's direction is lost: no light, as a zero vector gives. */
        lanef len2 = dot3_lanes(n, n) * dot3_lanes(L, L);
        lanef ndotl = len2 > 0.0f ? dot3_lanes(n, L) / sqrt_lanes(len2) : 0.0f;
        value = hit.lanes ? shade_value_lanes(ndotl * hit.side, albedo, ambient, intensity) : value;
    }
    run_store(out, &run, value, weight);
}
