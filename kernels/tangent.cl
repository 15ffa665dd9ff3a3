/* tangent.cl: per-vertex tangent frames and the emboss shift (Peercy et al. 1997).
 *
 * Frames are built once per mesh: each triangle adds its unit dP/du, unit dP/dv
 * and their lengths into its three vertices, then each vertex orthonormalises
 * (Gram-Schmidt against its normal N) and picks the handedness sign.
 *
 * The sums are 64-bit fixed point (atom_add): integer addition is associative,
 * so the sums, and every bit of the frames, do not depend on the order in which
 * triangles add into a shared vertex (a float compare-and-swap sum would).
 * Directions are unit vectors, summed at 2^-40 resolution: float32 values
 * >= 2^-16 go in exactly, and a valence of 2^20 still fits in 63 bits. Lengths
 * are scaled by len_scale = 2^40 / (longest |P_u| or |P_v| of the mesh), so the
 * same holds for them at any scene scale.
 *
 * The per-triangle solve runs in REAL = double where the device has it (-DUSE_FP64;
 * PoCL on a CPU does), from float64 positions and UVs uploaded for this one kernel:
 * it runs once per mesh, and float32 UVs cannot hold the differences it needs (a
 * triangle 1e-4 wide in UV near u = 0.5 keeps only 3 digits of its UV edges).
 */
#include "clbump.h"
#ifdef USE_FP64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define REAL double
#else
#define REAL float
#endif

#define FIX_DIR 1099511627776.0f /* 2^40 */
#define ACC_STRIDE 9             /* T.xyz, B.xyz, |P_u|, |P_v|, triangles */
#define UV_DET_EPS 1e-12f        /* as clbump.geometry.UV_DET_EPS (SCENE.md) */

__kernel void triangle_tangents(__global const int4 *faces, __global const REAL *pos, __global const REAL *uvs,
                                int nf, float len_scale, volatile __global long *acc) {
    int t = get_global_id(0);
    if (t >= nf) return;
    int4 f = faces[t];
    int a = f.x, b = f.y, c = f.z;
    REAL dp1x = pos[3 * b] - pos[3 * a], dp1y = pos[3 * b + 1] - pos[3 * a + 1], dp1z = pos[3 * b + 2] - pos[3 * a + 2];
    REAL dp2x = pos[3 * c] - pos[3 * a], dp2y = pos[3 * c + 1] - pos[3 * a + 1], dp2z = pos[3 * c + 2] - pos[3 * a + 2];
    REAL d1u = uvs[2 * b] - uvs[2 * a], d1v = uvs[2 * b + 1] - uvs[2 * a + 1];
    REAL d2u = uvs[2 * c] - uvs[2 * a], d2v = uvs[2 * c + 1] - uvs[2 * a + 1];
    REAL det = d1u * d2v - d2u * d1v;
    if (!(det > UV_DET_EPS || det < -UV_DET_EPS)) return; /* no P_u, P_v: contributes nothing */
    REAL inv = 1.0 / det;
    /* [dp1 dp2] = [P_u P_v] [[d1u d2u] [d1v d2v]] */
    REAL pux = (dp1x * d2v - dp2x * d1v) * inv, puy = (dp1y * d2v - dp2y * d1v) * inv, puz = (dp1z * d2v - dp2z * d1v) * inv;
    REAL pvx = (dp2x * d1u - dp1x * d2u) * inv, pvy = (dp2y * d1u - dp1y * d2u) * inv, pvz = (dp2z * d1u - dp1z * d2u) * inv;
    REAL lu = sqrt(pux * pux + puy * puy + puz * puz), lv = sqrt(pvx * pvx + pvy * pvy + pvz * pvz);
    if (!(lu > 0.0 && lv > 0.0) || !isfinite(lu) || !isfinite(lv)) return; /* zero 3D area */
    /* fixed point straight from REAL: convert_long_rte(x * 2^40) */
    long q[8] = {convert_long_rte(pux / lu * FIX_DIR), convert_long_rte(puy / lu * FIX_DIR),
                 convert_long_rte(puz / lu * FIX_DIR), convert_long_rte(pvx / lv * FIX_DIR),
                 convert_long_rte(pvy / lv * FIX_DIR), convert_long_rte(pvz / lv * FIX_DIR),
                 convert_long_rte(lu * len_scale), convert_long_rte(lv * len_scale)};
    int vs[3] = {a, b, c};
    for (int k = 0; k < 3; ++k) {
        volatile __global long *p = acc + (long)ACC_STRIDE * vs[k];
        for (int j = 0; j < 8; ++j) atom_add(p + j, q[j]);
        atom_add(p + 8, 1L);
    }
}

/* A right-handed orthonormal T, B for a unit N alone (Duff et al. 2017): the frame
 * of a vertex whose triangles gave no usable tangent. Valid, never NaN. */
static inline void frame_from_normal(float3 n, float3 *T, float3 *B) {
    float sgn = n.z >= 0.0f ? 1.0f : -1.0f;
    float a = -1.0f / (sgn + n.z);
    float b = n.x * n.y * a;
    *T = (float3)(1.0f + sgn * n.x * n.x * a, sgn * b, -sgn * n.x);
    *B = (float3)(b, sgn + n.y * n.y * a, -n.y);
}

/* tangents[v] = (T, sign), bitangents[v] = (B, 0) with B = sign (N x T);
 * lengths[v] = mean |P_u|, |P_v| over the vertex's triangles (0 if none).
 * counts[0] += vertices left frameless. */
__kernel void vertex_frames(__global const long *acc, __global const float4 *normals, int nv, float len_scale,
                            __global float4 *tangents, __global float4 *bitangents, __global float2 *lengths,
                            volatile __global int *counts) {
    int v = get_global_id(0);
    if (v < nv) {
        __global const long *a = acc + (long)ACC_STRIDE * v;
        float inv = 1.0f / FIX_DIR;
        float3 Ts = (float3)((float)a[0], (float)a[1], (float)a[2]) * inv;
        float3 Bs = (float3)((float)a[3], (float)a[4], (float)a[5]) * inv;
        float n_tri = (float)a[8];
        float3 N = normals[v].xyz;
        float3 T = Ts - N * dot3(N, Ts); /* Gram-Schmidt against the vertex normal */
        float tlen = SQRT(dot3(T, T));
        float3 B;
        float sign = 1.0f;
        /* Unit contributions: |T| is up to n_tri. Below 1e-4 of that they cancelled
         * (or lay along N): no meaningful direction is left. */
        if (n_tri > 0.0f && tlen > 1e-4f * n_tri) {
            T = T * (1.0f / tlen);
            B = cross3(N, T);
            sign = dot3(B, Bs) < 0.0f ? -1.0f : 1.0f; /* mirrored UVs: B along +dP/dv */
            B = B * sign;
        } else {
            frame_from_normal(N, &T, &B);
            atomic_inc(counts); /* rare: the shared counter is seldom contended */
        }
        tangents[v] = (float4)(T, sign);
        bitangents[v] = (float4)(B, 0.0f);
        float m = n_tri > 0.0f ? 1.0f / (n_tri * len_scale) : 0.0f;
        lengths[v] = (float2)((float)a[6] * m, (float)a[7] * m);
    }
}

/* The per-frame kernels below take eight vertices a work-item, one per float8 lane (tangent.cl
 * is built with clbump.h's default LANES = 8). One vertex a work-item, PoCL compiled them as
 * scalar code (two scalar divisions a vertex for the shift), far from their bandwidth floor:
 * 56 B a vertex in, 16 out. Each lane does the per-vertex operations in the same order, so the
 * same bits. Vertices v0 .. v0 + n - 1; a group past the mesh's end repeats its first vertex
 * (and clbump.h's STORE_LANES writes only the n). */
ALWAYS_INLINE Lanes4 vertex_lanes4(__global const float4 *a, int v0, int n) {
    float4 t[8];
    UNROLL for (int k = 0; k < 8; ++k) t[k] = a[k < n ? v0 + k : v0];
    return lanes_of_float4(t);
}
ALWAYS_INLINE Lanes4 vertex_lanes2(__global const float2 *a, int v0, int n) {
    float2 t[8];
    UNROLL for (int k = 0; k < 8; ++k) t[k] = a[k < n ? v0 + k : v0];
    return lanes_of_float2(t);
}
/* The unit light vector at each lane's vertex in its tangent frame: (L.T, L.B, L.N). */
ALWAYS_INLINE Lanes3 tangent_space_light_lanes(__global const float4 *pos, __global const float4 *normals,
                                               __global const float4 *tangents, __global const float4 *bitangents,
                                               int v0, int n, float4 light) {
    /* (clbump.h: the gathered shading computes the same at its corners, -DLIGHT_AT_CORNERS) */
    Lanes3 L = light.w != 0.0f ? point_light_lanes(vertex_lanes4(pos, v0, n), light) : splat3_lanes(light.xyz);
    return tangent_components_lanes(L, vertex_lanes4(tangents, v0, n), vertex_lanes4(bitangents, v0, n),
                                    vertex_lanes4(normals, v0, n));
}

/* Per frame, per vertex: the light in tangent space and the shift toward it.
 *   shifts[v] = (ds, dt, L_z, 0), (ds, dt) = eps (L_x / |P_u|, L_y / |P_v|):
 * a shift `shift` texels long in world terms (eps = shift * texel, SCENE.md).
 * A vertex without lengths (no usable triangle) gets no shift: no bump term. */
__kernel void shift_coords(__global const float4 *pos, __global const float4 *normals,
                           __global const float4 *tangents, __global const float4 *bitangents,
                           __global const float2 *lengths, int nv, float4 light, float eps,
                           __global float4 *shifts) {
    int v0 = get_global_id(0) * 8;
    if (v0 >= nv) return;
    int n = nv - v0 < 8 ? nv - v0 : 8;
    Lanes3 L = tangent_space_light_lanes(pos, normals, tangents, bitangents, v0, n, light);
    Lanes4 s = emboss_shift_lanes(L, vertex_lanes2(lengths, v0, n), eps);
    STORE_LANES(shifts, 1, 0, v0, n, s.x, s.y, s.z, 0.0f)
}

/* Per frame, per vertex, for the normal map: lights[v] = (L_x, L_y, L_z, 0). */
__kernel void tangent_light(__global const float4 *pos, __global const float4 *normals,
                            __global const float4 *tangents, __global const float4 *bitangents, int nv,
                            float4 light, __global float4 *lights) {
    int v0 = get_global_id(0) * 8;
    if (v0 >= nv) return;
    int n = nv - v0 < 8 ? nv - v0 : 8;
    Lanes3 L = tangent_space_light_lanes(pos, normals, tangents, bitangents, v0, n, light);
    STORE_LANES(lights, 1, 0, v0, n, L.x, L.y, L.z, 0.0f)
}
