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

/* ---- the OpenCL C library's declarations (PoCL's CPU device) -------------------------
 * PoCL puts Clang's opencl-c.h in front of every program: 18,500 lines of declarations, whose
 * parsing was most of a small program's build (an empty kernel: 0.27-0.33 s, 0.02-0.03 s
 * without it; the default scene's three builds: 1.8-2.2 s, 1.1-1.3 without; bench/RESULTS.md).
 * Runtime.program skips it there with -D_OPENCL_H_ (its include guard) and -DDECLARED_BUILTINS.
 * PoCL still includes its base header (the types, as_type, FLT_MAX and the like), and the few
 * library functions the kernels call are declared here as opencl-c.h declares them,
 * overloadable and const where it has them const: the same mangled names in PoCL's library,
 * the same IR, and each kernel the same machine code (tests/test_warmup.py). Each name has
 * every overload that opencl-c.h gives it but half's, so that a call resolves as it would
 * there; a function not declared here does not build (an implicit declaration) rather than
 * convert its arguments silently. The checker keeps opencl-c.h. */
#ifdef DECLARED_BUILTINS
#define OVLD __attribute__((overloadable))
#define CNFN __attribute__((const))
#define WIDTHS(F, T) F(T) F(T##2) F(T##3) F(T##4) F(T##8) F(T##16)
#define INTEGER_TYPES(F) F(char) F(uchar) F(short) F(ushort) F(int) F(uint) F(long) F(ulong)
#define ELEMENT_TYPES(F) INTEGER_TYPES(F) F(float) F(double)

size_t OVLD CNFN get_global_id(uint dimindx);

#define DECLARE_SQRT_FLOOR(T) T OVLD CNFN sqrt(T); T OVLD CNFN floor(T);
WIDTHS(DECLARE_SQRT_FLOOR, float)
WIDTHS(DECLARE_SQRT_FLOOR, double)
/* isfinite: int for a scalar, a vector of the element's width for a vector */
#define DECLARE_ISFINITE(R, T) R OVLD CNFN isfinite(T);
#define VECTOR_PAIRS(F, R, T) F(R##2, T##2) F(R##3, T##3) F(R##4, T##4) F(R##8, T##8) F(R##16, T##16)
DECLARE_ISFINITE(int, float) VECTOR_PAIRS(DECLARE_ISFINITE, int, float)
DECLARE_ISFINITE(int, double) VECTOR_PAIRS(DECLARE_ISFINITE, long, double)

#define DECLARE_DOT_FLOAT(T) float OVLD CNFN dot(T, T);
#define DECLARE_DOT_DOUBLE(T) double OVLD CNFN dot(T, T);
WIDTHS(DECLARE_DOT_FLOAT, float) /* (8 and 16 lanes: PoCL's additions to opencl-c.h) */
WIDTHS(DECLARE_DOT_DOUBLE, double)
float3 OVLD CNFN cross(float3, float3);
float4 OVLD CNFN cross(float4, float4);
double3 OVLD CNFN cross(double3, double3);
double4 OVLD CNFN cross(double4, double4);

#define DECLARE_POPCOUNT(T) T OVLD CNFN popcount(T);
#define DECLARE_POPCOUNTS(T) WIDTHS(DECLARE_POPCOUNT, T)
INTEGER_TYPES(DECLARE_POPCOUNTS)

#define DECLARE_CONVERTS(T) long OVLD CNFN convert_long_rte(T); \
    float3 OVLD CNFN convert_float3(T##3); double3 OVLD CNFN convert_double3(T##3);
ELEMENT_TYPES(DECLARE_CONVERTS)

/* the atomics, on global and local memory (CL 1.2: no generic address space); atom_add for
 * 64-bit counts (cl_khr_int64_base_atomics) */
#define DECLARE_ATOMICS(T, SPACE) T OVLD atomic_add(volatile SPACE T *p, T val); \
    T OVLD atomic_inc(volatile SPACE T *p); T OVLD atomic_or(volatile SPACE T *p, T val); \
    T OVLD atomic_cmpxchg(volatile SPACE T *p, T cmp, T val);
#define DECLARE_ATOM_ADD(T, SPACE) T OVLD atom_add(volatile SPACE T *p, T val);
DECLARE_ATOMICS(int, __global) DECLARE_ATOMICS(uint, __global)
DECLARE_ATOMICS(int, __local) DECLARE_ATOMICS(uint, __local)
DECLARE_ATOM_ADD(int, __global) DECLARE_ATOM_ADD(uint, __global) DECLARE_ATOM_ADD(long, __global)
DECLARE_ATOM_ADD(ulong, __global) DECLARE_ATOM_ADD(int, __local) DECLARE_ATOM_ADD(uint, __local)
DECLARE_ATOM_ADD(long, __local) DECLARE_ATOM_ADD(ulong, __local)
#undef OVLD
#undef CNFN
#undef WIDTHS
#undef VECTOR_PAIRS
#undef INTEGER_TYPES
#undef ELEMENT_TYPES
#endif

#ifdef CHECKER
#define SQRT(x) sqrt(x)
#define FLOOR(x) floor(x)
#define FLOOR8(x) floor(x)
#define TO_INT8(x) convert_int8(x)
#define TO_FLOAT8(x) convert_float8(x)
#define TO_UINT8(x) convert_uint8(x)
#define TO_ULONG8(x) convert_ulong8(x)
#define LOAD_UNALIGNED4(v, p) ((v) = vload4(0, (p)))
#define STORE_UNALIGNED4(p, v) vstore4((v), 0, (p))
#define LOAD_UNALIGNED8(v, p) ((v) = vload8(0, (p)))
#define STORE_UNALIGNED8(p, v) vstore8((v), 0, (p))
#else
#define SQRT(x) __builtin_sqrtf(x)
#define FLOOR(x) __builtin_floorf(x)
#define FLOOR8(x) __builtin_elementwise_floor(x) /* float8 floor, inline (the builtin is a call) */
#define TO_INT8(x) __builtin_convertvector((x), int8) /* truncation, like (int) on each lane */
#define TO_FLOAT8(x) __builtin_convertvector((x), float8)
#define TO_UINT8(x) __builtin_convertvector((x), uint8) /* ulong8 -> low halves */
#define TO_ULONG8(x) __builtin_convertvector((x), ulong8)
/* 4- and 8-element loads and stores at any element alignment. Not vload4/vstore4: those are
 * calls into PoCL's builtin library, built for another target (POCL-NOTES), and with
 * wide vectors the two have disagreed on how to pass them (a wrong ulong8, a crash). */
#define LOAD_UNALIGNED4(v, p) __builtin_memcpy(&(v), (p), sizeof(v))
#define STORE_UNALIGNED4(p, v) __builtin_memcpy((p), &(v), sizeof(v))
#define LOAD_UNALIGNED8 LOAD_UNALIGNED4
#define STORE_UNALIGNED8 STORE_UNALIGNED4
#endif

/* The runs' helpers (below) are forced inline. Left to itself, PoCL's LLVM kept the
 * bilinear fetches, run_next, texture_coords and shading_normal_lanes as calls, their
 * float8 structs passed through memory and their unused lanes computed: at 256 x 256 on
 * the torus, perf counted 38 % of the emboss process's samples inside
 * sample_bilinear_lanes, 23 % of blinn's inside sample_bilinear2_lanes, and 32 % of the
 * 1M torus's gathered blinn inside run_next (optimisation log). With -DGATHER, run_next
 * inlined was 1.14x slower while the gathered loads' loop stayed rolled (UNROLL, below);
 * with it unrolled, inlining took the gathered shading to 0.82-0.95 of its time. Not in the
 * checker build: Oclgrind cannot run the noalias intrinsics forced inlining leaves. */
#ifdef CHECKER
#define ALWAYS_INLINE static inline
#else
#define ALWAYS_INLINE static inline __attribute__((always_inline))
#endif
/* Every function but the kernels is static, ALWAYS_INLINE's included: PoCL builds with
 * -Dinline= (inline defined away), so an inline function is an external definition, which
 * clang emits and optimises in every program that includes it, called or not. Static, only
 * those a program calls are emitted, and none is left once inlined: the default scene's three
 * builds took 0.43 s against 0.64, and every kernel compiled to the same bytes (bench/RESULTS.md,
 * thirtieth session; tests/test_runtime.py). One exception: shade.cl's geometric_normal_lanes. */

/* A hint to fetch the cache line at p (read, keep in all levels), or to fetch it for writing
 * (prefetchw: owned, so a store there need not wait to read it); none for the checker. */
#ifdef CHECKER
#define PREFETCH(p)
#define PREFETCH_FOR_WRITE(p)
#else
#define PREFETCH(p) __builtin_prefetch((p), 0, 3)
#define PREFETCH_FOR_WRITE(p) __builtin_prefetch((p), 1, 3)
#endif

/* A loop of a constant count written out. PoCL's compiler left some loops of 8 loads, one
 * per lane, rolled, their values going through the stack: unrolled, the gathered build's
 * (DEFINE_FETCH) took the gathered shading to 0.69-0.86 of its time, setup's to 0.79-0.81,
 * rasterize_small's to 0.93 (bench/RESULTS.md, optimisation log). Not the texture taps'
 * loop: unrolled, it made the 8-lane emboss 1.08-1.13x slower. */
#define UNROLL _Pragma("unroll")

#define MINF(a, b) ((a) < (b) ? (a) : (b))
#define MAXF(a, b) ((a) > (b) ? (a) : (b))
#define CLAMPF(x, lo, hi) MINF(MAXF((x), (lo)), (hi))

#define NO_TRIANGLE 0xffffffffffffffffUL /* empty visibility-buffer key */

static inline float dot3(float3 a, float3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }

static inline float3 cross3(float3 a, float3 b) {
    return (float3)(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
}

/* ---- accumulation buffer (glAccum's operations, see accum.cl) ------------- */

/* acc[i] += v with a compare-and-swap loop: PoCL has no float atomics
 * (no cl_ext_float_atomics). The old value is read with an atomic too, so a
 * checker sees no race. Each pass adds into a pixel once, passes run in
 * order, so the sum's order, and every bit of it, is fixed. */
static inline void accum_add(volatile __global float *acc, int i, float v) {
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

static inline float texel(__global const float *h, int W, int x, int y) {
    return h[(y + TEX_PAD) * (W + 2 * TEX_PAD) + x + TEX_PAD];
}

/* Texel index with the scene's wrap mode (-DWRAP_CLAMP, else repeat); not in hot code. */
static inline int wrap_texel(int i, int n) {
#ifdef WRAP_CLAMP
    return i < 0 ? 0 : (i >= n ? n - 1 : i);
#else
    int m = i % n;
    return m < 0 ? m + n : m;
#endif
}

/* ---- shading values -------------------------------------------------------------- */

/* Shading value of the contract: albedo (ambient + intensity max(0, n.L)), in [0, 1];
 * a macro, for one value or a vector of lanes alike. */
#define SHADE_VALUE(ndotl, albedo, ambient, intensity) \
    CLAMPF((albedo) * ((ambient) + (intensity) * MAXF(0.0f, (ndotl))), 0.0f, 1.0f)

/* Write a pixel's value: straight into the image, or (-DOUT_ACCUM) added into the
 * supersampling buffer with weight 1/k^2. A plain add, not accum_add: a sample offset's
 * kernel has one work-item per pixel, and the offsets' kernels run in order, so nothing
 * races and the sum's order is the same (and so its bits). Its two locked instructions a
 * pixel and offset had made the passes of 4 x 4 samples on the 1M torus 4x as long as
 * one sample's each (bench/RESULTS.md, optimisation log). */
static inline void put_pixel(__global float *out, int i, float value, float weight) {
#ifdef OUT_ACCUM
    out[i] += value * weight;
#else
    out[i] = value;
#endif
}

/* ---- runs: image-space shading, several pixels at a time ---------------------------
 * PoCL does not vectorise the shading kernels across work-items (their texture taps
 * are gathers: POCL-NOTES), so they vectorise themselves. With -DLANES=8 a work-item
 * takes a run of 8 pixels (4 x 2, below) and shades, for each distinct triangle in it, all
 * its lanes at once in float8: the triangle's data is loaded once, and only the
 * texture taps stay scalar loads. That pays where triangles cover many pixels; where
 * they are pixel-sized, most runs hold several triangles, each costing a whole
 * vector's work. There the host builds the same source with -DGATHER: a run's lanes are
 * shaded in one visit, each lane loading its own triangle's and vertices' data (more
 * loads in flight, the arithmetic still 8-wide); pipeline.shading_build picks one of the
 * two per frame. With -DLANES=1 a work-item takes one pixel in plain floats (emboss's
 * separate glAccum-style passes; the reference the tests compare the others with).
 * Each lane computes the same floats in the same order as one pixel does with
 * LANES=1 (IEEE operations lane by lane, no contraction): all three give the same bits,
 * and so do the glAccum-style one-pass-per-kernel emboss passes.
 * Lanes of other triangles (or of the background) are computed too, with barycentrics
 * set to 0 (so their texture coordinates are 0, a safe fetch), and then ignored. */
#ifndef LANES
#define LANES 8
#endif

/* WIDE_VECTORS: this build uses 512-bit vectors anyway, for the AVX-512 gathers of the texture
 * taps (-DTAP_GATHER_512, below). Elsewhere the kernels keep to 256-bit vectors, since 512-bit
 * instructions cost the 256-bit arithmetic around them: by Intel's optimization manual, while
 * they are in flight a server core fuses its port 1's vector units into port 0's, one vector
 * port fewer. Not counted here (no counters in the guest), but measured on the thirteenth
 * session's Xeon, in one process against the same bits (bench/RESULTS.md): with a run's
 * visibility keys in ulong4 halves instead of a ulong8 (a few 512-bit instructions a run) and
 * 256-bit transposes (lanes_of_float4), blinn's pass took 0.76-0.93 of its time on the small
 * meshes; with those and its coverage edges in double4 halves, setup on the 1M torus 0.81-0.87.
 * Where a pass gathers 512 bits wide anyway, the wide forms were the faster ones (the ulong8
 * keys 0.94-0.98, the float16 transposes 0.95-1.01). */
#if LANES == 8 && defined(__AVX2__) && !defined(CHECKER) && defined(TAP_GATHER)
#define TAPS_GATHERED 1 /* the texture taps are loaded by gathers (-DTAP_GATHER, below) */
#else
#define TAPS_GATHERED 0
#endif
#if TAPS_GATHERED && defined(__AVX512F__) && defined(TAP_GATHER_512)
#define WIDE_VECTORS 1
#else
#define WIDE_VECTORS 0
#endif

#if LANES == 8
typedef float8 lanef;
typedef int8 lanei;
typedef uint8 laneu;
#define LANE_BITS (int8)(1, 2, 4, 8, 16, 32, 64, 128)
#define LANES_OR(b) ((b).s0 | (b).s1 | (b).s2 | (b).s3 | (b).s4 | (b).s5 | (b).s6 | (b).s7)
/* lanes of type T (lanef, laneu) whose lane k is a[k] FIELD (an array of scalars, or of
 * vectors and a component) */
#define FROM_ARRAY(T, a, FIELD) \
    (T)(a[0] FIELD, a[1] FIELD, a[2] FIELD, a[3] FIELD, a[4] FIELD, a[5] FIELD, a[6] FIELD, a[7] FIELD)
#define TO_ARRAY(v) {v.s0, v.s1, v.s2, v.s3, v.s4, v.s5, v.s6, v.s7}
#define FLOOR_LANES(x) FLOOR8(x)
#define TO_INT_LANES(x) TO_INT8(x)
#define TO_FLOAT_LANES(x) TO_FLOAT8(x)
#elif LANES == 1
typedef float lanef;
typedef int lanei;
typedef uint laneu;
#define LANE_BITS 1
#define LANES_OR(b) (b)
#define FROM_ARRAY(T, a, FIELD) ((T)(a[0] FIELD))
#define TO_ARRAY(v) {v}
#define FLOOR_LANES(x) FLOOR(x)
#define TO_INT_LANES(x) ((int)(x))
#define TO_FLOAT_LANES(x) ((float)(x))
#else
#error "LANES must be 1 or 8"
#endif
#define RUN LANES

/* A lane mask (a comparison's: -1 where true, 0 where false) as bits, bit k for lane k, and
 * the lowest set bit of such bits (a loop where the checker has no ctz). With AVX the mask's
 * sign bits in one instruction (vmovmskps) instead of eight ORs: the 8-lane shading passes
 * took 0.92-0.96 of their time, setup drawing the 1M torus's small triangles 0.95 (the same
 * bits; bench/RESULTS.md, optimisation log). */
#if LANES == 8 && defined(__AVX__) && !defined(CHECKER)
#define MASK_BITS(m) __builtin_ia32_movmskps256(as_float8((int8)(m)))
#else
#define MASK_BITS(m) LANES_OR((m) & LANE_BITS)
#endif
#ifdef CHECKER
#define NEXT_BIT(bits) next_bit_loop(bits)
static inline int next_bit_loop(int bits) {
    int k = 0;
    while (!(bits & (1 << k))) ++k;
    return k;
}
#else
#define NEXT_BIT(bits) __builtin_ctz(bits)
#endif

/* A run's pixels: RUN_ROWS rows of RUN_COLS, lane k at column c0 + k % RUN_COLS of row
 * r + k / RUN_COLS. With 8 lanes a run is 4 x 2 pixels, not 8 x 1: where triangles are a
 * few pixels across, a squarer run spans fewer of them, and each one it spans costs a
 * visit, a whole vector's work. At 256 x 256 on the bench's 1k-4k-triangle meshes 4 x 2
 * took 0.71-0.85 of 8 x 1's time (the same bits; before the forced inlining above;
 * bench/RESULTS.md, optimisation log). */
#if LANES == 8
#define RUN_ROWS 2
#define LANE_COL (int8)(0, 1, 2, 3, 0, 1, 2, 3)
#define LANE_ROW (int8)(0, 0, 0, 0, 1, 1, 1, 1)
#else
#define RUN_ROWS 1
#define LANE_COL 0
#define LANE_ROW 0
#endif
#define RUN_COLS (RUN / RUN_ROWS)

typedef struct {
    int c0, r, i0; /* first pixel (c0, r) and its index */
    int width;     /* the image's: the next row of the run starts width pixels on */
    int whole;     /* whether all RUN pixels lie in the image (not at its right or bottom edge) */
    int inside;    /* bit k: pixel k lies in the image */
    laneu tri_lanes; /* each pixel's triangle, in lanes */
    int todo;        /* bit k: pixel k is covered and its triangle not yet shaded */
#if defined(GATHER) && defined(PREFETCH_NEXT)
    int has_ahead;   /* whether ahead_tri holds a later run's triangles (prefetch_ahead_triangles) */
    laneu ahead_tri; /* the triangles of the run PREFETCH_RUNS_AHEAD on in the row, 0 where background */
#endif
} Run;

/* How many runs ahead in its row a gathered run prefetches triangle data for (-DPREFETCH_NEXT,
 * prefetch_ahead_triangles): two, not the next run. Paired, light-only frames of the 1M
 * torus, the gathered shading at two runs ahead took 0.94-0.97 of its time at one (at 1024;
 * 0.90-1.03 at 256-2048; tori of 65,536 and 262,144 triangles at 256 and 512 0.73-1.03,
 * mostly under 0.97), and at three runs ahead 0.97-0.99 (bench/RESULTS.md, nineteenth
 * session). */
#define PREFETCH_RUNS_AHEAD 2

/* The index of the run's pixel k */
static inline int run_pixel(const Run *run, int k) { return run->i0 + (k / RUN_COLS) * run->width + k % RUN_COLS; }

#if LANES == 8
/* A whole run's keys, its two rows of four: each pixel's triangle (the key's low half), and
 * where there is a surface (-1). As two 256-bit halves unless the build uses 512-bit vectors
 * anyway (WIDE_VECTORS: a ulong8 is one 512-bit vector) */
ALWAYS_INLINE uint8 key_triangles(ulong4 top, ulong4 bottom) {
#if WIDE_VECTORS
    return TO_UINT8((ulong8)(top, bottom));
#else
    return (uint8)(__builtin_convertvector(top, uint4), __builtin_convertvector(bottom, uint4));
#endif
}
ALWAYS_INLINE int8 key_surfaces(ulong4 top, ulong4 bottom) {
#if WIDE_VECTORS
    return TO_INT8((ulong8)(top, bottom) != (ulong8)(NO_TRIANGLE));
#else
    return (int8)(__builtin_convertvector(top != (ulong4)(NO_TRIANGLE), int4),
                  __builtin_convertvector(bottom != (ulong4)(NO_TRIANGLE), int4));
#endif
}
#endif

/* The work-item's run; false where it lies outside the image (the grid is padded). */
ALWAYS_INLINE bool run_at(__global const ulong *vis, int width, int height, Run *run) {
    int c0 = get_global_id(0) * RUN_COLS, r = get_global_id(1) * RUN_ROWS;
    if (c0 >= width || r >= height) return false;
    int cols = width - c0 < RUN_COLS ? width - c0 : RUN_COLS, rows = height - r < RUN_ROWS ? height - r : RUN_ROWS;
    run->c0 = c0;
    run->r = r;
    run->i0 = r * width + c0;
    run->width = width;
    run->whole = cols == RUN_COLS && rows == RUN_ROWS;
    run->todo = 0;
#if LANES == 8
    if (run->whole) { /* a whole run: its keys in one load (32 B) a row, not 8 */
        ulong4 top, bottom;
        LOAD_UNALIGNED4(top, vis + run->i0);
        LOAD_UNALIGNED4(bottom, vis + run->i0 + width);
        run->inside = (1 << RUN) - 1;
        run->tri_lanes = key_triangles(top, bottom);
        run->todo = MASK_BITS(key_surfaces(top, bottom));
#if defined(GATHER) && defined(PREFETCH_NEXT)
        /* the run PREFETCH_RUNS_AHEAD on, whole, for prefetch_ahead_triangles */
        run->has_ahead = c0 + (PREFETCH_RUNS_AHEAD + 1) * RUN_COLS <= width;
        if (run->has_ahead) {
            LOAD_UNALIGNED4(top, vis + run->i0 + PREFETCH_RUNS_AHEAD * RUN_COLS);
            LOAD_UNALIGNED4(bottom, vis + run->i0 + PREFETCH_RUNS_AHEAD * RUN_COLS + width);
            /* triangle 0 (it exists when any pixel is covered) for the background: an address in the arrays */
            run->ahead_tri = key_surfaces(top, bottom) ? key_triangles(top, bottom) : (laneu)(0);
        }
#endif
        return true;
    }
#endif
#if defined(GATHER) && defined(PREFETCH_NEXT)
    run->has_ahead = 0;
#endif
    uint tri[RUN];
    run->inside = 0;
    for (int k = 0; k < RUN; ++k) {
        bool in = k % RUN_COLS < cols && k / RUN_COLS < rows;
        ulong key = in ? vis[run_pixel(run, k)] : NO_TRIANGLE;
        tri[k] = (uint)key;
        if (in) run->inside |= 1 << k;
        if (key != NO_TRIANGLE) run->todo |= 1 << k;
    }
    run->tri_lanes = FROM_ARRAY(laneu, tri, );
    return true;
}

/* Perspective-correct barycentrics of one triangle at a run's samples. */
typedef struct {
    lanef x, y, z;
} Bary;

/* Four-component vectors in lanes (a float4 texel or attribute per lane) */
typedef struct {
    lanef x, y, z, w;
} Lanes4;

/* Components of RUN texels, in lanes. With 8 lanes the transposes are written as the
 * even/odd shuffles they are (one shuffle per 8 values), not as 8 extracts each. */
ALWAYS_INLINE Lanes4 lanes_of_float(const float *t) {
    Lanes4 r = {FROM_ARRAY(lanef, t, ), 0.0f, 0.0f, 0.0f};
    return r;
}
ALWAYS_INLINE Lanes4 lanes_of_float2(const float2 *t) {
#if LANES == 8
    /* texels 0, 1 | 4, 5 and 2, 3 | 6, 7: each 128-bit half's even and odd floats are then its
     * lanes' x and y in order, one in-half shuffle each (vshufps) */
    float8 a = (float8)(t[0], t[1], t[4], t[5]), b = (float8)(t[2], t[3], t[6], t[7]);
    Lanes4 r = {__builtin_shufflevector(a, b, 0, 2, 8, 10, 4, 6, 12, 14),
                __builtin_shufflevector(a, b, 1, 3, 9, 11, 5, 7, 13, 15), 0.0f, 0.0f};
#else
    Lanes4 r = {t[0].x, t[0].y, 0.0f, 0.0f};
#endif
    return r;
}
ALWAYS_INLINE Lanes4 lanes_of_float4(const float4 *t) {
#if LANES == 8 && WIDE_VECTORS /* (in a build that uses 512-bit vectors anyway: 0.95-1.01 of the pass's time) */
    float16 a = (float16)(t[0], t[1], t[2], t[3]), b = (float16)(t[4], t[5], t[6], t[7]);
    float8 ae = a.even, ao = a.odd, be = b.even, bo = b.odd; /* (x, z) and (y, w) interleaved */
    Lanes4 r = {(float8)(ae.even, be.even), (float8)(ao.even, bo.even), (float8)(ae.odd, be.odd),
                (float8)(ao.odd, bo.odd)};
#elif LANES == 8
    /* a 4 x 4 transpose in each 128-bit half (float4s k and k + 4 side by side), all in 256-bit
     * vectors: through float16s the shuffles are 512-bit instructions, which cost the arithmetic
     * around them a vector port (WIDE_VECTORS): setup took 0.87 of its time without them */
    float8 r0 = (float8)(t[0], t[4]), r1 = (float8)(t[1], t[5]), r2 = (float8)(t[2], t[6]), r3 = (float8)(t[3], t[7]);
    float8 a = __builtin_shufflevector(r0, r1, 0, 8, 1, 9, 4, 12, 5, 13);   /* x0 x1 y0 y1 | x4 x5 y4 y5 */
    float8 b = __builtin_shufflevector(r0, r1, 2, 10, 3, 11, 6, 14, 7, 15); /* z0 z1 w0 w1 | z4 z5 w4 w5 */
    float8 c = __builtin_shufflevector(r2, r3, 0, 8, 1, 9, 4, 12, 5, 13);   /* x2 x3 y2 y3 | x6 x7 y6 y7 */
    float8 d = __builtin_shufflevector(r2, r3, 2, 10, 3, 11, 6, 14, 7, 15);
    Lanes4 r = {__builtin_shufflevector(a, c, 0, 1, 8, 9, 4, 5, 12, 13), __builtin_shufflevector(a, c, 2, 3, 10, 11, 6, 7, 14, 15),
                __builtin_shufflevector(b, d, 0, 1, 8, 9, 4, 5, 12, 13), __builtin_shufflevector(b, d, 2, 3, 10, 11, 6, 7, 14, 15)};
#else
    Lanes4 r = {t[0].x, t[0].y, t[0].z, t[0].w};
#endif
    return r;
}

#if LANES == 8
/* Lanes (x, y, z, w) back to 8 float4s, float4 k = (x_k, y_k, z_k, w_k): the inverse of
 * lanes_of_float4, as interleaving shuffles (extracting the 32 values one by one cost
 * raster.cl's setup more than all its arithmetic), each within 128-bit halves (vunpcklps,
 * vunpcklpd and their high forms): result r's low half is float4 r, its high half float4 r + 4. */
ALWAYS_INLINE void float4_of_lanes(float8 x, float8 y, float8 z, float8 w, float4 *t) {
    float8 xy_lo = __builtin_shufflevector(x, y, 0, 8, 1, 9, 4, 12, 5, 13);   /* x0 y0 x1 y1 | x4 y4 x5 y5 */
    float8 xy_hi = __builtin_shufflevector(x, y, 2, 10, 3, 11, 6, 14, 7, 15); /* x2 y2 x3 y3 | x6 y6 x7 y7 */
    float8 zw_lo = __builtin_shufflevector(z, w, 0, 8, 1, 9, 4, 12, 5, 13);
    float8 zw_hi = __builtin_shufflevector(z, w, 2, 10, 3, 11, 6, 14, 7, 15);
    float8 r0 = __builtin_shufflevector(xy_lo, zw_lo, 0, 1, 8, 9, 4, 5, 12, 13);   /* float4s 0 | 4 */
    float8 r1 = __builtin_shufflevector(xy_lo, zw_lo, 2, 3, 10, 11, 6, 7, 14, 15); /* 1 | 5 */
    float8 r2 = __builtin_shufflevector(xy_hi, zw_hi, 0, 1, 8, 9, 4, 5, 12, 13);   /* 2 | 6 */
    float8 r3 = __builtin_shufflevector(xy_hi, zw_hi, 2, 3, 10, 11, 6, 7, 14, 15); /* 3 | 7 */
    t[0] = r0.lo, t[4] = r0.hi, t[1] = r1.lo, t[5] = r1.hi, t[2] = r2.lo, t[6] = r2.hi, t[3] = r3.lo, t[7] = r3.hi;
}

/* out[stride (t0 + k) + offset] = (X, Y, Z, W) of lane k, for the lanes k of `bits` (raster.cl's
 * setup: the local edges that a frame reads); STORE_LANES for k < n (setup's other arrays,
 * tangent.cl's per-vertex kernels); STORE_WHERE the same of a float4 `value` written in k (the
 * faces kept with the local edges). A whole group's loop has a constant count (2-5 % of setup,
 * A/B, against one loop for both), unrolled (UNROLL: left rolled, its values went through the
 * stack; 0.93 of setup's time on the 1M torus); its stores are non-temporal with -DSTREAM_STORES
 * (raster.cl). */
#ifdef STREAM_STORES
#define STORE_WHOLE(p, v) __builtin_nontemporal_store((v), (p))
#else
#define STORE_WHOLE(p, v) (*(p) = (v))
#endif
#define STORE_WHERE(out, stride, offset, t0, bits, value)                                         \
    {                                                                                             \
        if ((bits) == 0xff)                                                                       \
            UNROLL for (int k = 0; k < 8; ++k) STORE_WHOLE(&(out)[(stride) * ((t0) + k) + (offset)], (value)); \
        else                                                                                      \
            for (int b_ = (bits); b_; b_ &= b_ - 1) {                                             \
                int k = NEXT_BIT(b_);                                                             \
                (out)[(stride) * ((t0) + k) + (offset)] = (value);                                \
            }                                                                                     \
    }
#define STORE_LANES_WHERE(out, stride, offset, t0, bits, X, Y, Z, W) \
    {                                                                \
        float4 texels[8];                                            \
        float4_of_lanes((X), (Y), (Z), (W), texels);                 \
        STORE_WHERE(out, stride, offset, t0, bits, texels[k])        \
    }
#define STORE_LANES(out, stride, offset, t0, n, X, Y, Z, W) \
    STORE_LANES_WHERE(out, stride, offset, t0, (1 << (n)) - 1, X, Y, Z, W)
#endif

/* Per-triangle and per-vertex data as a visit of a run holds it: with one triangle per
 * visit, in its own types (one load; the arithmetic broadcasts it to the lanes, and with one
 * lane stays whole-vector); with -DGATHER, each lane its own, in lanes. */
#ifdef GATHER
#if LANES != 8
#error "GATHER needs LANES=8"
#endif
typedef Lanes4 Attr4;
typedef Lanes4 Attr2; /* .x, .y (.z, .w are 0) */
typedef lanef Attr1;
typedef lanei AttrI;
#else
typedef float4 Attr4;
typedef float2 Attr2;
typedef float Attr1;
typedef int AttrI;
#endif

/* A[idx] for the visit's lanes as Attr4 / Attr2: one load, or (-DGATHER) a load per lane's
 * own index, transposed into lanes. */
#ifdef GATHER
#define DEFINE_FETCH(NAME, T, ATTR)                                \
    ALWAYS_INLINE ATTR NAME(__global const T *a, AttrI idx) {     \
        int at[RUN] = TO_ARRAY(idx);                              \
        T t[RUN];                                                 \
        UNROLL for (int k = 0; k < RUN; ++k) t[k] = a[at[k]];     \
        return lanes_of_##T(t);                                   \
    }
#else
#define DEFINE_FETCH(NAME, T, ATTR) \
    ALWAYS_INLINE ATTR NAME(__global const T *a, AttrI idx) { return a[idx]; }
#endif
DEFINE_FETCH(fetch4, float4, Attr4)
DEFINE_FETCH(fetch2, float2, Attr2)

/* The visible surface of a run, a visit at a time: the lanes of one triangle, or with
 * -DGATHER all the run's covered lanes at once, each with its own triangle. Gathering pays
 * where triangles are pixel-sized: a run then holds several, and a visit for each would
 * cost a whole vector's work per triangle (the host picks the build:
 * pipeline.shading_build). */
typedef struct {
    lanei lanes; /* the run's pixels this visit shades: nonzero in those lanes */
    Bary b;      /* perspective-correct barycentrics there (run_next); 0 elsewhere */
    Attr1 side;  /* +1 front face, -1 back face */
    AttrI bump;  /* true where the triangle has P_u, P_v (its UV area is not near zero) */
    AttrI t;     /* the triangle */
    AttrI v[3];  /* its corners' vertex indices */
} RunHit;

/* Edge values at the samples, from setup's local edges: E_i = e_i . (px - o.x, py - o.y, 1),
 * the sign-normalised homogeneous edge functions measured from the triangle's own origin
 * o (precision: raster.cl). In homogeneous rasterization E_i / sum E already is the
 * perspective-correct barycentric of the 3D point hit: no 1/w interpolation needed. */
ALWAYS_INLINE void visit_barycentrics(const Run *run, RunHit *hit, Attr4 e0, Attr4 e1, Attr4 e2, float ox, float oy) {
    lanef px = (TO_FLOAT_LANES(run->c0 + LANE_COL) + ox) - e0.w;
    lanef py = (TO_FLOAT_LANES(run->r + LANE_ROW) + oy) - e1.w;
    lanef E0 = e0.x * px + e0.y * py + e0.z, E1 = e1.x * px + e1.y * py + e1.z, E2 = e2.x * px + e2.y * py + e2.z;
    lanef inv = 1.0f / (E0 + E1 + E2);
    hit->b.x = hit->lanes ? E0 * inv : 0.0f;
    hit->b.y = hit->lanes ? E1 * inv : 0.0f;
    hit->b.z = hit->lanes ? E2 * inv : 0.0f;
    hit->side = e2.w; /* the facing, kept with the local edges by setup */
}

/* Prefetch, for a later run in the row (PREFETCH_RUNS_AHEAD), its triangles' entries of a
 * per-triangle array of `stride` float4s each (1, 2 or 4: 16, 32 or 64 bytes), each one line,
 * PoCL's buffers being aligned to 128 bytes. (While the local edges were 48 bytes, which can
 * straddle two lines, their last float4's line was prefetched too; without a second prefetch of
 * a line already asked for, blinn's pass with its corner records took 0.88-0.90 of its time on
 * the 1M torus at 256, 0.97-1.00 at 512.) Only in the gathered build of a large mesh (-DGATHER
 * -DPREFETCH_NEXT, which the host gives from pipeline.PREFETCH_MIN_TRIANGLES); elsewhere nothing.
 * Gathered, every lane reads its own triangle's data, and on a large mesh that misses the cache:
 * on the 1M-triangle torus at 1024 x 1024 each pixel has another triangle, ~100 MB of their data
 * in all. That run is a later work-item of the group (PoCL runs a group's items in order along x),
 * which starts some hundreds of nanoseconds later, time for the lines to arrive. There the faces'
 * and local edges' prefetch for the next run took the gathered shading to 0.71-0.80 of its time,
 * blinn's P_u, P_v besides to 0.71; prefetching the vertices' data (in first-use order,
 * pipeline.first_use_order) gained nothing. On a 4,096-triangle mesh, whose data is in the cache
 * anyway, the prefetches made blinn up to 1.15x slower (bench/RESULTS.md, optimisation log). */
ALWAYS_INLINE void prefetch_ahead_triangles(const Run *run, __global const float4 *a, int stride) {
#if defined(GATHER) && defined(PREFETCH_NEXT)
    if (!run->has_ahead) return;
    uint t[RUN] = TO_ARRAY(run->ahead_tri);
    for (int k = 0; k < RUN; ++k) PREFETCH(a + stride * t[k]);
#endif
}

/* A triangle's local edges, as setup stores them (raster.cl, store_local_edges) for the
 * triangles shading can visit: LOCAL_EDGE_FLOAT4S float4s, one cache line,
 *   e0 = (l0, origin x), e1 = (l1, origin y), e2 = (l2, the facing),
 *   e3 = the face (its int4's bits: the corners' vertex indices and the UV-degenerate flag).
 * A visit reads what it needs of its triangle from that line: where triangles are pixel-sized
 * (the gathered build) each lane's 48 bytes of edges had straddled two lines half the time,
 * and its face had been a line of its own. Light-only frames of the 1M torus took 0.79-0.93 of
 * their time at 256 and 512 and 0.86-0.99 at 1024 (the small meshes' 0.94-1.04: their data is
 * in the caches); its full frames 1.00-1.04, setup writing 64 bytes a stored triangle instead
 * of 48 (1.05-1.08 of its time; bench/RESULTS.md, optimisation log, twenty-fifth session). */
#define LOCAL_EDGE_FLOAT4S 4
#define LOCAL_EDGE_FACE 3 /* the face's float4 */

#ifdef GATHER
/* The visit's corners' vertex indices, and its bump flags, from the faces kept with the local
 * edges: each lane its own */
ALWAYS_INLINE void gathered_corners(RunHit *hit, __global const float4 *local_edges) {
    Lanes4 f = fetch4(local_edges + LOCAL_EDGE_FACE, LOCAL_EDGE_FLOAT4S * hit->t); /* the int4 face's bits */
    hit->v[0] = as_int8(f.x), hit->v[1] = as_int8(f.y), hit->v[2] = as_int8(f.z);
    hit->bump = as_int8(f.w) == 0;
}
#endif

/* The next visit of the run; false when every covered pixel is shaded. With -DRUN_WITHOUT_FACES
 * (gathered only: a kernel whose per-triangle records hold what its visits need, shade.cl) the
 * visit's corners (hit->v) and bump flags are not loaded. */
ALWAYS_INLINE bool run_next(Run *run, __global const float4 *local_edges, float ox, float oy, RunHit *hit) {
    if (!run->todo) return false;
#ifdef GATHER /* every covered lane at once, each loading its own triangle */
    hit->lanes = (run->todo & LANE_BITS) != 0;
    uint tri[RUN] = TO_ARRAY(run->tri_lanes);
    /* a real triangle in every lane, for safe loads: the background's lanes take the first one's */
    hit->t = as_int8(hit->lanes ? run->tri_lanes : (laneu)(tri[NEXT_BIT(run->todo)]));
    run->todo = 0;
    prefetch_ahead_triangles(run, local_edges, LOCAL_EDGE_FLOAT4S); /* (their faces in the same line) */
#ifndef RUN_WITHOUT_FACES
    gathered_corners(hit, local_edges);
#endif
#else
#ifdef RUN_WITHOUT_FACES
#error "RUN_WITHOUT_FACES needs GATHER"
#endif
#if LANES == 1 /* one pixel, covered: its triangle, once (no loop left for the compiler to keep) */
    uint t = run->tri_lanes;
    hit->lanes = 1;
    run->todo = 0;
#else
    uint tri[RUN] = TO_ARRAY(run->tri_lanes);
    uint t = tri[NEXT_BIT(run->todo)]; /* the first pixel not yet shaded */
    hit->lanes = (run->tri_lanes == (laneu)(t)) & ((run->todo & LANE_BITS) != 0);
    run->todo &= ~MASK_BITS(hit->lanes);
#endif
    int4 f = as_int4(local_edges[LOCAL_EDGE_FLOAT4S * t + LOCAL_EDGE_FACE]);
    hit->t = t;
    hit->v[0] = f.x, hit->v[1] = f.y, hit->v[2] = f.z;
    hit->bump = f.w == 0;
#endif
    AttrI at = LOCAL_EDGE_FLOAT4S * hit->t; /* the triangle's local edges */
    visit_barycentrics(run, hit, fetch4(local_edges, at), fetch4(local_edges + 1, at), fetch4(local_edges + 2, at), ox,
                       oy);
    return true;
}

/* Whether any lane of the visit has a bump (P_u, P_v) */
#ifdef GATHER
#define ANY_BUMP(hit) MASK_BITS((hit).bump & (hit).lanes)
#else
#define ANY_BUMP(hit) ((hit).bump)
#endif

/* corner c's (0, 1, 2) attribute from a per-vertex array */
#define CORNER4(a, hit, c) fetch4((a), (hit)->v[c])
#define CORNER2(a, hit, c) fetch2((a), (hit)->v[c])

/* Three-component vectors in lanes: what one pixel does on float3. */
typedef struct {
    lanef x, y, z;
} Lanes3;

/* a0 b.x + a1 b.y + a2 b.z of one component of three corners, lane by lane */
ALWAYS_INLINE lanef interp_lanes(Attr1 a0, Attr1 a1, Attr1 a2, Bary b) { return a0 * b.x + a1 * b.y + a2 * b.z; }

/* The visit's interpolated texture coordinates (u, v) */
ALWAYS_INLINE void texture_coords(RunHit hit, __global const float2 *uvs, lanef *u, lanef *v) {
    Attr2 uv0 = CORNER2(uvs, &hit, 0), uv1 = CORNER2(uvs, &hit, 1), uv2 = CORNER2(uvs, &hit, 2);
    *u = interp_lanes(uv0.x, uv1.x, uv2.x, hit.b);
    *v = interp_lanes(uv0.y, uv1.y, uv2.y, hit.b);
}

/* The same of an attribute's first three components. */
ALWAYS_INLINE Lanes3 interp3_lanes(Attr4 a0, Attr4 a1, Attr4 a2, Bary b) {
#if LANES == 1 /* the same operations on a float4 at once */
    float4 a = a0 * b.x + a1 * b.y + a2 * b.z;
    Lanes3 r = {a.x, a.y, a.z};
#else
    Lanes3 r = {interp_lanes(a0.x, a1.x, a2.x, b), interp_lanes(a0.y, a1.y, a2.y, b), interp_lanes(a0.z, a1.z, a2.z, b)};
#endif
    return r;
}

/* The three corners' attribute, interpolated (its first three components) */
#define INTERP3_CORNERS(a, hit) \
    interp3_lanes(CORNER4(a, hit, 0), CORNER4(a, hit, 1), CORNER4(a, hit, 2), (hit)->b)

/* An attribute's first three components */
ALWAYS_INLINE Lanes3 xyz_lanes(Attr4 a) {
    Lanes3 r = {a.x, a.y, a.z};
    return r;
}

/* The same vector in every lane */
ALWAYS_INLINE Lanes3 splat3_lanes(float3 a) {
    Lanes3 r = {a.x, a.y, a.z};
    return r;
}

ALWAYS_INLINE lanef dot3_lanes(Lanes3 a, Lanes3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }

/* a x b, lane by lane (cross3's operations) */
ALWAYS_INLINE Lanes3 cross3_lanes(Lanes3 a, Lanes3 b) {
    Lanes3 r = {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
    return r;
}

ALWAYS_INLINE lanef sqrt_lanes(lanef x) {
#if LANES == 1 || defined(CHECKER)
    return SQRT(x);
#else
    return (float8)(SQRT(x.s0), SQRT(x.s1), SQRT(x.s2), SQRT(x.s3), SQRT(x.s4), SQRT(x.s5), SQRT(x.s6), SQRT(x.s7));
#endif
}

/* The light at vertices, lane by lane: tangent.cl's per-frame pass over every vertex, and the
 * gathered shading of a fine mesh in a small image, which computes it at its visits' corners
 * instead (-DLIGHT_AT_CORNERS, below). The same operations in the same order in both, so the
 * same bits. */

/* The unit vector toward a point light (position relative to the mesh centre) from positions
 * p; zero where the light is on the surface (no direction, so no light). */
ALWAYS_INLINE Lanes3 point_light_lanes(Lanes4 p, float4 light) {
    Lanes3 d = {light.x - p.x, light.y - p.y, light.z - p.z};
    lanef len2 = dot3_lanes(d, d);
    lanef inv = 1.0f / sqrt_lanes(len2);
    lanei lit = len2 > 0.0f;
    Lanes3 l = {lit ? d.x * inv : 0.0f, lit ? d.y * inv : 0.0f, lit ? d.z * inv : 0.0f};
    return l;
}

/* L in the tangent frame (T, B, N): (L.T, L.B, L.N) */
ALWAYS_INLINE Lanes3 tangent_components_lanes(Lanes3 L, Lanes4 T, Lanes4 B, Lanes4 N) {
    Lanes3 T3 = {T.x, T.y, T.z}, B3 = {B.x, B.y, B.z}, N3 = {N.x, N.y, N.z};
    Lanes3 r = {dot3_lanes(L, T3), dot3_lanes(L, B3), dot3_lanes(L, N3)};
    return r;
}

/* Emboss's per-vertex (ds, dt, L_z, 0) from the tangent-space light L and the vertex's mean
 * |P_u|, |P_v| (len): (ds, dt) = eps (L_x / |P_u|, L_y / |P_v|); no lengths, no shift.
 * Held to +-UV_LIMIT as the texture coordinates are (pipeline.UV_LIMIT: the same lookups, and
 * finite: a |P_u| of 1e-40 beside the mesh's mean texel had made it infinite, and CLAMPF takes
 * NaN to the limit too). */
#define UV_LIMIT 0x1p24f
ALWAYS_INLINE Lanes4 emboss_shift_lanes(Lanes3 L, Lanes4 len, float eps) {
    lanef ds = len.x > 0.0f ? eps * L.x / len.x : 0.0f;
    lanef dt = len.y > 0.0f ? eps * L.y / len.y : 0.0f;
    Lanes4 r = {CLAMPF(ds, -UV_LIMIT, UV_LIMIT), CLAMPF(dt, -UV_LIMIT, UV_LIMIT), L.z, 0.0f};
    return r;
}

#if defined(GATHER) && defined(LIGHT_AT_CORNERS)
/* -DLIGHT_AT_CORNERS (pipeline.light_at_corners: the gathered build where the mesh has many
 * more vertices than the image has pixels): corner c's tangent-space light, computed at the
 * visit from the vertex's frame, instead of read from the per-frame pass's output. That pass
 * reads 48-64 B of every vertex, 525,312 on the 1M torus, to serve 65,536 pixels at 256 x 256. */
ALWAYS_INLINE Attr4 corner_tangent_light(const RunHit *hit, int c, __global const float4 *pos,
                                         __global const float4 *normals, __global const float4 *tangents,
                                         __global const float4 *bitangents, float4 light) {
    Lanes3 L = light.w != 0.0f ? point_light_lanes(CORNER4(pos, hit, c), light) : splat3_lanes(light.xyz);
    Lanes3 l = tangent_components_lanes(L, CORNER4(tangents, hit, c), CORNER4(bitangents, hit, c),
                                        CORNER4(normals, hit, c));
    Attr4 r = {l.x, l.y, l.z, 0.0f}; /* as the per-frame pass stores it (tangent.cl) */
    return r;
}
#endif

/* Unit vectors, lane by lane; a zero vector stays zero (callers fall back before it matters). */
ALWAYS_INLINE Lanes3 unit3_lanes(Lanes3 a) {
    lanef len2 = dot3_lanes(a, a);
    lanef inv = 1.0f / sqrt_lanes(len2);
    lanei ok = len2 > 0.0f;
    Lanes3 r = {ok ? a.x * inv : a.x, ok ? a.y * inv : a.y, ok ? a.z * inv : a.z};
    return r;
}

/* Texel-space position of (u, v), lane by lane: x = u W - 0.5, y = (1 - v) H - 0.5 (SCENE.md),
 * brought where every tap of a fetch (x - 1 .. x + 2) falls in the padded texture.
 * Repeat: u and v are reduced to [0, 1) first, which also keeps float32's fraction
 * of u W for far-off UVs (u = 1e4). Clamp: x is clamped to [-1.5, W + 0.5]; past
 * that, every tap of the true position reads the edge texel anyway, so nothing changes. */
#ifdef WRAP_CLAMP
#define TEXEL_POSITION_LANES(u, v, W, H, x, y)                             \
    lanef x = CLAMPF((u) * (float)(W) - 0.5f, -1.5f, (float)(W) + 0.5f);  \
    lanef y = CLAMPF((1.0f - (v)) * (float)(H) - 0.5f, -1.5f, (float)(H) + 0.5f);
#else
#define TEXEL_POSITION_LANES(u, v, W, H, x, y)                   \
    lanef x = ((u) - FLOOR_LANES(u)) * (float)(W) - 0.5f;        \
    lanef y = (1.0f - ((v) - FLOOR_LANES(v))) * (float)(H) - 0.5f;
#endif

/* Bilinear value at (u, v) of a padded texture of float (the height map, 1/|N'|) or
 * float2 (the height-difference texture, the normal map's slopes), lane by lane: the
 * weights in lanes, the taps loaded lane by lane (a float tap a load, a float2 row's two
 * taps one load) or gathered, then their components transposed into lanes. Returns every
 * component the texel has (the rest 0). */

/* The taps' index in the padded texture, (y0 + TEX_PAD) * stride + x0 + TEX_PAD. With
 * -DTAP_INDEX_IN_FLOAT (the host's choice: every index of the padded texture below 2^24)
 * it is computed in float and converted once: x0 and y0 are whole numbers, and so are
 * the product and the sum, all below 2^24, so float32 holds each exactly and the index
 * is the integer one. That saves the second conversion and the 32-bit multiply, the
 * longest latency on this chain on Intel cores (10 cycles by the published instruction
 * tables, about 3 on Zen). */
#ifdef TAP_INDEX_IN_FLOAT
#define TAP_INDEX_LANES(i, x0f, y0f, stride) \
    lanei i = TO_INT_LANES(((y0f) + (float)TEX_PAD) * (float)(stride) + ((x0f) + (float)TEX_PAD));
#else
#define TAP_INDEX_LANES(i, x0f, y0f, stride) \
    lanei i = (TO_INT_LANES(y0f) + TEX_PAD) * (stride) + TO_INT_LANES(x0f) + TEX_PAD;
#endif

/* The bilinear blend of the four taps a (x0, y0), b (x0 + 1, y0), d (x0, y0 + 1), e (x0 + 1,
 * y0 + 1), each component in lanes, with weights fx, fy. */
#define LERP2D_LANES(c) ((a.c * (1.0f - fx) + b.c * fx) * (1.0f - fy) + (d.c * (1.0f - fx) + e.c * fx) * fy)
ALWAYS_INLINE Lanes4 bilinear_lanes(Lanes4 a, Lanes4 b, Lanes4 d, Lanes4 e, lanef fx, lanef fy) {
    Lanes4 r = {LERP2D_LANES(x), LERP2D_LANES(y), LERP2D_LANES(z), LERP2D_LANES(w)};
    return r;
}
/* A fetch's bilinear weights fx, fy in lanes, the texture's row stride and the index i
 * of each lane's top-left tap in the padded texture. */
#define TAP_POSITION_LANES(u, v, W, H)                 \
    TEXEL_POSITION_LANES(u, v, W, H, x, y)             \
    lanef x0f = FLOOR_LANES(x), y0f = FLOOR_LANES(y);  \
    lanef fx = x - x0f, fy = y - y0f;                  \
    int stride = W + 2 * TEX_PAD;                      \
    TAP_INDEX_LANES(i, x0f, y0f, stride)

/* The same fetches with the taps loaded by AVX2 gathers (-DTAP_GATHER), where the host
 * finds the CPU's gathers fast (runtime.fast_gathers: Intel cores whose gathers the Gather
 * Data Sampling mitigation does not slow). Each gather loads 8 bytes for each of four
 * lanes: a float2 tap, or a float tap and its right-hand neighbour, which is the row's
 * other tap. So a row of a fetch is two gathers, instead of a load per lane and tap (or pair) and
 * the shuffles that move the loaded values into lanes; the even and odd floats of the
 * gathered pairs are then the taps' components, or its two taps. The same values are
 * loaded, so the bits are the same. On Zen 3 gathers are microcoded and slower than the
 * loads (emboss's taps as 8-float gathers: 1.111x, optimisation log). On the twelfth
 * session's Intel Xeon the passes took, against the loads, 0.70-0.75 of their time for
 * emboss and normalmap and 0.90-0.92 for blinn on the small meshes at 1024, 0.90-1.01 on
 * the 1M torus, whose gathered pass waits on its triangles' data; gathers of 8 floats,
 * one per tap and component, had gained less (the pairs took 0.79-0.91 of their time). */
#if TAPS_GATHERED
typedef double gather_v4df __attribute__((vector_size(32)));
typedef int gather_v4si __attribute__((vector_size(16)));
typedef union { gather_v4df v; float8 f; } gather_pairs;
typedef union { gather_v4si v; int4 i; } gather_index;

/* float pairs (lane k: floats 2k, 2k + 1) at base + idx[k] * scale bytes, k = 0..3;
 * scale 4 (float taps) or 8 (float2 taps), an immediate of the instruction */
#define GATHER_PAIRS(base, idx, scale) ({                                                     \
        gather_index at_; at_.i = (idx);                                                      \
        gather_pairs all_, zero_, r_; all_.f = as_float8((int8)(-1)); zero_.f = 0.0f;         \
        r_.v = __builtin_ia32_gatherd_pd256(zero_.v, (const double *)(ulong)(base), at_.v,    \
                                            all_.v, (scale)); /* one address space on the CPU */ \
        r_.f; })

/* A row's gathered pairs in lanes, lanes 0-3 from p0 and 4-7 from p1: .x the pairs' first
 * floats, .y their second (a float2 tap's components, or a float tap and its right-hand one) */
ALWAYS_INLINE Lanes4 pair_lanes(float8 p0, float8 p1) {
    Lanes4 r = {(float8)(p0.even, p1.even), (float8)(p0.odd, p1.odd), 0.0f, 0.0f};
    return r;
}

#if WIDE_VECTORS
/* -DTAP_GATHER_512 (pipeline.launch_shading), on a CPU with AVX-512: all eight lanes' pairs of a
 * row in one 512-bit gather, instead of two of four. The same loads, so the same bits. On the
 * thirteenth session's Xeon, against the 256-bit gathers: emboss's and normalmap's passes
 * 0.77-0.97 of their time; blinn's 1.03-1.11 where its triangles' data is in the caches (its
 * arithmetic bounds it, and 512-bit instructions cost arithmetic a vector port: WIDE_VECTORS)
 * and 0.89-0.94 on the 1M torus, where it waits on memory (bench/RESULTS.md). Measured before
 * the rest of the kernels kept to 256 bits; after it, emboss and normalmap with 256-bit
 * gathers took 0.87-1.08 of their time (no clear winner), blinn on the 1M torus 1.12-1.22. */
typedef double gather_v8df __attribute__((vector_size(64)));
typedef int gather_v8si __attribute__((vector_size(32)));
typedef union { gather_v8df v; float16 f; } gather_pairs16;
typedef union { gather_v8si v; int8 i; } gather_index8;

/* float pairs (lane k: floats 2k, 2k + 1) at base + idx[k] * scale bytes, k = 0..7 */
#define GATHER_PAIRS_512(base, idx, scale) ({                                                 \
        gather_index8 at_; at_.i = (idx);                                                     \
        gather_pairs16 zero_, r_; zero_.f = 0.0f;                                             \
        r_.v = __builtin_ia32_gathersiv8df(zero_.v, (const void *)(ulong)(base), at_.v,       \
                                           (unsigned char)0xff, (scale));                     \
        r_.f; })
/* A row of a fetch, the pairs at base + i[k] * scale bytes, in lanes: .x the pairs' first
 * floats, .y their second (pair_lanes, on the gather's halves: lanes 0-3, 4-7) */
#define GATHERED_ROW(base, i, scale) ({ float16 p_ = GATHER_PAIRS_512(base, i, scale); pair_lanes(p_.lo, p_.hi); })
#else
#define GATHERED_ROW(base, i, scale) pair_lanes(GATHER_PAIRS(base, (i).lo, scale), GATHER_PAIRS(base, (i).hi, scale))
#endif

/* A row of a float2 fetch's taps, each lane's texel at row[i] and its right-hand
 * neighbour: .x, .y the texels' components, .z, .w the neighbours'. */
ALWAYS_INLINE Lanes4 float2_tap_pairs(__global const float2 *row, lanei i) {
    Lanes4 t = GATHERED_ROW(row, i, 8), n = GATHERED_ROW(row + 1, i, 8);
    Lanes4 r = {t.x, t.y, n.x, n.y};
    return r;
}

ALWAYS_INLINE Lanes4 sample_bilinear_lanes(__global const float *tex, int W, int H, lanef u, lanef v) {
    TAP_POSITION_LANES(u, v, W, H)
    __global const float *below = tex + stride;
    Lanes4 top = GATHERED_ROW(tex, i, 4), bottom = GATHERED_ROW(below, i, 4); /* (t00, t01), (t10, t11) */
    Lanes4 a = {top.x, 0.0f, 0.0f, 0.0f}, b = {top.y, 0.0f, 0.0f, 0.0f};
    Lanes4 d = {bottom.x, 0.0f, 0.0f, 0.0f}, e = {bottom.y, 0.0f, 0.0f, 0.0f};
    return bilinear_lanes(a, b, d, e, fx, fy);
}
#else
/* The taps loaded. For float texels, one load per lane and tap, each lane's four in one
 * loop, which stays rolled (UNROLL: unrolled, it made the 8-lane emboss 1.08-1.13x slower;
 * loaded as pairs like the float2 taps below, emboss's pass took 1.10-1.39x its time, and with
 * a loop per row 1.7x), then each tap's values transposed into lanes. */
ALWAYS_INLINE Lanes4 sample_bilinear_lanes(__global const float *tex, int W, int H, lanef u, lanef v) {
    TAP_POSITION_LANES(u, v, W, H)
    int at[RUN] = TO_ARRAY(i);
    __global const float *below = tex + stride; /* the taps' second row */
    float t00[RUN], t01[RUN], t10[RUN], t11[RUN];
    for (int k = 0; k < RUN; ++k) {
        t00[k] = tex[at[k]];
        t01[k] = tex[at[k] + 1];
        t10[k] = below[at[k]];
        t11[k] = below[at[k] + 1];
    }
    return bilinear_lanes(lanes_of_float(t00), lanes_of_float(t01), lanes_of_float(t10), lanes_of_float(t11), fx, fy);
}

/* For float2 texels, a lane's two taps of a row lie side by side in memory: one 16-byte
 * load per lane and row, and one 4 x 4 transpose of the pairs (lanes_of_float4) instead of
 * two transposes of float2s. The same values as a load per tap, so the same bits, with
 * half the loads. The loop unrolled: rolled, the pairs went through the stack, and blinn's
 * and normalmap's passes took 1.04-1.15x their time; unrolled, 0.92-0.96 (optimisation log). */
ALWAYS_INLINE Lanes4 float2_tap_pairs(__global const float2 *row, lanei i) {
    int at[RUN] = TO_ARRAY(i);
    float4 pair[RUN];
    UNROLL for (int k = 0; k < RUN; ++k) LOAD_UNALIGNED4(pair[k], (__global const float *)(row + at[k]));
    return lanes_of_float4(pair);
}
#endif

ALWAYS_INLINE Lanes4 sample_bilinear2_lanes(__global const float2 *tex, int W, int H, lanef u, lanef v) {
    TAP_POSITION_LANES(u, v, W, H)
    Lanes4 top = float2_tap_pairs(tex, i), bottom = float2_tap_pairs(tex + stride, i);
    Lanes4 a = {top.x, top.y, 0.0f, 0.0f}, b = {top.z, top.w, 0.0f, 0.0f};
    Lanes4 d = {bottom.x, bottom.y, 0.0f, 0.0f}, e = {bottom.z, bottom.w, 0.0f, 0.0f};
    return bilinear_lanes(a, b, d, e, fx, fy);
}

ALWAYS_INLINE lanef shade_value_lanes(lanef ndotl, float albedo, float ambient, float intensity) {
    return SHADE_VALUE(ndotl, albedo, ambient, intensity);
}

/* put_pixel for the run's pixels in the image */
ALWAYS_INLINE void run_store(__global float *out, const Run *run, lanef value, float weight) {
#if LANES == 1
    put_pixel(out, run->i0, value, weight);
#else
    if (run->whole) { /* a whole run: one 16-byte store a row */
        float4 top = value.lo, bottom = value.hi;
#ifdef OUT_ACCUM /* put_pixel's add, lane by lane */
        float4 was_top, was_bottom;
        LOAD_UNALIGNED4(was_top, out + run->i0);
        LOAD_UNALIGNED4(was_bottom, out + run->i0 + run->width);
        top = was_top + top * weight, bottom = was_bottom + bottom * weight;
#endif
        STORE_UNALIGNED4(out + run->i0, top);
        STORE_UNALIGNED4(out + run->i0 + run->width, bottom);
        return;
    }
    float v[RUN] = TO_ARRAY(value);
    for (int k = 0; k < RUN; ++k)
        if (run->inside & (1 << k)) put_pixel(out, run_pixel(run, k), v[k], weight);
#endif
}
