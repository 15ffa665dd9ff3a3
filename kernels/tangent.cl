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
 */
#include "clbump.h"

#define FIX_DIR 1099511627776.0f /* 2^40 */
#define ACC_STRIDE 9             /* T.xyz, B.xyz, |P_u|, |P_v|, triangles */
#define UV_DET_EPS 1e-12f        /* as clbump.geometry.UV_DET_EPS (SCENE.md) */

inline void add_fixed(volatile __global long *acc, float x, float scale) {
    atom_add(acc, convert_long_rte(x * scale));
}

__kernel void triangle_tangents(__global const int4 *faces, __global const float4 *pos,
                                __global const float2 *uvs, int nf, float len_scale,
                                volatile __global long *acc) {
    int t = get_global_id(0);
    if (t >= nf) return;
    int4 f = faces[t];
    float3 dp1 = pos[f.y].xyz - pos[f.x].xyz, dp2 = pos[f.z].xyz - pos[f.x].xyz;
    float2 d1 = uvs[f.y] - uvs[f.x], d2 = uvs[f.z] - uvs[f.x];
    float det = d1.x * d2.y - d2.x * d1.y;
    if (!(det > UV_DET_EPS || det < -UV_DET_EPS)) return; /* no P_u, P_v: contributes nothing */
    float inv = 1.0f / det;
    float3 Pu = (dp1 * d2.y - dp2 * d1.y) * inv;
    float3 Pv = (dp2 * d1.x - dp1 * d2.x) * inv;
    float lu = SQRT(dot3(Pu, Pu)), lv = SQRT(dot3(Pv, Pv));
    if (!(lu > 0.0f && lv > 0.0f) || !isfinite(lu) || !isfinite(lv)) return; /* zero 3D area */
    float3 tu = Pu * (1.0f / lu), tv = Pv * (1.0f / lv);
    int vs[3] = {f.x, f.y, f.z};
    for (int k = 0; k < 3; ++k) {
        volatile __global long *a = acc + (long)ACC_STRIDE * vs[k];
        add_fixed(a + 0, tu.x, FIX_DIR); add_fixed(a + 1, tu.y, FIX_DIR); add_fixed(a + 2, tu.z, FIX_DIR);
        add_fixed(a + 3, tv.x, FIX_DIR); add_fixed(a + 4, tv.y, FIX_DIR); add_fixed(a + 5, tv.z, FIX_DIR);
        add_fixed(a + 6, lu, len_scale); add_fixed(a + 7, lv, len_scale);
        atom_add(a + 8, 1L);
    }
}

/* A right-handed orthonormal T, B for a unit N alone (Duff et al. 2017): the frame
 * of a vertex whose triangles gave no usable tangent. Valid, never NaN. */
inline void frame_from_normal(float3 n, float3 *T, float3 *B) {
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
                            __global int *counts) {
    __local int frameless;
    int v = get_global_id(0);
    if (get_local_id(0) == 0) frameless = 0;
    barrier(CLK_LOCAL_MEM_FENCE);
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
            atomic_inc(&frameless);
        }
        tangents[v] = (float4)(T, sign);
        bitangents[v] = (float4)(B, 0.0f);
        float m = n_tri > 0.0f ? 1.0f / (n_tri * len_scale) : 0.0f;
        lengths[v] = (float2)((float)a[6] * m, (float)a[7] * m);
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    if (get_local_id(0) == 0) atomic_add(counts, frameless);
}

/* The unit light vector at vertex v in its tangent frame: (L.T, L.B, L.N). */
inline float3 tangent_space_light(__global const float4 *pos, __global const float4 *normals,
                                  __global const float4 *tangents, __global const float4 *bitangents, int v,
                                  float4 light) {
    float3 L;
    if (light.w != 0.0f) { /* point light (position relative to the mesh centre) */
        float3 d = light.xyz - pos[v].xyz;
        float len2 = dot3(d, d);
        /* a point light on the surface: no direction, so no light */
        L = len2 > 0.0f ? d * (1.0f / SQRT(len2)) : (float3)(0.0f, 0.0f, 0.0f);
    } else {
        L = light.xyz;
    }
    return (float3)(dot3(L, tangents[v].xyz), dot3(L, bitangents[v].xyz), dot3(L, normals[v].xyz));
}

/* Per frame, per vertex: the light in tangent space and the shift toward it.
 *   shifts[v] = (ds, dt, L_z, 0), (ds, dt) = eps (L_x / |P_u|, L_y / |P_v|):
 * a shift `shift` texels long in world terms (eps = shift * texel, SCENE.md).
 * A vertex without lengths (no usable triangle) gets no shift: no bump term. */
__kernel void shift_coords(__global const float4 *pos, __global const float4 *normals,
                           __global const float4 *tangents, __global const float4 *bitangents,
                           __global const float2 *lengths, int nv, float4 light, float eps,
                           __global float4 *shifts) {
    int v = get_global_id(0);
    if (v >= nv) return;
    float3 L = tangent_space_light(pos, normals, tangents, bitangents, v, light);
    float2 len = lengths[v];
    float ds = len.x > 0.0f ? eps * L.x / len.x : 0.0f;
    float dt = len.y > 0.0f ? eps * L.y / len.y : 0.0f;
    shifts[v] = (float4)(ds, dt, L.z, 0.0f);
}

/* Per frame, per vertex, for the normal map: lights[v] = (L_x, L_y, L_z, 0). */
__kernel void tangent_light(__global const float4 *pos, __global const float4 *normals,
                            __global const float4 *tangents, __global const float4 *bitangents, int nv,
                            float4 light, __global float4 *lights) {
    int v = get_global_id(0);
    if (v >= nv) return;
    lights[v] = (float4)(tangent_space_light(pos, normals, tangents, bitangents, v, light), 0.0f);
}
