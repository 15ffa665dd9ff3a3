/* shade.cl: Blinn's bump mapping per pixel, in image space over the visibility buffer.
 *
 * Options: -DHAS_BUMP (a height map; without it plain Lambert of N^),
 * -DLIGHT_POINT (else directional), -DWRAP_CLAMP (else repeat),
 * -DOUT_ACCUM (supersampling: add value / k^2 into an accumulation buffer),
 * -DLANES=8 or 1 (pixels per work-item, clbump.h "runs").
 */
#include "clbump.h"

/* The triangle's unit geometric normal (shading_normal_lanes' fallback; never NaN). */
inline float3 geometric_normal(__global const float4 *pos, int4 f) {
    float3 g = cross3(pos[f.y].xyz - pos[f.x].xyz, pos[f.z].xyz - pos[f.x].xyz);
    float g2 = dot3(g, g);
    return g2 > 0.0f ? g * (1.0f / SQRT(g2)) : (float3)(0.0f, 0.0f, 1.0f);
}

/* Interpolated unit shading normal N^ in the triangle's lanes; where the three vertex
 * normals cancel, the triangle's geometric normal (computed only then). */
inline Lanes3 shading_normal_lanes(Bary b, lanei lanes, __global const float4 *normals, __global const float4 *pos,
                                   int4 f) {
    Lanes3 n = interp3_lanes(normals[f.x], normals[f.y], normals[f.z], b);
    lanef len2 = dot3_lanes(n, n);
    lanef inv = 1.0f / sqrt_lanes(len2);
    lanei ok = len2 > 1e-12f;
    Lanes3 r = {n.x * inv, n.y * inv, n.z * inv};
    lanei bad = (!ok) & lanes;
    if (LANES_OR(bad)) {
        float3 g = geometric_normal(pos, f);
        r.x = ok ? r.x : g.x;
        r.y = ok ? r.y : g.y;
        r.z = ok ? r.z : g.z;
    }
    return r;
}

__kernel void shade_blinn(__global const ulong *vis, __global const float4 *local_edges, __global const int4 *faces,
                          __global const float4 *pos, __global const float4 *normals, __global const float2 *uvs,
                          __global const float4 *tri_pu, __global const float4 *tri_pv, __global const float2 *hdiff,
                          int hw, int hh, float bump_scale, int width, int height, float ox, float oy,
                          float4 light, float albedo, float ambient, float intensity, float background,
                          float weight, __global float *out) {
    Run run; /* LANES pixels of a row at a time (clbump.h) */
    if (!run_at(vis, width, height, &run)) return;
    lanef value = background;
    RunHit hit;
    while (run_next(&run, local_edges, faces, ox, oy, &hit)) {
        Lanes3 N = shading_normal_lanes(hit.b, hit.lanes, normals, pos, hit.f);
        Lanes3 n = N;
#ifdef HAS_BUMP
        if (hit.f.w == 0) { /* P_u, P_v exist: the triangle's UV area is not (near) zero */
            float4 pu = tri_pu[hit.t], pv = tri_pv[hit.t];
            float2 uv0 = uvs[hit.f.x], uv1 = uvs[hit.f.y], uv2 = uvs[hit.f.z];
            /* (dh/du, dh/dv) from the height-difference texture D (pipeline.HeightTexture.differences):
             * D[j][i] = ((h[j][i+1] - h[j][i-1]) W / 2, (h[j-1][i] - h[j+1][i]) H / 2). The bilinear
             * height at x + 1 and at x - 1 has the same weights on shifted texels, so the contract's
             * central difference h(u + 1/W) - h(u - 1/W) (times W/2) IS the bilinear of D at (u, v):
             * 4 taps instead of 12, the same function (float32 rounding apart). float32 is enough: h
             * is 16-bit at most, and the differences of texels one apart lose nothing beyond that. */
            Lanes4 D = sample_bilinear2_lanes(hdiff, hw, hh, interp_lanes(uv0.x, uv1.x, uv2.x, hit.b),
                                              interp_lanes(uv0.y, uv1.y, uv2.y, hit.b));
            lanef Fu = D.x * bump_scale, Fv = D.y * bump_scale; /* (F_u, F_v) */
            Lanes3 Pu = splat3_lanes(pu.xyz), Pv = splat3_lanes(pv.xyz), PuxPv = splat3_lanes(cross3(pu.xyz, pv.xyz));
            lanef sigma = dot3_lanes(PuxPv, N) < 0.0f ? -1.0f : 1.0f; /* -1 where UVs are mirrored */
            /* Blinn 1978 with the shading normal:
             * N' = |P_u x P_v| N^ + sigma (F_u (N^ x P_v) + F_v (P_u x N^)).
             * Every term scales as |P|^2, so float32 holds at any scene scale. */
            Lanes3 a = cross3_lanes(N, Pv), c = cross3_lanes(Pu, N);
            Lanes3 Np = {N.x * pv.w + (a.x * Fu + c.x * Fv) * sigma, N.y * pv.w + (a.y * Fu + c.y * Fv) * sigma,
                         N.z * pv.w + (a.z * Fu + c.z * Fv) * sigma};
            n = unit3_lanes(Np);
        }
#endif
#ifdef LIGHT_POINT
        /* unit vector toward a point light at each lane's surface point (light.xyz: its
         * position relative to the mesh centre); a light on the surface gives no light */
        Lanes3 P = interp3_lanes(pos[hit.f.x], pos[hit.f.y], pos[hit.f.z], hit.b);
        Lanes3 d = {light.x - P.x, light.y - P.y, light.z - P.z};
        lanef len2 = dot3_lanes(d, d);
        lanef inv = 1.0f / sqrt_lanes(len2);
        lanei lit = len2 > 0.0f;
        Lanes3 L = {lit ? d.x * inv : 0.0f, lit ? d.y * inv : 0.0f, lit ? d.z * inv : 0.0f};
#else
        Lanes3 L = splat3_lanes(light.xyz);
#endif
        value = hit.lanes ? shade_value_lanes(dot3_lanes(n, L) * hit.side, albedo, ambient, intensity) : value;
    }
    run_store(out, &run, value, weight);
}
