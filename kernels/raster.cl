/* raster.cl: vertex transform, triangle setup, rasterization to a visibility buffer.
 *
 * 2D homogeneous rasterization (Olano and Greer 1997). Vertex i has homogeneous
 * pixel coordinates V_i = (x_pix w, y_pix w, w). For a sample p = (px, py, 1) the
 * edge values E_i = (V_j x V_k) . p (i, j, k cyclic) are, up to one common factor,
 * the barycentrics of the point where the eye ray through p meets the triangle's
 * plane, and sum E_i = det(V0, V1, V2) / w_p. So, after multiplying all E_i by
 * sign(det): the ray hits the triangle in front of the eye iff every E_i >= 0,
 * the hit's depth is w_p = |det| / sum E_i, and E_i / sum E_i are the
 * perspective-correct barycentrics. No vertex is ever divided by its w, so
 * triangles that cross the eye plane are never wrapped; the near plane is the
 * per-sample test w_p >= near, which is exact clipping.
 *
 * Fill rule: a triangle and its neighbour compute the shared edge's function
 * from the same two vertices in opposite order: the cross product's components
 * are exact negations in float (a*b - c*d vs c*d - a*b), and so is the dot with
 * p (FP_CONTRACT is off). Where E == 0 exactly, the top-left rule on the edge's
 * coefficients (a, b) gives the sample to exactly one of the two.
 */
#include "clbump.h"

/* V = M (p, 1): local positions (relative to the mesh centre) -> homogeneous
 * pixel coordinates. M (3x4, rows m0..m2) is formed on the host in float64; in
 * float32 the relative error of V is ~1e-7 of (|p| + distance to the eye) times
 * the focal length, a small fraction of a pixel at any scene scale. */
__kernel void transform_vertices(__global const float4 *pos, int nv, float4 m0, float4 m1, float4 m2,
                                 __global float4 *V) {
    int i = get_global_id(0);
    if (i >= nv) return;
    float4 p = pos[i];
    p.w = 1.0f;
    V[i] = (float4)(m0.x * p.x + m0.y * p.y + m0.z * p.z + m0.w,
                    m1.x * p.x + m1.y * p.y + m1.z * p.z + m1.w,
                    m2.x * p.x + m2.y * p.y + m2.z * p.z + m2.w, 0.0f);
}

/* Per triangle: edge functions, depth plane, screen bounding box, facing, counts.
 *   edges[3t + i] = sign(det) (V_j x V_k), image-wide pixel coordinates: for the
 *                   coverage test, watertight (see the top). e0.w = +1 front face,
 *                   -1 back face.
 *   local_edges[3t + i] = the same functions with pixel coordinates measured from
 *                   an origin o on the triangle (o.x in .w of the first, o.y of the
 *                   second): for barycentrics and depth. Image-wide, E is a small
 *                   difference of terms ~ |p| |e|: for a few-pixel triangle 50 pixels
 *                   from the corner that is ~1e-3 relative error, and det of a
 *                   sub-pixel triangle loses all its digits (depth order of a fold
 *                   flips). From o the terms are the size of the triangle: ~1e-6.
 *   depth_planes[t] = q with 1/w = q . (px - o.x, py - o.y, 1) (sum E / |det|).
 *   bbox[t] = (xmin, ymin, xmax, ymax) in pixels, clamped to the image; xmin > xmax
 *             marks a culled triangle.
 *   counts[0..2] += drawn, clipped (crosses the near plane, partly drawn), culled
 *                   (zero area on screen, wholly before the near plane, or off-screen).
 */
__kernel void setup_triangles(__global const int4 *faces, __global const float4 *V, int nf, float near,
                              int width, int height, __global float4 *edges, __global float4 *local_edges,
                              __global float4 *depth_planes, __global float4 *bbox, __global int *counts) {
    __local int local_counts[3];
    int t = get_global_id(0), lid = get_local_id(0);
    if (lid < 3) local_counts[lid] = 0;
    barrier(CLK_LOCAL_MEM_FENCE);

    if (t < nf) {
        int4 f = faces[t];
        float3 v[3] = {V[f.x].xyz, V[f.y].xyz, V[f.z].xyz};

        /* Bounding box of the part with w >= near: clip the polygon against the
         * near plane (Sutherland-Hodgman, at most 4 points), then project. */
        float xmin = INFINITY, ymin = INFINITY, xmax = -INFINITY, ymax = -INFINITY;
        int n_in = 0;
        for (int a = 0; a < 3; ++a) {
            float3 A = v[a], B = v[(a + 1) % 3];
            bool a_in = A.z >= near, b_in = B.z >= near;
            if (a_in) {
                ++n_in;
                float x = A.x / A.z, y = A.y / A.z;
                xmin = MINF(xmin, x); xmax = MAXF(xmax, x); ymin = MINF(ymin, y); ymax = MAXF(ymax, y);
            }
            if (a_in != b_in) {
                float s = (near - A.z) / (B.z - A.z);
                float3 C = A + (B - A) * s;
                float x = C.x / near, y = C.y / near;
                xmin = MINF(xmin, x); xmax = MAXF(xmax, x); ymin = MINF(ymin, y); ymax = MAXF(ymax, y);
            }
        }
        float4 box = (float4)(MAXF(xmin, 0.0f), MAXF(ymin, 0.0f), MINF(xmax, (float)width), MINF(ymax, (float)height));

        /* local origin: vertex 0 on screen when it is in front, else the box centre */
        float2 o = v[0].z >= near ? (float2)(v[0].x / v[0].z, v[0].y / v[0].z)
                                  : (float2)(0.5f * (box.x + box.z), 0.5f * (box.y + box.w));
        if (!isfinite(o.x) || !isfinite(o.y)) o = (float2)(0.0f, 0.0f);
        float3 u[3];
        for (int a = 0; a < 3; ++a) u[a] = (float3)(v[a].x - o.x * v[a].z, v[a].y - o.y * v[a].z, v[a].z);
        float3 l0 = cross3(u[1], u[2]), l1 = cross3(u[2], u[0]), l2 = cross3(u[0], u[1]);
        float det = dot3(u[0], l0); /* = det(V): the shift of origin has determinant 1 */

        int status = 0; /* 0 drawn, 1 clipped, 2 culled */
        if (!(det != 0.0f) || !isfinite(det) || n_in == 0 || !(box.x <= box.z && box.y <= box.w)) {
            status = 2;
            box = (float4)(1.0f, 1.0f, 0.0f, 0.0f);
        } else {
            status = n_in < 3 ? 1 : 0;
        }
        float s = det < 0.0f ? -1.0f : 1.0f;
        /* det < 0 is a front face: det(V) = fpix^2 (p0 - eye) . n_geo, with n_geo the
         * counter-clockwise geometric normal, and it is negative when n_geo faces the eye. */
        edges[3 * t] = (float4)(s * cross3(v[1], v[2]), det < 0.0f ? 1.0f : -1.0f);
        edges[3 * t + 1] = (float4)(s * cross3(v[2], v[0]), 0.0f);
        edges[3 * t + 2] = (float4)(s * cross3(v[0], v[1]), 0.0f);
        local_edges[3 * t] = (float4)(s * l0, o.x);
        local_edges[3 * t + 1] = (float4)(s * l1, o.y);
        local_edges[3 * t + 2] = (float4)(s * l2, 0.0f);
        float inv_absdet = 1.0f / (s * det);
        depth_planes[t] = (float4)((l0 + l1 + l2) * (s * inv_absdet), 0.0f);
        bbox[t] = box;
        atomic_inc(&local_counts[status]);
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid < 3) atomic_add(&counts[lid], local_counts[lid]);
}

__kernel void clear_visibility(__global ulong *vis, int n) {
    int i = get_global_id(0);
    if (i < n) vis[i] = NO_TRIANGLE;
}

/* Top-left rule: a sample exactly on an edge belongs to the triangle for which
 * the edge's coefficients (a, b) satisfy a > 0, or a == 0 and b > 0. The
 * neighbour across the edge has (-a, -b), so exactly one of them takes it. */
inline bool inside_edge(float E, float4 e) {
    return E > 0.0f || (E == 0.0f && (e.x > 0.0f || (e.x == 0.0f && e.y > 0.0f)));
}

/* One work-item per triangle, over the samples of its bounding box. Samples sit
 * at (c + ox, r + oy): (0.5, 0.5) is the pixel centre; supersampling moves them.
 * Depth test: the key (bits of w_p, triangle) goes in with a 64-bit atomic_min.
 * w_p > 0, so its float bits order like the floats: the nearest surface wins, and
 * equal depths go to the lower triangle index, whatever order threads run in. */
__kernel void rasterize(__global const float4 *edges, __global const float4 *local_edges,
                        __global const float4 *depth_planes, __global const float4 *bbox, int nf, int width,
                        int height, float ox, float oy, float near, __global ulong *vis) {
    int t = get_global_id(0);
    if (t >= nf) return;
    float4 box = bbox[t];
    if (!(box.x <= box.z)) return;
    float4 e0 = edges[3 * t], e1 = edges[3 * t + 1], e2 = edges[3 * t + 2];
    float4 q = depth_planes[t];
    float qx = local_edges[3 * t].w, qy = local_edges[3 * t + 1].w; /* its origin */
    int c0 = (int)(-FLOOR(ox - box.x)), c1 = (int)FLOOR(box.z - ox);
    int r0 = (int)(-FLOOR(oy - box.y)), r1 = (int)FLOOR(box.w - oy);
    c0 = c0 < 0 ? 0 : c0; r0 = r0 < 0 ? 0 : r0;
    c1 = c1 > width - 1 ? width - 1 : c1; r1 = r1 > height - 1 ? height - 1 : r1;
    for (int r = r0; r <= r1; ++r) {
        float py = (float)r + oy;
        for (int c = c0; c <= c1; ++c) {
            float px = (float)c + ox;
            /* evaluated directly, never stepped: stepping would round differently in
             * the two triangles of an edge and break the fill rule */
            float E0 = e0.x * px + e0.y * py + e0.z;
            float E1 = e1.x * px + e1.y * py + e1.z;
            float E2 = e2.x * px + e2.y * py + e2.z;
            if (!(inside_edge(E0, e0) && inside_edge(E1, e1) && inside_edge(E2, e2))) continue;
            float inv_w = q.x * (px - qx) + q.y * (py - qy) + q.z;
            if (!(inv_w > 0.0f)) continue;
            float w = 1.0f / inv_w;
            if (!(w >= near)) continue;
            ulong key = ((ulong)as_uint(w) << 32) | (ulong)(uint)t;
            atom_min(&vis[r * width + c], key);
        }
    }
}
