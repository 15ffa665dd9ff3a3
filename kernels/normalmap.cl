/* normalmap.cl: Peercy et al. 1997's other texture method, a tangent-space normal map.
 *
 * derive_normal_map runs once per (height map, mesh): at each texel centre,
 *   n = (-F_u / |P_u|, -F_v / |P_v|, 1) / |N'|,  |N'| = sqrt(1 + (F_u/|P_u|)^2 + (F_v/|P_v|)^2),
 * with the mesh's mean |P_u|, |P_v|: Blinn's N' in the tangent frame (T, B, N) when
 * P_u is along T and P_v along B (SCENE.md, "Normal map"). The texture stores
 * (n, 1/|N'|); emboss --normalize reads the .w.
 * Texel centres sit on the bilinear's nodes, so the contract's central differences
 * there are (h[x+1] - h[x-1]) W / 2 exactly.
 *
 * shade_normalmap is the one pass: the interpolated tangent-space light, normalised,
 * dotted with the fetched (bilinear, renormalised) normal; -DLANES as in shade.cl.
 */
#include "clbump.h"

/* Writes the padded layout directly: padded texel (px, py) holds the normal of source
 * texel (wrap(px - TEX_PAD), wrap(py - TEX_PAD)), so the map wraps or clamps like h. */
__kernel void derive_normal_map(__global const float *hmap, int hw, int hh, float bump_scale, float mean_pu,
                                float mean_pv, __global float4 *normal_map) {
    int i = get_global_id(0);
    int stride = hw + 2 * TEX_PAD;
    if (i >= stride * (hh + 2 * TEX_PAD)) return;
    int x = wrap_texel(i % stride - TEX_PAD, hw), y = wrap_texel(i / stride - TEX_PAD, hh);
    float Fu = (texel(hmap, hw, x + 1, y) - texel(hmap, hw, x - 1, y)) * (0.5f * (float)hw) * bump_scale;
    float Fv = (texel(hmap, hw, x, y - 1) - texel(hmap, hw, x, y + 1)) * (0.5f * (float)hh) * bump_scale;
    float3 N = (float3)(-Fu / mean_pu, -Fv / mean_pv, 1.0f);
    float inv = 1.0f / SQRT(dot3(N, N));
    normal_map[i] = (float4)(N * inv, inv);
}

__kernel void shade_normalmap(__global const ulong *vis, __global const float4 *local_edges, __global const int4 *faces,
                              __global const float2 *uvs,
                              __global const float4 *lights, __global const float4 *normal_map, int hw, int hh,
                              int width, int height, float ox, float oy, float albedo, float ambient,
                              float intensity, float background, float weight, __global float *out) {
    Run run; /* LANES pixels of a row at a time (clbump.h) */
    if (!run_at(vis, width, height, &run)) return;
    lanef value = background;
    RunHit hit;
    while (run_next(&run, local_edges, faces, ox, oy, &hit)) {
        Lanes3 L = unit3_lanes(interp3_lanes(lights[hit.f.x], lights[hit.f.y], lights[hit.f.z], hit.b));
        Lanes3 n = {0.0f, 0.0f, 1.0f};
        if (hit.f.w == 0) { /* UV-degenerate triangles: no P_u, P_v, so no bump (n = N, as blinn) */
            float2 uv0 = uvs[hit.f.x], uv1 = uvs[hit.f.y], uv2 = uvs[hit.f.z];
            Lanes4 m = sample_bilinear4_lanes(normal_map, hw, hh, interp_lanes(uv0.x, uv1.x, uv2.x, hit.b),
                                              interp_lanes(uv0.y, uv1.y, uv2.y, hit.b));
            Lanes3 mn = {m.x, m.y, m.z};
            n = unit3_lanes(mn);
        }
        value = hit.lanes ? shade_value_lanes(dot3_lanes(n, L) * hit.side, albedo, ambient, intensity) : value;
    }
    run_store(out, &run, value, weight);
}
