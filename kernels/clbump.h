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
#define FLOOR8(x) floor(x)
#define TO_INT8(x) convert_int8(x)
#define TO_FLOAT8(x) convert_float8(x)
#else
#define SQRT(x) __builtin_sqrtf(x)
#define FLOOR(x) __builtin_floorf(x)
#define FLOOR8(x) __builtin_elementwise_floor(x) /* float8 floor, inline (the builtin floor is a call) */
#define TO_INT8(x) __builtin_convertvector((x), int8) /* truncation, like (int) on each lane */
#define TO_FLOAT8(x) __builtin_convertvector((x), float8)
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

/* ---- runs: image-space shading eight pixels at a time -------------------------------
 * PoCL does not vectorise the shading kernels across work-items (their texture taps
 * are gathers: POCL-NOTES), so they vectorise themselves. A work-item takes a run of
 * RUN = 8 pixels of a row and shades, for each distinct triangle in it (most runs hold
 * one or two), all its lanes at once in float8: the triangle's data is loaded once,
 * and only the texture taps stay scalar loads. Each lane computes the same floats in
 * the same order as the one-pixel code (IEEE operations lane by lane, no contraction),
 * so the glAccum-style one-pass-per-kernel emboss gives the same bits.
 * Lanes of other triangles are computed too, with barycentrics set to 0 (so their
 * texture coordinates are 0, a safe fetch), and then ignored. */
#define RUN 8
#define LANE_BITS (int8)(1, 2, 4, 8, 16, 32, 64, 128)

typedef struct {
    int c0, r, i0, n; /* first pixel (c0, r) and its index; n pixels (fewer at the right edge) */
    uint tri[RUN];    /* each pixel's triangle */
    uint8 tri8;       /* the same, as a vector */
    int todo;         /* bit k: pixel k is covered and its triangle not yet shaded */
} Run;

/* The work-item's run; false where it lies outside the image (the grid is padded). */
inline bool run_at(__global const ulong *vis, int width, int height, Run *run) {
    int c0 = get_global_id(0) * RUN, r = get_global_id(1);
    if (c0 >= width || r >= height) return false;
    run->c0 = c0;
    run->r = r;
    run->i0 = r * width + c0;
    run->n = width - c0 < RUN ? width - c0 : RUN;
    run->todo = 0;
    for (int k = 0; k < RUN; ++k) {
        ulong key = k < run->n ? vis[run->i0 + k] : NO_TRIANGLE;
        run->tri[k] = (uint)key;
        if (key != NO_TRIANGLE) run->todo |= 1 << k;
    }
    run->tri8 = (uint8)(run->tri[0], run->tri[1], run->tri[2], run->tri[3], run->tri[4], run->tri[5], run->tri[6],
                        run->tri[7]);
    return true;
}

/* The next triangle of the run, and its lanes (-1 in an int8 mask); false when none is left. */
inline bool run_next(Run *run, uint *t, int8 *lanes) {
    if (!run->todo) return false;
    int k = 0;
    while (!(run->todo & (1 << k))) ++k;
    *t = run->tri[k];
    int8 mine = (run->tri8 == (uint8)(*t)) & ((run->todo & LANE_BITS) != 0);
    int8 bits = mine & LANE_BITS;
    run->todo &= ~(bits.s0 | bits.s1 | bits.s2 | bits.s3 | bits.s4 | bits.s5 | bits.s6 | bits.s7);
    *lanes = mine;
    return true;
}

/* Perspective-correct barycentrics of triangle t at the run's samples: edge_values and
 * barycentrics above, lane by lane; 0 in the lanes that are not t's. */
typedef struct {
    float8 x, y, z;
} Bary8;

inline Bary8 run_barycentrics(__global const float4 *local_edges, uint t, const Run *run, float ox, float oy,
                              int8 lanes) {
    float4 e0 = local_edges[3 * t], e1 = local_edges[3 * t + 1], e2 = local_edges[3 * t + 2];
    float8 px = (TO_FLOAT8((int8)(run->c0) + (int8)(0, 1, 2, 3, 4, 5, 6, 7)) + ox) - e0.w;
    float py = ((float)run->r + oy) - e1.w;
    float8 E0 = e0.x * px + e0.y * py + e0.z, E1 = e1.x * px + e1.y * py + e1.z, E2 = e2.x * px + e2.y * py + e2.z;
    float8 inv = 1.0f / (E0 + E1 + E2);
    Bary8 b = {lanes ? E0 * inv : 0.0f, lanes ? E1 * inv : 0.0f, lanes ? E2 * inv : 0.0f};
    return b;
}

/* a0 b.x + a1 b.y + a2 b.z, as INTERP does it for one component */
inline float8 interp8(float a0, float a1, float a2, Bary8 b) { return a0 * b.x + a1 * b.y + a2 * b.z; }

/* texel_position and the bilinear fetch of a float texture, eight lanes at once (the
 * same operations as DEFINE_SAMPLE_BILINEAR); the four taps are gathered lane by lane.
 * FIELD picks a component of a vector texel (.w of the normal map), or nothing. */
#define GATHER8(tex, i, off, FIELD)                                                                  \
    (float8)(tex[i.s0 + (off)] FIELD, tex[i.s1 + (off)] FIELD, tex[i.s2 + (off)] FIELD, tex[i.s3 + (off)] FIELD, \
             tex[i.s4 + (off)] FIELD, tex[i.s5 + (off)] FIELD, tex[i.s6 + (off)] FIELD, tex[i.s7 + (off)] FIELD)

#ifdef WRAP_CLAMP
#define TEXEL_POSITION8(u, v, W, H, x, y)                                   \
    float8 x = CLAMPF((u) * (float)(W) - 0.5f, -1.5f, (float)(W) + 0.5f); \
    float8 y = CLAMPF((1.0f - (v)) * (float)(H) - 0.5f, -1.5f, (float)(H) + 0.5f);
#else
#define TEXEL_POSITION8(u, v, W, H, x, y)                              \
    float8 x = ((u) - FLOOR8(u)) * (float)(W) - 0.5f;                  \
    float8 y = (1.0f - ((v) - FLOOR8(v))) * (float)(H) - 0.5f;
#endif

#define DEFINE_SAMPLE_BILINEAR8(NAME, T, FIELD)                                                     \
    inline float8 NAME(__global const T *tex, int W, int H, float8 u, float8 v) {                   \
        TEXEL_POSITION8(u, v, W, H, x, y)                                                           \
        float8 x0f = FLOOR8(x), y0f = FLOOR8(y);                                                    \
        float8 fx = x - x0f, fy = y - y0f;                                                          \
        int stride = W + 2 * TEX_PAD;                                                               \
        int8 i = (TO_INT8(y0f) + TEX_PAD) * stride + TO_INT8(x0f) + TEX_PAD;                        \
        float8 top = GATHER8(tex, i, 0, FIELD) * (1.0f - fx) + GATHER8(tex, i, 1, FIELD) * fx;      \
        float8 bot = GATHER8(tex, i, stride, FIELD) * (1.0f - fx) + GATHER8(tex, i, stride + 1, FIELD) * fx; \
        return top * (1.0f - fy) + bot * fy;                                                        \
    }
DEFINE_SAMPLE_BILINEAR8(sample_bilinear8, float, )
DEFINE_SAMPLE_BILINEAR8(sample_bilinear8_w, float4, .w) /* the .w of a float4 texture */

/* Three-component vectors, eight lanes: what the one-pixel code does on float3. */
typedef struct {
    float8 x, y, z;
} Vec3x8;

/* a0 b.x + a1 b.y + a2 b.z of three corners' .xyz (INTERP, lane by lane) */
inline Vec3x8 interp3x8(float4 a0, float4 a1, float4 a2, Bary8 b) {
    Vec3x8 r = {interp8(a0.x, a1.x, a2.x, b), interp8(a0.y, a1.y, a2.y, b), interp8(a0.z, a1.z, a2.z, b)};
    return r;
}

inline float8 dot3x8(Vec3x8 a, Vec3x8 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }

inline float8 sqrt8(float8 x) {
#ifdef CHECKER
    return sqrt(x);
#else
    return (float8)(SQRT(x.s0), SQRT(x.s1), SQRT(x.s2), SQRT(x.s3), SQRT(x.s4), SQRT(x.s5), SQRT(x.s6), SQRT(x.s7));
#endif
}

/* unit3, lane by lane: a zero vector stays zero */
inline Vec3x8 unit3x8(Vec3x8 a) {
    float8 len2 = dot3x8(a, a);
    float8 inv = 1.0f / sqrt8(len2);
    int8 ok = len2 > 0.0f;
    Vec3x8 r = {ok ? a.x * inv : a.x, ok ? a.y * inv : a.y, ok ? a.z * inv : a.z};
    return r;
}

/* The bilinear fetch of a float2 or float4 texture, eight lanes: each tap is one vector
 * load per lane, transposed into a float8 per component. */
typedef struct {
    float8 x, y, z, w;
} Vec4x8;

#define TRANSPOSE8(t, c) (float8)(t[0].c, t[1].c, t[2].c, t[3].c, t[4].c, t[5].c, t[6].c, t[7].c)

#define DEFINE_TAPS8(NAME, T)                                                                    \
    inline void NAME(__global const T *tex, int8 i, int off, T *t) {                             \
        t[0] = tex[i.s0 + off]; t[1] = tex[i.s1 + off]; t[2] = tex[i.s2 + off]; t[3] = tex[i.s3 + off]; \
        t[4] = tex[i.s4 + off]; t[5] = tex[i.s5 + off]; t[6] = tex[i.s6 + off]; t[7] = tex[i.s7 + off]; \
    }
DEFINE_TAPS8(taps8_2, float2)
DEFINE_TAPS8(taps8_4, float4)

/* bilinear weights and the index of the top-left tap, as DEFINE_SAMPLE_BILINEAR */
#define BILINEAR_SETUP8(u, v, W, H)                                         \
    TEXEL_POSITION8(u, v, W, H, x, y)                                       \
    float8 x0f = FLOOR8(x), y0f = FLOOR8(y);                                \
    float8 fx = x - x0f, fy = y - y0f;                                      \
    int stride = W + 2 * TEX_PAD;                                           \
    int8 i = (TO_INT8(y0f) + TEX_PAD) * stride + TO_INT8(x0f) + TEX_PAD;

#define LERP2D8(c) \
    ((TRANSPOSE8(t00, c) * (1.0f - fx) + TRANSPOSE8(t01, c) * fx) * (1.0f - fy) + \
     (TRANSPOSE8(t10, c) * (1.0f - fx) + TRANSPOSE8(t11, c) * fx) * fy)

inline Vec4x8 sample_bilinear8_2(__global const float2 *tex, int W, int H, float8 u, float8 v) {
    BILINEAR_SETUP8(u, v, W, H)
    float2 t00[RUN], t01[RUN], t10[RUN], t11[RUN];
    taps8_2(tex, i, 0, t00); taps8_2(tex, i, 1, t01); taps8_2(tex, i, stride, t10); taps8_2(tex, i, stride + 1, t11);
    Vec4x8 r = {LERP2D8(x), LERP2D8(y), 0.0f, 0.0f};
    return r;
}

inline Vec4x8 sample_bilinear8_4(__global const float4 *tex, int W, int H, float8 u, float8 v) {
    BILINEAR_SETUP8(u, v, W, H)
    float4 t00[RUN], t01[RUN], t10[RUN], t11[RUN];
    taps8_4(tex, i, 0, t00); taps8_4(tex, i, 1, t01); taps8_4(tex, i, stride, t10); taps8_4(tex, i, stride + 1, t11);
    Vec4x8 r = {LERP2D8(x), LERP2D8(y), LERP2D8(z), LERP2D8(w)};
    return r;
}

inline float8 shade_value8(float8 ndotl, float albedo, float ambient, float intensity) {
    return CLAMPF(albedo * (ambient + intensity * MAXF(0.0f, ndotl)), 0.0f, 1.0f);
}

/* put_pixel for the run's n pixels */
inline void run_store(__global float *out, const Run *run, float8 value, float weight) {
    float v[RUN] = {value.s0, value.s1, value.s2, value.s3, value.s4, value.s5, value.s6, value.s7};
    for (int k = 0; k < run->n; ++k) put_pixel(out, run->i0 + k, v[k], weight);
}
