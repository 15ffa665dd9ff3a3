/* shade.cl: Blinn's bump mapping per pixel, in image space over the visibility buffer.
 *
 * Options: -DHAS_BUMP (a height map; without it plain Lambert of N^),
 * -DLIGHT_POINT (else directional), -DWRAP_CLAMP (else repeat),
 * -DOUT_ACCUM (supersampling: add value / k^2 into an accumulation buffer),
 * -DLANES=8 or 1 (pixels per work-item, clbump.h "runs"; -DGATHER with 8, and
 * -DPREFETCH_NEXT with that).
 */
#include "clbump.h"

/* The triangle's unit geometric normal in the visit's lanes (shading_normal_lanes'
 * fallback; never NaN). */
inline Lanes3 geometric_normal_lanes(__global const float4 *pos, const RunHit *hit) {
    Lanes3 p0 = xyz_lanes(CORNER4(pos, hit, 0)), p1 = xyz_lanes(CORNER4(pos, hit, 1)), p2 = xyz_lanes(CORNER4(pos, hit, 2));
    Lanes3 d1 = {p1.x - p0.x, p1.y - p0.y, p1.z - p0.z}, d2 = {p2.x - p0.x, p2.y - p0.y, p2.z - p0.z};
    Lanes3 g = cross3_lanes(d1, d2);
    lanef g2 = dot3_lanes(g, g);
    lanef inv = 1.0f / sqrt_lanes(g2);
    lanei ok = g2 > 0.0f;
    Lanes3 r = {ok ? g.x * inv : 0.0f, ok ? g.y * inv : 0.0f, ok ? g.z * inv : 1.0f};
    return r;
}

/* Interpolated unit shading normal N^ in the visit's lanes; where the three vertex
 * normals cancel, the triangle's geometric normal (computed only then). */
ALWAYS_INLINE Lanes3 shading_normal_lanes(const RunHit *hit, __global const float4 *normals, __global const float4 *pos) {
    Lanes3 n = INTERP3_CORNERS(normals, hit);
    lanef len2 = dot3_lanes(n, n);
    lanef inv = 1.0f / sqrt_lanes(len2);
    lanei ok = len2 > 1e-12f;
    Lanes3 r = {n.x * inv, n.y * inv, n.z * inv};
    lanei bad = (!ok) & hit->lanes;
    if (MASK_BITS(bad)) {
        Lanes3 g = geometric_normal_lanes(pos, hit);
        r.x = ok ? r.x : g.x;
        r.y = ok ? r.y : g.y;
        r.z = ok ? r.z : g.z;
    }
    return r;
}

__kernel void shade_blinn(__global const ulong *vis, __global const float4 *local_edges, __global const int4 *faces,
                          __global const float4 *pos, __global const float4 *normals, __global const float2 *uvs,
                          __global const float4 *tri_derivs, __global const float2 *hdiff,
                          int hw, int hh, float bump_scale, int width, int height, float ox, float oy,
                          float4 light, float albedo, float ambient, float intensity, float background,
                          float weight, __global float *out) {
    Run run; /* LANES pixels at a time (clbump.h, runs) */
    if (!run_at(vis, width, height, &run)) return;
    lanef value = background;
    RunHit hit;
    while (run_next(&run, local_edges, faces, ox, oy, &hit)) {
#ifdef HAS_BUMP
        prefetch_ahead_triangles(&run, tri_derivs, 2); /* (-DPREFETCH_NEXT only) */
#endif
        Lanes3 N = shading_normal_lanes(&hit, normals, pos);
        Lanes3 n = N;
#ifdef HAS_BUMP
        if (ANY_BUMP(hit)) { /* P_u, P_v exist where the UV area is not (near) zero */
            AttrI at = 2 * hit.t; /* P_u, then P_v: one index for both loads, as the local edges' */
            Attr4 pu = fetch4(tri_derivs, at), pv = fetch4(tri_derivs + 1, at);
            /* (dh/du, dh/dv) from the height-difference texture D (pipeline.HeightTexture.differences):
             * D[j][i] = ((h[j][i+1] - h[j][i-1]) W / 2, (h[j-1][i] - h[j+1][i]) H / 2). The bilinear
             * height at x + 1 and at x - 1 has the same weights on shifted texels, so the contract's
             * central difference h(u + 1/W) - h(u - 1/W) (times W/2) IS the bilinear of D at (u, v):
             * 4 taps instead of 12, the same function (float32 rounding apart). float32 is enough: h
             * is 16-bit at most, and the differences of texels one apart lose nothing beyond that. */
            lanef u, v;
            texture_coords(hit, uvs, &u, &v);
            Lanes4 D = sample_bilinear2_lanes(hdiff, hw, hh, u, v);
            lanef Fu = D.x * bump_scale, Fv = D.y * bump_scale; /* (F_u, F_v) */
            Lanes3 Pu = xyz_lanes(pu), Pv = xyz_lanes(pv), PuxPv = cross3_lanes(Pu, Pv);
            lanef sigma = dot3_lanes(PuxPv, N) < 0.0f ? -1.0f : 1.0f; /* -1 where UVs are mirrored */
            /* Blinn 1978 with the shading normal:
             * N' = |P_u x P_v| N^ + sigma (F_u (N^ x P_v) + F_v (P_u x N^)).
             * Every term scales as |P|^2, so float32 holds at any scene scale. */
            Lanes3 a = cross3_lanes(N, Pv), c = cross3_lanes(Pu, N);
            Lanes3 Np = {N.x * pv.w + (a.x * Fu + c.x * Fv) * sigma, N.y * pv.w + (a.y * Fu + c.y * Fv) * sigma,
                         N.z * pv.w + (a.z * Fu + c.z * Fv) * sigma};
            Lanes3 bumped = unit3_lanes(Np);
            n.x = hit.bump ? bumped.x : N.x;
            n.y = hit.bump ? bumped.y : N.y;
            n.z = hit.bump ? bumped.z : N.z;
        }
#endif
#ifdef LIGHT_POINT
        /* unit vector toward a point light at each lane's surface point (light.xyz: its
         * position relative to the mesh centre); a light on the surface gives no light */
        Lanes3 P = INTERP3_CORNERS(pos, &hit);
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
