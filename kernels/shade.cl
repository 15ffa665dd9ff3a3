/* shade.cl: Blinn's bump mapping per pixel, in image space over the visibility buffer.
 *
 * Options: -DHAS_BUMP (a height map; without it plain Lambert of N^),
 * -DLIGHT_POINT (else directional), -DWRAP_CLAMP (else repeat),
 * -DOUT_ACCUM (supersampling: add value / k^2 into an accumulation buffer),
 * -DLANES=8 or 1 (pixels per work-item, clbump.h "runs"; -DGATHER with 8, and
 * -DPREFETCH_NEXT with that), -DCORNER_RECORDS (with -DGATHER: the corners' normals and UVs
 * read from per-triangle records, below).
 */

/* Corner records (-DCORNER_RECORDS, the gathered build): where triangles are pixel-sized each
 * lane reads its own triangle's corners, and through the faces that is seven scattered loads
 * a lane, on up to as many cache lines (its face, then three vertices' normals and UVs).
 * A record holds a triangle's three normals and UVs and its bump flag in one 64-byte line,
 * built once per mesh (corner_records): a lane reads it instead, and no face at all where
 * only the rare fallback to the geometric normal needs the corners' indices (a directional
 * light; a point light needs the corners' positions). Records of a triangle, float4 each:
 *   r0 = (N0, u2), r1 = (N1, v2), r2 = (N2, the face's UV-degenerate flag's bits),
 *   r3 = (u0, v0, u1, v1).
 * The same floats as the vertices', interpolated in the same order: the same bits. Light-only
 * frames of the 1M torus's blinn took 0.60, 0.77 and 0.85 of their time at 256, 512 and 1024,
 * the sphere's and the torus's at 256 0.92 and 0.88 (paired; bench/RESULTS.md, optimisation log). */
#if defined(CORNER_RECORDS) && !defined(GATHER)
#error "CORNER_RECORDS needs GATHER"
#endif
#if defined(CORNER_RECORDS) && !defined(LIGHT_POINT)
#define RUN_WITHOUT_FACES
#endif
#include "clbump.h"

#define CORNER_RECORD_FLOAT4S 4

/* One work-item per triangle: its corner record (layout above). */
__kernel void corner_records(__global const int4 *faces, __global const float4 *normals, __global const float2 *uvs,
                             int n_faces, __global float4 *records) {
    int t = get_global_id(0);
    if (t >= n_faces) return;
    int4 f = faces[t];
    float2 a = uvs[f.x], b = uvs[f.y], c = uvs[f.z];
    __global float4 *r = records + CORNER_RECORD_FLOAT4S * t;
    r[0] = (float4)(normals[f.x].xyz, c.x);
    r[1] = (float4)(normals[f.y].xyz, c.y);
    r[2] = (float4)(normals[f.z].xyz, as_float(f.w));
    r[3] = (float4)(a, b);
}

/* The triangle's unit geometric normal in the visit's lanes (shading_normal_lanes'
 * fallback; never NaN). The one function not static (clbump.h, ALWAYS_INLINE): external, the
 * gathered build (-DGATHER) keeps it a call, out of the shading loop; static, LLVM inlined it
 * at each of the loop's three calls, and that build's code changed. */
inline Lanes3 geometric_normal_lanes(__global const float4 *pos, __global const float4 *local_edges,
                                     const RunHit *visit) {
#ifdef RUN_WITHOUT_FACES /* the visit did not load its corners' indices: only this needs them */
    RunHit cornered = *visit, *hit = &cornered;
    gathered_corners(hit, local_edges);
#else
    const RunHit *hit = visit;
#endif
    Lanes3 p0 = xyz_lanes(CORNER4(pos, hit, 0)), p1 = xyz_lanes(CORNER4(pos, hit, 1)), p2 = xyz_lanes(CORNER4(pos, hit, 2));
    Lanes3 d1 = {p1.x - p0.x, p1.y - p0.y, p1.z - p0.z}, d2 = {p2.x - p0.x, p2.y - p0.y, p2.z - p0.z};
    Lanes3 g = cross3_lanes(d1, d2);
    lanef g2 = dot3_lanes(g, g);
    lanef inv = 1.0f / sqrt_lanes(g2);
    lanei ok = g2 > 0.0f;
    Lanes3 r = {ok ? g.x * inv : 0.0f, ok ? g.y * inv : 0.0f, ok ? g.z * inv : 1.0f};
    return r;
}

/* Interpolated unit shading normal N^ in the visit's lanes from its corners' normals n0-n2;
 * where they cancel, the triangle's geometric normal (computed only then). */
ALWAYS_INLINE Lanes3 shading_normal_lanes(const RunHit *hit, Attr4 n0, Attr4 n1, Attr4 n2,
                                          __global const float4 *local_edges, __global const float4 *pos) {
    Lanes3 n = interp3_lanes(n0, n1, n2, hit->b);
    lanef len2 = dot3_lanes(n, n);
    lanef inv = 1.0f / sqrt_lanes(len2);
    lanei ok = len2 > 1e-12f;
    Lanes3 r = {n.x * inv, n.y * inv, n.z * inv};
    lanei bad = (!ok) & hit->lanes;
    if (MASK_BITS(bad)) {
        Lanes3 g = geometric_normal_lanes(pos, local_edges, hit);
        r.x = ok ? r.x : g.x;
        r.y = ok ? r.y : g.y;
        r.z = ok ? r.z : g.z;
    }
    return r;
}

__kernel void shade_blinn(__global const ulong *vis, __global const float4 *local_edges, __global const float4 *pos,
                          __global const float4 *normals, __global const float2 *uvs, __global const float4 *records,
                          __global const float4 *tri_derivs, __global const float2 *hdiff, int hw, int hh,
                          float bump_scale, int width, int height, float ox, float oy, float4 light, float albedo,
                          float ambient, float intensity, float background, float weight, __global float *out) {
    Run run; /* LANES pixels at a time (clbump.h, runs) */
    if (!run_at(vis, width, height, &run)) return;
    lanef value = background;
    RunHit hit;
    while (run_next(&run, local_edges, ox, oy, &hit)) {
#ifdef HAS_BUMP
        prefetch_ahead_triangles(&run, tri_derivs, 2); /* (-DPREFETCH_NEXT only) */
#endif
#ifdef CORNER_RECORDS
        prefetch_ahead_triangles(&run, records, CORNER_RECORD_FLOAT4S);
        AttrI rec = CORNER_RECORD_FLOAT4S * hit.t;
        Attr4 r0 = fetch4(records, rec), r1 = fetch4(records + 1, rec), r2 = fetch4(records + 2, rec);
        Attr4 r3 = fetch4(records + 3, rec);
        hit.bump = as_int8(r2.w) == 0;
        Lanes3 N = shading_normal_lanes(&hit, r0, r1, r2, local_edges, pos);
#else
        Lanes3 N = shading_normal_lanes(&hit, CORNER4(normals, &hit, 0), CORNER4(normals, &hit, 1),
                                        CORNER4(normals, &hit, 2), local_edges, pos);
#endif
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
#ifdef CORNER_RECORDS
            u = interp_lanes(r3.x, r3.z, r0.w, hit.b);
            v = interp_lanes(r3.y, r3.w, r1.w, hit.b);
#else
            texture_coords(hit, uvs, &u, &v);
#endif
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
