/* clbump.h: helpers shared by every kernel source (expanded by clbump/runtime.py).
 *
 * PoCL from pip does not inline its math builtins on this CPU (POCL-NOTES.md):
 * fma, sqrt, floor, min, max, clamp, dot, normalize each become a call and stop
 * PoCL from vectorising across work-items. So the hot helpers are written out
 * by hand here. __builtin_sqrtf / __builtin_floorf do inline; a checker build
 * (Oclgrind, -DCHECKER) rejects them and gets the standard names instead.
 *
 * No FP contraction: the rasterizer relies on a*b + c being rounded twice, the
 * same way for both triangles of a shared edge (see raster.cl).
 */
#pragma OPENCL FP_CONTRACT OFF
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
#pragma OPENCL EXTENSION cl_khr_int64_extended_atomics : enable

#ifdef CHECKER
#define SQRT(x) sqrt(x)
#define FLOOR(x) floor(x)
#else
#define SQRT(x) __builtin_sqrtf(x)
#define FLOOR(x) __builtin_floorf(x)
#endif

#define MINF(a, b) ((a) < (b) ? (a) : (b))
#define MAXF(a, b) ((a) > (b) ? (a) : (b))
#define CLAMPF(x, lo, hi) MINF(MAXF((x), (lo)), (hi))

#define NO_TRIANGLE 0xffffffffffffffffUL /* empty visibility-buffer key */

inline float dot3(float3 a, float3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }

inline float3 cross3(float3 a, float3 b) {
    return (float3)(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
}

/* Unit vector; a zero vector stays zero (callers fall back before it matters). */
inline float3 unit3(float3 a) {
    float len2 = dot3(a, a);
    return len2 > 0.0f ? a * (1.0f / SQRT(len2)) : a;
}

/* ---- accumulation buffer (glAccum's operations, see accum.cl) ------------- */

/* acc[i] += v with a compare-and-swap loop: PoCL has no float atomics
 * (no cl_ext_float_atomics). The old value is read with an atomic too, so a
 * checker sees no race. Each pass adds into a pixel once, passes run in
 * order, so the sum's order, and every bit of it, is fixed. */
inline void accum_add(volatile __global float *acc, int i, float v) {
    volatile __global int *p = (volatile __global int *)(acc + i);
    int old = atomic_or(p, 0);
    for (;;) {
        int prev = atomic_cmpxchg(p, old, as_int(as_float(old) + v));
        if (prev == old) break;
        old = prev;
    }
}

/* ---- textures: the height map and the maps derived from it ---------------------
 * Textures are stored with TEX_PAD texels of border on every side, filled by the
 * host (numpy.pad, "wrap" for repeat, "edge" for clamp): a fetch is then a plain
 * index, with no wrap logic per tap (that logic cost more than the fetches, and it
 * kept PoCL from vectorising). texel() takes unpadded indices in [-3, W + 3). */
#define TEX_PAD 3

inline float texel(__global const float *h, int W, int x, int y) {
    return h[(y + TEX_PAD) * (W + 2 * TEX_PAD) + x + TEX_PAD];
}

/* Texel index with the scene's wrap mode (-DWRAP_CLAMP, else repeat); not in hot code. */
inline int wrap_texel(int i, int n) {
#ifdef WRAP_CLAMP
    return i < 0 ? 0 : (i >= n ? n - 1 : i);
#else
    int m = i % n;
    return m < 0 ? m + n : m;
#endif
}

/* Texel-space position of (u, v): x = u W - 0.5, y = (1 - v) H - 0.5 (SCENE.md),
 * brought where every tap of a fetch (x - 1 .. x + 2) falls in the padded texture.
 * Repeat: u and v are reduced to [0, 1) first, which also keeps float32's fraction
 * of u W for far-off UVs (u = 1e4). Clamp: x is clamped to [-1.5, W + 0.5]; past
 * that, every tap of the true position reads the edge texel anyway, so nothing changes. */
inline float2 texel_position(float2 uv, int W, int H) {
#ifdef WRAP_CLAMP
    float x = CLAMPF(uv.x * (float)W - 0.5f, -1.5f, (float)W + 0.5f);
    float y = CLAMPF((1.0f - uv.y) * (float)H - 0.5f, -1.5f, (float)H + 0.5f);
    return (float2)(x, y);
#else
    uv = uv - (float2)(FLOOR(uv.x), FLOOR(uv.y));
    return (float2)(uv.x * (float)W - 0.5f, (1.0f - uv.y) * (float)H - 0.5f);
#endif
}

/* Bilinear value at (u, v) of a padded texture of T: float (the height map), float2
 * (its difference texture), float4 (a derived normal map). One definition for the three. */
#define DEFINE_SAMPLE_BILINEAR(NAME, T)                                         \
    inline T NAME(__global const T *tex, int W, int H, float2 uv) {             \
        float2 t = texel_position(uv, W, H);                                    \
        float x0f = FLOOR(t.x), y0f = FLOOR(t.y);                               \
        float fx = t.x - x0f, fy = t.y - y0f;                                   \
        int stride = W + 2 * TEX_PAD;                                           \
        int i = ((int)y0f + TEX_PAD) * stride + (int)x0f + TEX_PAD;             \
        T top = tex[i] * (1.0f - fx) + tex[i + 1] * fx;                         \
        T bot = tex[i + stride] * (1.0f - fx) + tex[i + stride + 1] * fx;       \
        return top * (1.0f - fy) + bot * fy;                                    \
    }
DEFINE_SAMPLE_BILINEAR(sample_bilinear, float)
DEFINE_SAMPLE_BILINEAR(sample_bilinear2, float2)
DEFINE_SAMPLE_BILINEAR(sample_bilinear4, float4)

/* (dh/du, dh/dv) from the height-difference texture D (pipeline.HeightTexture.differences):
 * D[j][i] = ((h[j][i+1] - h[j][i-1]) W / 2, (h[j-1][i] - h[j+1][i]) H / 2). The bilinear
 * height at x + 1 and at x - 1 has the same weights on shifted texels, so the contract's
 * central difference h(u + 1/W) - h(u - 1/W) (times W/2) IS the bilinear of D at (u, v):
 * 4 taps instead of 12, the same function (float32 rounding apart). float32 is enough: h
 * is 16-bit at most, and the differences of texels one apart lose nothing beyond that. */
inline float2 height_gradient_fast(__global const float2 *diff, int W, int H, float2 uv) {
    return sample_bilinear2(diff, W, H, uv);
}

/* ---- visibility buffer -> barycentrics ------------------------------------ */

/* Edge values of triangle t at sample point (px, py), from setup's local edges:
 * E_i = e_i . (px - o.x, py - o.y, 1), the sign-normalised homogeneous edge
 * functions measured from the triangle's own origin o (precision: raster.cl). */
inline float3 edge_values(__global const float4 *local_edges, uint t, float px, float py) {
    float4 e0 = local_edges[3 * t], e1 = local_edges[3 * t + 1], e2 = local_edges[3 * t + 2];
    px -= e0.w;
    py -= e1.w;
    return (float3)(e0.x * px + e0.y * py + e0.z, e1.x * px + e1.y * py + e1.z, e2.x * px + e2.y * py + e2.z);
}

/* Perspective-correct barycentrics: in homogeneous rasterization E_i / sum E
 * already is the barycentric of the 3D point hit, no 1/w interpolation needed. */
inline float3 barycentrics(float3 E) {
    float inv = 1.0f / (E.x + E.y + E.z);
    return E * inv;
}

/* Image-space kernels run on a 2D grid of 8 x 8 work-groups, padded to cover the
 * image (PoCL has no non-uniform work-groups): pixel (c, r), index i, no division. */
#define PIXEL_OR_RETURN(width, height)                           \
    int c = get_global_id(0), r = get_global_id(1);               \
    if (c >= (width) || r >= (height)) return;                    \
    int i = r * (width) + c;

/* The visible surface at pixel (c, r): triangle, corners, barycentrics, side. */
typedef struct {
    uint t;      /* triangle index */
    int4 f;      /* its vertex indices; f.w = 1 where its UV area is (near) zero */
    float3 b;    /* perspective-correct barycentrics */
    float side;  /* +1 front face, -1 back face (SCENE.md: n is negated on back faces) */
} Hit;

inline bool visible_hit(__global const ulong *vis, __global const float4 *local_edges, __global const int4 *faces,
                        int c, int r, int width, float ox, float oy, Hit *hit) {
    ulong key = vis[r * width + c];
    if (key == NO_TRIANGLE) return false;
    hit->t = (uint)key;
    hit->f = faces[hit->t];
    hit->b = barycentrics(edge_values(local_edges, hit->t, (float)c + ox, (float)r + oy));
    hit->side = local_edges[3 * hit->t + 2].w; /* the facing, kept with the local edges by setup */
    return true;
}

#define INTERP(a, h) ((a)[(h).f.x] * (h).b.x + (a)[(h).f.y] * (h).b.y + (a)[(h).f.z] * (h).b.z)

/* Shading value of the contract: albedo (ambient + intensity max(0, n.L)), in [0, 1]. */
inline float shade_value(float ndotl, float albedo, float ambient, float intensity) {
    return CLAMPF(albedo * (ambient + intensity * MAXF(0.0f, ndotl)), 0.0f, 1.0f);
}

/* Write a pixel's value: straight into the image, or (-DOUT_ACCUM) into the
 * supersampling accumulation buffer with weight 1/k^2. */
inline void put_pixel(__global float *out, int i, float value, float weight) {
#ifdef OUT_ACCUM
    accum_add((volatile __global float *)out, i, value * weight);
#else
    out[i] = value;
#endif
}
