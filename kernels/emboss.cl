/* emboss.cl: the seed's render-shift-subtract passes, in image space, into an
 * accumulation buffer (Peercy et al. 1997; OpenGL advanced course notes 1998).
 *
 * Per visible pixel, with side = +1 on front faces and -1 on back faces:
 *   pass 1  GL_LOAD   acc  =  side F(s, t) / eps
 *   pass 2  GL_ACCUM  acc += -side F(s + ds, t + dt) / eps
 *   pass 3  GL_ACCUM  acc +=  side L_z            (Gouraud: per-vertex N.L, interpolated)
 *  (pass 4  GL_MULT   acc *=  1 / |N'|(s, t)      --normalize, the course notes' cure)
 *   return            image = albedo (ambient + intensity max(0, acc)), background elsewhere
 *
 * Why these weights (SCENE.md, "Emboss"): with (ds, dt) = eps (L_x / |P_u|, L_y / |P_v|),
 * F(s + ds, t + dt) = F + F_u ds + F_v dt + O(eps^2), so
 *   (F(s, t) - F(s + ds, t + dt)) / eps = -(F_u / |P_u|) L_x - (F_v / |P_v|) L_y + O(eps),
 * and acc -> L_z - (F_u / |P_u|) L_x - (F_v / |P_v|) L_y: Blinn's N'.L to first order in
 * the slopes (|N'| taken as 1), as eps -> 0. On a back face the whole sum is negated,
 * like Blinn's n there.
 *
 * float32: F / eps is ~ scale / texel (~3 on the default scene) and the two passes
 * cancel to the bump term; the accumulator keeps ~1e-7 of that, far below the 8-bit
 * output's 4e-3 (the seed's glAccum buffer had 16 bits).
 *
 * Options: -DWRAP_CLAMP, -DOUT_ACCUM (supersampling), -DLANES as in shade.cl (the separate
 * passes exist in the one-lane build only), -DLIGHT_AT_CORNERS with -DGATHER (emboss_fused
 * computes shift_coords' per-vertex shifts at its visits' corners: clbump.h).
 */
#include "clbump.h"

#define EMBOSS_ARGS                                                                                         \
    __global const ulong *vis, __global const float4 *local_edges, __global const float2 *uvs, int width, int height, \
        float ox, float oy

/* A corner's shift as seen from `side`: zero where the light is below the visible side of
 * the surface at that vertex (L_z <= 0 seen from the front, >= 0 from the back). */
ALWAYS_INLINE Attr2 visible_shift(Attr4 s, Attr1 side) {
    Attr2 r = {s.z * side > 0.0f ? s.x : 0.0f, s.z * side > 0.0f ? s.y : 0.0f};
    return r;
}

/* Triangles with (near) zero UV area have no P_u, P_v (hit.bump false, from the host's
 * flag in the faces' .w): like blinn's n = N^ there, they get no bump term (their texture
 * coordinates do not move across them, but a shift would still read another height). */

/* What each pass contributes at the visit's pixels of a run, shared by the separate-pass
 * kernels and the fused one, so the two compute the same floats in the same order.
 * (u, v): the interpolated texture coordinates. */

/* pass 1: side F(s, t) / eps, with weight = scale / eps */
ALWAYS_INLINE lanef pass_height(RunHit hit, lanef u, lanef v, __global const float *hmap, int hw, int hh, float weight) {
    return hit.side * weight * sample_bilinear_lanes(hmap, hw, hh, u, v).x;
}

/* pass 2: the height at the shifted coordinates, the per-vertex shifts interpolated
 * like texture coordinates; weight = -scale / eps */
ALWAYS_INLINE lanef pass_shifted(RunHit hit, lanef u, lanef v, const Attr4 *shift, __global const float *hmap, int hw, int hh,
                          float weight) {
    Attr2 d0 = visible_shift(shift[0], hit.side), d1 = visible_shift(shift[1], hit.side),
          d2 = visible_shift(shift[2], hit.side);
    lanef su = interp_lanes(d0.x, d1.x, d2.x, hit.b), sv = interp_lanes(d0.y, d1.y, d2.y, hit.b);
    return hit.side * weight * sample_bilinear_lanes(hmap, hw, hh, u + su, v + sv).x;
}

/* pass 3: Gouraud diffuse, per-vertex L_z = N.L interpolated */
ALWAYS_INLINE lanef pass_diffuse(RunHit hit, const Attr4 *shift) {
    return hit.side * interp_lanes(shift[0].z, shift[1].z, shift[2].z, hit.b);
}

/* pass 4: 1 / |N'| from its derived texture (normalmap.cl, derive_inverse_length) */
ALWAYS_INLINE lanef pass_normalize(lanef u, lanef v, __global const float *inverse_length, int hw, int hh) {
    return sample_bilinear_lanes(inverse_length, hw, hh, u, v).x;
}

/* The visit's corners' (ds, dt, L_z) from shift_coords, fetched once for passes 2 and 3 */
ALWAYS_INLINE void corner_shifts(RunHit hit, __global const float4 *shifts, Attr4 *shift) {
    UNROLL for (int c = 0; c < 3; ++c) shift[c] = CORNER4(shifts, &hit, c);
}

#if LANES == 1
/* The glAccum-style passes, one kernel each, one pixel per work-item (the host builds
 * them with -DLANES=1), each into the accumulation buffer. */

/* The work-item's pixel and the triangle visible there; false outside the image or on the background. */
ALWAYS_INLINE bool pixel_hit(__global const ulong *vis, __global const float4 *local_edges, int width, int height,
                             float ox, float oy, Run *run, RunHit *hit) {
    return run_at(vis, width, height, run) && run_next(run, local_edges, ox, oy, hit);
}

/* Pass 1, GL_LOAD: acc = side F(s, t) / eps. */
__kernel void emboss_height(EMBOSS_ARGS, __global const float *hmap, int hw, int hh,
                            float weight, __global float *acc) {
    Run run;
    if (!run_at(vis, width, height, &run)) return;
    RunHit hit;
    lanef u, v, value = 0.0f;
    if (run_next(&run, local_edges, ox, oy, &hit) && hit.bump) {
        texture_coords(hit, uvs, &u, &v);
        value = pass_height(hit, u, v, hmap, hw, hh, weight);
    }
    acc[run.i0] = value;
}

/* Pass 2, GL_ACCUM with weight -scale / eps. */
__kernel void emboss_shifted(EMBOSS_ARGS, __global const float4 *shifts,
                             __global const float *hmap, int hw, int hh, float weight, __global float *acc) {
    Run run;
    RunHit hit;
    if (!pixel_hit(vis, local_edges, width, height, ox, oy, &run, &hit) || !hit.bump) return;
    lanef u, v;
    Attr4 shift[3];
    texture_coords(hit, uvs, &u, &v);
    corner_shifts(hit, shifts, shift);
    accum_add((volatile __global float *)acc, run.i0, pass_shifted(hit, u, v, shift, hmap, hw, hh, weight));
}

/* Pass 3, GL_ACCUM with weight 1: Gouraud diffuse. */
__kernel void emboss_diffuse(EMBOSS_ARGS, __global const float4 *shifts, __global float *acc) {
    Run run;
    RunHit hit;
    if (!pixel_hit(vis, local_edges, width, height, ox, oy, &run, &hit)) return;
    Attr4 shift[3];
    corner_shifts(hit, shifts, shift);
    accum_add((volatile __global float *)acc, run.i0, pass_diffuse(hit, shift));
}

/* Pass 4 (--normalize), GL_MULT by a texture: acc *= 1 / |N'|. */
__kernel void emboss_normalize(EMBOSS_ARGS, __global const float *inverse_length, int hw,
                               int hh, __global float *acc) {
    Run run;
    RunHit hit;
    if (!pixel_hit(vis, local_edges, width, height, ox, oy, &run, &hit) || !hit.bump) return;
    lanef u, v;
    texture_coords(hit, uvs, &u, &v);
    acc[run.i0] = acc[run.i0] * pass_normalize(u, v, inverse_length, hw, hh);
}
#endif

/* All passes in one kernel, the accumulator in a register, a run of pixels at a time
 * (clbump.h, -DLANES): the same pass functions as the separate kernels, so the same
 * bits; what it saves is three trips through the visibility buffer, the
 * compare-and-swap loops, and (with 8 lanes) most instructions.
 * -DBUMP: passes 1 and 2 (a height map and scale != 0); -DNORMALIZE: pass 4. */
__kernel void emboss_fused(EMBOSS_ARGS, __global const float4 *shifts,
                           __global const float *hmap, __global const float *inverse_length, int hw, int hh,
                           float weight, float albedo, float ambient, float intensity, float background,
                           float out_weight, __global float *out, __global const float4 *pos,
                           __global const float4 *normals, __global const float4 *tangents,
                           __global const float4 *bitangents, __global const float2 *lengths, float4 light,
                           float eps) {
    Run run;
    if (!run_at(vis, width, height, &run)) return;
    lanef value = background;
    RunHit hit;
    while (run_next(&run, local_edges, ox, oy, &hit)) {
        lanef acc = 0.0f, u = 0.0f, v = 0.0f;
        Attr4 shift[3];
#if defined(GATHER) && defined(LIGHT_AT_CORNERS) /* shift_coords' per-vertex values, at the corners (clbump.h) */
        UNROLL for (int c = 0; c < 3; ++c)
            shift[c] = emboss_shift_lanes(xyz_lanes(corner_tangent_light(&hit, c, pos, normals, tangents, bitangents,
                                                                         light)),
                                          CORNER2(lengths, &hit, c), eps);
#else
        corner_shifts(hit, shifts, shift);
#endif
        /* the bump passes where a lane of the visit has a bump; the others keep acc = 0 */
        bool bumped = false;
#ifdef BUMP
        bumped = ANY_BUMP(hit);
        if (bumped) {
            texture_coords(hit, uvs, &u, &v);
            lanef load = pass_height(hit, u, v, hmap, hw, hh, weight);                   /* GL_LOAD */
            load = load + pass_shifted(hit, u, v, shift, hmap, hw, hh, -weight);         /* GL_ACCUM */
            acc = hit.bump ? load : 0.0f;
        }
#endif
        acc = acc + pass_diffuse(hit, shift);                                            /* GL_ACCUM */
#if defined(BUMP) && defined(NORMALIZE)
        if (bumped) acc = hit.bump ? acc * pass_normalize(u, v, inverse_length, hw, hh) : acc; /* GL_MULT */
#endif
        value = hit.lanes ? shade_value_lanes(acc, albedo, ambient, intensity) : value; /* GL_RETURN */
    }
    run_store(out, &run, value, out_weight);
}

/* GL_RETURN, then the contract's shading of the accumulated N.L. */
__kernel void emboss_return(__global const ulong *vis, __global const float *acc, int n, float albedo, float ambient,
                            float intensity, float background, float weight, __global float *out) {
    int i = get_global_id(0);
    if (i >= n) return;
    float value = vis[i] == NO_TRIANGLE ? background : SHADE_VALUE(acc[i], albedo, ambient, intensity);
    put_pixel(out, i, value, weight);
}
