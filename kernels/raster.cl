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
 * Depth is compared as u = d / w - 1, d = max(the mesh centre's view depth, 1) in the mesh's
 * unit (depth_ref, from pipeline.projection: there, d > 0 makes u decreasing in w > 0, and the
 * centre's depth makes the corners' offsets small): u is affine on the screen like 1/w
 * (u = d (1/w) - 1), and interpolates
 * as u = -(sum dw_i E_i) / det from the corners' depth offsets dw_i = w_i - d, which float32
 * holds to its full precision however far the eye is: 1/w itself, near 1 / d with the mesh's
 * depths within 1 of d, kept only about 1e-7 d of depth, and a camera 1e6 radii away (a
 * telephoto view) had shown 31 of the sphere's 1,281 pixels through the wrong surface. Near
 * the eye (w << d), u is d / w to float's precision, as 1/w was. A sample is in front of the
 * eye and past the near plane where -1 < u <= u_near = d / near - 1 (pipeline.projection).
 *
 * Fill rule: a triangle and its neighbour compute the shared edge's function
 * from the same two vertices in opposite order: the cross product's components
 * are exact negations (a*b - c*d vs c*d - a*b, in double where the device has it:
 * coverage_edge_lanes), and so is the dot with p (FP_CONTRACT is off). Where E == 0
 * exactly, the top-left rule on the edge's coefficients (a, b) gives the sample to
 * exactly one of the two. A rasterizer that tests only the samples of a triangle's box
 * widens it by COVERAGE_PAD, so that it tests every sample the edge functions may take.
 */
#include "clbump.h"

/* Top-left rule: a sample exactly on an edge belongs to the triangle for which
 * the edge's coefficients (a, b) satisfy a > 0, or a == 0 and b > 0. The
 * neighbour across the edge has (-a, -b), so exactly one of them takes it. */
static inline bool top_left(float4 e) { return e.x > 0.0f || (e.x == 0.0f && e.y > 0.0f); }

/* The same, lane by lane, for edges that differ per lane (a mask: -1 where true). raster_tiles
 * keeps the scalar form for its one triangle per loop: with this one on broadcast edges it
 * was 10-14 % slower (A/B, paired). */
static inline int8 top_left_lanes(float8 ex, float8 ey) { return (ex > 0.0f) | ((ex == 0.0f) & (ey > 0.0f)); }

/* Which of 8 samples are inside a triangle and in front of the near plane, from the
 * edge values E_i and the depth u there (tl_i: the edges' top-left masks): every E_i > 0, or
 * E_i == 0 on a top-left edge, and -1 < u <= u_near.
 * Both rasterizers evaluate E_i = (e_i.x px + e_i.y py) + e_i.z and
 * u = (q.x (px - o.x) + q.y (py - o.y)) + q.z at each sample directly, in this order
 * (never stepped: stepping would round differently in the two triangles of an edge
 * and break the fill rule), so the two give the same bits.
 * The visibility key of an inside sample is depth_key(u) << 32 | t, which makes the nearest
 * surface the smallest key (no division per sample); equal depths go to the lower triangle
 * index, whatever order work runs in. NO_TRIANGLE is the key of no surface. */
static inline int8 inside_lanes(float8 E0, float8 E1, float8 E2, float8 u, int8 tl0, int8 tl1, int8 tl2,
                                float u_near) {
    return ((tl0 & (E0 >= 0.0f)) | (E0 > 0.0f)) & ((tl1 & (E1 >= 0.0f)) | (E1 > 0.0f)) &
           ((tl2 & (E2 >= 0.0f)) | (E2 > 0.0f)) & (u > -1.0f) & (u <= u_near);
}

/* A key's high half for depth u: smaller for a larger u (a nearer surface). A float's bits
 * order like its value where it is >= 0, and reversed where it is < 0: u >= 0 becomes its bits
 * inverted, below 2^31, and u < 0 its bits as they are, 2^31 and up. No u gives 0xffffffff
 * (a NaN), NO_TRIANGLE's half. */
static inline uint8 depth_key_lanes(float8 u) {
    int8 b = as_int8(u);
    return as_uint8(b ^ (~(b >> 31) & 0x7fffffff));
}
static inline uint depth_key(float u) {
    int b = as_int(u);
    return as_uint(b ^ (~(b >> 31) & 0x7fffffff));
}


/* The coverage test's own rounding lets it take samples just outside the triangle's box
 * (the box of its projected corners): E_i is evaluated in float at samples up to
 * max(width, height) pixels from the origin, so it is off by some ulps of that (with the
 * edges of coverage_edge_lanes). Whatever draws only its box's samples (the small
 * triangles; binning, for the tiles) widens the box by COVERAGE_PAD on every side, or such a
 * sample, which the edge test gives to this triangle and not to its neighbour, is drawn by
 * neither: a hole, through which a surface behind, or the background, shows. The samples it
 * adds are tested like any other, so the image is the edge test's whichever rasterizer draws
 * a triangle. 64 ulps of the largest coordinate (0.004 pixels at 1024 x 1024): on the fine
 * grids of tests/test_blinn.py (up to 4096 x 4096) and the 1M torus one ulp was enough, and
 * without the pad a grid at 4096 had 2099 holes (bench/RESULTS.md, optimisation log, eleventh
 * session). */
#define COVERAGE_PAD(width, height) ((float)((width) > (height) ? (width) : (height)) * COVERAGE_PAD_ULPS)
#ifndef COVERAGE_PAD_ULPS
#define COVERAGE_PAD_ULPS 0x1p-18f
#endif

/* Pixel columns c0..c1 and rows r0..r1 whose samples (c + ox, r + oy) can fall in the
 * box widened by COVERAGE_PAD (for any offset in [0, 1): any_offset_range). */
#define PIXEL_RANGE(T, TO_T, FL, box, ox, oy, width, height, c0, r0, c1, r1) /* of one box, or of lanes' (T int8) */ \
    float pad_ = COVERAGE_PAD(width, height);                                                                      \
    T c0 = TO_T(-FL((ox) - ((box).x - pad_))), c1 = TO_T(FL(((box).z + pad_) - (ox)));                            \
    T r0 = TO_T(-FL((oy) - ((box).y - pad_))), r1 = TO_T(FL(((box).w + pad_) - (oy)));                            \
    c0 = c0 < 0 ? 0 : c0, r0 = r0 < 0 ? 0 : r0, c1 = c1 > (width) - 1 ? (width) - 1 : c1;                       \
    r1 = r1 > (height) - 1 ? (height) - 1 : r1;
#define TO_INT(x) ((int)(x))
static inline int4 pixel_range(float4 box, float ox, float oy, int width, int height) {
    PIXEL_RANGE(int, TO_INT, FLOOR, box, ox, oy, width, height, c0, r0, c1, r1)
    return (int4)(c0, r0, c1, r1);
}

/* ---- rasterization: large triangles by tiles, small ones one by one -----------------
 * The image is cut in 8 x 8 tiles. A triangle whose box holds more than SMALL pixels
 * is binned into the tiles it may touch (count, scan, fill) and drawn by
 * raster_tiles: one work-item per tile runs through the tile's list, testing each
 * triangle's samples a row of float8 lanes at a time, in the rows its box can reach and
 * where the tile lies inside its edges only against the near plane (bin_fill's bin_rows),
 * the nearest keys in private memory; it writes every pixel, so no clearing pass. Then rasterize_small
 * draws the small triangles, eight to a work-item, each lane over its own triangle's
 * box, with a 64-bit atomic min (64 tests per tiny triangle would waste most of them).
 * The key of every pixel is the minimum over all triangles either way: the order of
 * work never shows.
 * Per frame: setup_triangles (which counts, and marks the large triangles), bin_offsets,
 * bin_fill once; the two rasterizers per sample offset.
 *
 * -DSMALL_IN_SETUP (where triangles are pixel-sized: pipeline.raster_defines): with one
 * sample per pixel (draw_small), setup draws its small triangles itself, with the values it
 * has just computed, into a visibility buffer cleared before it (clear_visibility), and
 * writes the edges, depth planes and boxes that only rasterization reads just for groups of
 * eight with a large triangle among them; raster_tiles then keeps the nearer of its key
 * and the one there, and rasterize_small does not run. On the 1M torus that skips 80 of
 * the 144 B a triangle that setup writes. With several samples (draw_small = 0) setup writes
 * everything and each offset clears, then runs both rasterizers. */
#define TILE 8
#define LANE_INDEX (int8)(0, 1, 2, 3, 4, 5, 6, 7) /* lane k's k: a tile row's column, a group's triangle */
#ifndef SMALL /* (-DSMALL=4 in a test draws nearly every triangle by tiles) */
/* Pixels in a triangle's box at most, to be drawn on its own. Each large triangle costs setup
 * and binning a count and a fill per tile, and the small path a loop as long as the largest box
 * of its eight: against 48, 128 took frames on the small meshes at 256 to 0.85-0.93 of their time
 * on the sphere and the torus (0.97-1.03 on the cylinder and the plane), and was within 2 % at
 * 512 to 2048; 160 lost up to 6 % at 512, 256 up to 3 % at 1024 (optimisation log). */
#define SMALL 128
#endif

/* whether a box (xmin, ymin, xmax, ymax) is small; of lanes' boxes too (Lanes4) */
#define BOX_IS_SMALL(box) (((box).z - (box).x + 1.0f) * ((box).w - (box).y + 1.0f) <= (float)SMALL)
static inline bool is_small(float4 box) { return BOX_IS_SMALL(box); }

/* pixel_range for any sample offset in [0, 1): samples sit anywhere in [c, c + 1), so one
 * pixel of slack below (binning, which runs once for every offset of a frame) */
static inline int4 any_offset_range(float4 box, int width, int height) {
    int4 p = pixel_range(box, 0.0f, 0.0f, width, height);
    p.x = p.x > 0 ? p.x - 1 : 0;
    p.y = p.y > 0 ? p.y - 1 : 0;
    return p;
}

/* Tiles (tx0, ty0, tx1, ty1) a large triangle's samples may fall in; empty for small or culled ones. */
static inline int4 tile_range(float4 box, int width, int height) {
    if (!(box.x <= box.z) || is_small(box)) return (int4)(0, 0, -1, -1);
    return any_offset_range(box, width, height) / TILE;
}

/* Which of the eight tiles (tx + k, ty), k = 0..7, a large triangle may touch, lane by lane:
 * bit k clear when one edge function is negative over the whole of tile tx + k, by more than
 * half a pixel's worth; then no sample of the tile is inside (E is linear, so its largest value
 * on the tile's square is at a corner; the half pixel dwarfs float error). Binning tests a
 * triangle's tiles a row of eight at a time: tile by tile, setup and binning took 1.4-2.2x and
 * 1.1-1.9x as long on the small meshes at 1024 (optimisation log).
 * *covered gets the tiles that lie inside all three edges by more than half a pixel: every
 * E_i is positive at the corners of the square, so at each of the tile's samples, which lie
 * half a pixel or more inside it along both axes, E_i exceeds |e_i.x| / 2 + |e_i.y| / 2 less
 * the corner's rounding. Rounding, at a corner or a sample, is a few ulps of E_i's largest
 * term; where E_i is within a few pixels' worth of zero, the edge's line passes near the tile,
 * and that term is at most about (width + height) |e_i|: a few 1e-4 |e_i| even at 16384 x 16384.
 * So each sample's own test finds it inside too, exactly where it is not on an edge (E_i > 0),
 * and raster_tiles skips the edge tests there (BIN_COVERED). */
ALWAYS_INLINE int tiles_touched(float4 e0, float4 e1, float4 e2, int tx, int ty, int *covered) {
    float8 x0 = TO_FLOAT8((tx + LANE_INDEX) * TILE) - 0.5f, x1 = x0 + TILE + 1.0f;
    float y0 = (float)(ty * TILE) - 0.5f, y1 = y0 + TILE + 1.0f;
    float4 e[3] = {e0, e1, e2};
    int8 touched = -1, inside = -1;
    for (int k = 0; k < 3; ++k) {
        float8 c00 = e[k].x * x0 + e[k].y * y0, c10 = e[k].x * x1 + e[k].y * y0, c01 = e[k].x * x0 + e[k].y * y1,
               c11 = e[k].x * x1 + e[k].y * y1;
        float8 most = MAXF(MAXF(c00, c10), MAXF(c01, c11)) + e[k].z;
        float8 least = MINF(MINF(c00, c10), MINF(c01, c11)) + e[k].z;
        touched &= ~(most < 0.0f);
        inside &= least > 0.0f;
    }
    *covered = MASK_BITS(inside);
    return MASK_BITS(touched);
}

/* Binning's tiles of a large triangle, eight of a row at a time: bit k set where tile (tx + k, ty)
 * of its tile range tr may hold a sample of it, as tiles_touched, and *covered too. Setup counts
 * these tiles and bin_fill fills them, and the two must find the same ones. */
ALWAYS_INLINE int binned_tiles(float4 e0, float4 e1, float4 e2, int4 tr, int tx, int ty, int *covered) {
    int in_range = tr.z - tx >= 7 ? 0xff : (1 << (tr.z - tx + 1)) - 1; /* tiles tx .. tr.z of the eight */
    return tiles_touched(e0, e1, e2, tx, ty, covered) & in_range;
}

/* V = M (p, 1), lane by lane: a local position (relative to the mesh centre) -> homogeneous pixel
 * coordinates. M (3x4, rows m0..m2) is formed on the host in float64; in float32 the
 * relative error of V is ~1e-7 of (|p| + distance to the eye) times the focal
 * length, a small fraction of a pixel at any scene scale. Setup projects each
 * triangle's corners itself: a shared vertex gets the same bits in every triangle
 * (the same operations on the same inputs), which the fill rule relies on. */
static inline Lanes3 project_lanes(Lanes4 p, float4 m0, float4 m1, float4 m2) {
    Lanes3 r = {m0.x * p.x + m0.y * p.y + m0.z * p.z + m0.w, m1.x * p.x + m1.y * p.y + m1.z * p.z + m1.w,
                m2.x * p.x + m2.y * p.y + m2.z * p.z + m2.w};
    return r;
}
#define FINITE_LANES(x) ((x) - (x) == 0.0f) /* isfinite: inf - inf and NaN - NaN are NaN */

/* setup's stores go through clbump.h's STORE_LANES; with -DSTREAM_STORES (a mesh of
 * pipeline.STREAM_STORES_MIN_TRIANGLES or more) a whole group's stores are non-temporal: setup
 * writes 144 B per triangle, 144 MB on the 1M torus, far more than the caches hold, so they
 * skip the caches and the reads for ownership: setup took 0.87-0.90 of its time on tori of
 * 65,536 to 1,048,576 triangles, and 1.25x as long on one of 16,384, whose 2 MB the caches hold
 * (bench/RESULTS.md, optimisation log). Not with -DSMALL_IN_SETUP (pipeline.raster_defines):
 * there each atomic of the drawing would wait for the streaming stores to drain. */

/* raster.cl is built with clbump.h's default LANES = 8: its lane helpers are float8 ones. */

/* *p = min(*p, v), atomically, for 64-bit keys. OpenCL's atom_min is a call into PoCL's
 * builtin library here (as the math builtins are: clbump.h), around which the sample
 * loop's vectors were spilled; the compiler's own builtin is the same operation inline:
 * rasterize_small took 0.96 of its time on the 1M torus (optimisation log). The checker
 * keeps the standard builtin. Relaxed order is enough: a key's atomic updates are ordered
 * among themselves, and nothing else reads the keys before the kernel ends.
 * ATOMIC_ADD_INT(p, v), *p += v returning the old value, is the same for binning's 32-bit
 * counters: atomic_inc, atomic_dec and atomic_add are library calls too, and inline, setup
 * took 0.88-0.94 of its time on the small meshes and binning 0.92-0.99. */
#ifdef CHECKER
#define ATOMIC_MIN_U64(p, v) atom_min((p), (v))
#define ATOMIC_LOAD_U64(p) atom_or((p), (ulong)0)
#define ATOMIC_ADD_INT(p, v) atomic_add((p), (v))
#else
#define ATOMIC_MIN_U64(p, v) __atomic_fetch_min((p), (v), __ATOMIC_RELAXED)
#define ATOMIC_LOAD_U64(p) __atomic_load_n((p), __ATOMIC_RELAXED) /* a plain load on x86 */
#define ATOMIC_ADD_INT(p, v) __atomic_fetch_add((p), (v), __ATOMIC_RELAXED)
#endif
/* The same, skipping the locked instruction where the key there is already nearer (keys only
 * fall during a kernel; about half the small triangles' samples are behind another surface).
 * The load is atomic too: a plain one would race with the other threads' updates. Where setup
 * draws the small triangles a locked instruction also waits for its stores to drain: setup on
 * the 1M torus took 0.97-0.975 of its time (rasterize_small in the eighth session, 1.008).
 * bits |= bit where the key was the nearer: a triangle that holds a sample when the kernel
 * ends passed that test there (its key is below every key the sample held before, since
 * keys only fall and are unique: the triangle is in their low bits). */
#define VIS_MIN(p, v, bits, bit) if ((v) < ATOMIC_LOAD_U64(p)) { ATOMIC_MIN_U64((p), (v)); (bits) |= (bit); }

/* Lane reductions, in halves in registers: taken from an array, the compiler stored the vector
 * and loaded it back in pieces that store forwarding cannot serve, and in setup that load
 * waited for every store before it (its stores of the local edges, misses): 15 % of setup's
 * samples on the 1M torus (perf), where the drawing reduced its boxes' sizes so */
ALWAYS_INLINE int lanes_min(int8 v) {
    int4 m4 = v.lo < v.hi ? v.lo : v.hi;
    int2 m2 = m4.lo < m4.hi ? m4.lo : m4.hi;
    return m2.x < m2.y ? m2.x : m2.y;
}
ALWAYS_INLINE int lanes_max(int8 v) {
    int4 m4 = v.lo > v.hi ? v.lo : v.hi;
    int2 m2 = m4.lo > m4.hi ? m4.lo : m4.hi;
    return m2.x > m2.y ? m2.x : m2.y;
}
ALWAYS_INLINE float lanes_maxf(float8 v) {
    float4 m4 = MAXF(v.lo, v.hi);
    float2 m2 = MAXF(m4.lo, m4.hi);
    return MAXF(m2.x, m2.y);
}

/* The samples (c + ox, r + oy) of small triangles' boxes, lane by lane (pixel_range in
 * lanes): columns c0 .. c0 + cols - 1 of rows r0 .. r0 + rows - 1, area samples in all; 0 for a
 * triangle that is large, culled, has no sample in the image, or is not one (valid 0: past
 * the mesh's end). */
ALWAYS_INLINE void small_box_sample_lanes(Lanes4 box, int8 valid, float ox, float oy, int width, int height,
                                          int8 *c0, int8 *r0, int8 *cols, int8 *rows, int8 *area) {
    PIXEL_RANGE(int8, TO_INT8, FLOOR8, box, ox, oy, width, height, x0, y0, x1, y1)
    int8 drawn = valid & (box.x <= box.z) & BOX_IS_SMALL(box) & (x0 <= x1) & (y0 <= y1);
    *c0 = x0, *r0 = y0, *cols = x1 - x0 + 1, *rows = y1 - y0 + 1;
    *area = drawn ? (x1 - x0 + 1) * (y1 - y0 + 1) : 0;
}

/* The cache line of the key at the top left of each lane's box (box as setup first has it:
 * a culled lane's is fetched for nothing), asked for as soon as the boxes are known, so that
 * the misses overlap with the rest of setup's arithmetic: in the drawing, each key's load
 * waits for the compare that decides whether to take the lock, and a mispredicted compare
 * serialises the misses. (The first two rows' lines, or three: setup took 1.01 and 1.03x as
 * long as with one.) */
ALWAYS_INLINE void prefetch_box_keys(Lanes4 box, float ox, float oy, int width, int height, __global const ulong *vis) {
    PIXEL_RANGE(int8, TO_INT8, FLOOR8, box, ox, oy, width, height, x0, y0, x1, y1)
    x0 = x0 < width - 1 ? x0 : width - 1; /* an empty box's corner may lie past the image */
    y0 = y0 < height - 1 ? y0 : height - 1;
    int8 at = y0 * width + x0;
    int ak[8] = TO_ARRAY(at);
    UNROLL
    for (int k = 0; k < 8; ++k) PREFETCH_FOR_WRITE(&vis[ak[k]]);
}

/* The cache lines of the group's local edges (8 triangles' LOCAL_EDGE_FLOAT4S float4s: 8 lines,
 * aligned), for writing: where setup draws, it stores them after the drawing, for only some
 * lanes, and each line is read for ownership first. Asked for early, those reads overlap with
 * the arithmetic: setup took 0.86-0.89 of its time on the 1M torus at 512, 0.93-0.98 at 1024,
 * 0.94-0.98 at 2048 (paired; asked for at the kernel's start instead: no difference; only the
 * front faces' lines, once the facing is known, or none, with the stores non-temporal: no
 * faster). */
ALWAYS_INLINE void prefetch_local_edges(__global const float4 *local_edges, int t0) {
    __global const float4 *group = local_edges + LOCAL_EDGE_FLOAT4S * t0;
    UNROLL
    for (int k = 0; k < 8; ++k) PREFETCH_FOR_WRITE(group + LOCAL_EDGE_FLOAT4S * k);
}

/* Lane k's small triangle t0 + k (edges e_i, depth plane dq from origin (qox, qoy)) over
 * its box's samples (small_box_sample_lanes): each covered sample's key into vis with a 64-bit
 * atomic min. The loop runs as long as the largest box. Returns bit k set where lane k's key
 * was the nearer at one of its samples when it got there (VIS_MIN): only these triangles
 * can hold a sample at the end. */
ALWAYS_INLINE int draw_small_lanes(Lanes4 e0, Lanes4 e1, Lanes4 e2, Lanes4 dq, float8 qox, float8 qoy,
                                    int8 c0, int8 r0, int8 w, int8 samples, int t0,
                                    int width, float ox, float oy, float u_near, __global ulong *vis) {
    int n = lanes_max(samples); /* the largest box */
    int8 tl0 = top_left_lanes(e0.x, e0.y), tl1 = top_left_lanes(e1.x, e1.y), tl2 = top_left_lanes(e2.x, e2.y);
    int8 dx = 0, dy = 0; /* each lane's sample in its box */
    int nearer = 0;
    for (int s = 0; s < n; ++s) {
        int8 col = c0 + dx, row = r0 + dy;
        float8 px = TO_FLOAT8(col) + ox, py = TO_FLOAT8(row) + oy;
        float8 E0 = (e0.x * px + e0.y * py) + e0.z, E1 = (e1.x * px + e1.y * py) + e1.z,
               E2 = (e2.x * px + e2.y * py) + e2.z;
        float8 u = (dq.x * (px - qox) + dq.y * (py - qoy)) + dq.z;
        int bits = MASK_BITS(((int8)(s) < samples) & inside_lanes(E0, E1, E2, u, tl0, tl1, tl2, u_near));
        if (bits) {
            uint8 d = depth_key_lanes(u);
            int8 at = row * width + col;
            uint dk[8] = TO_ARRAY(d);
            int ak[8] = TO_ARRAY(at);
            while (bits) {
                int k = NEXT_BIT(bits);
                bits &= bits - 1;
                ulong key = ((ulong)dk[k] << 32) | (ulong)(t0 + k);
                VIS_MIN(&vis[ak[k]], key, nearer, 1 << k);
            }
        }
        dx += 1; /* the next pixel of the box, row by row */
        int8 wrap = dx >= w;
        dx = wrap ? 0 : dx;
        dy -= wrap; /* wrap is -1 where true */
    }
    return nearer;
}

/* The coverage edge through homogeneous corners a and b, a x b, lane by lane. In float, a
 * component a_y b_z - a_z b_y of corners (x w, y w, w) hundreds of pixels from the origin is a
 * small difference of large products: for a pixel-sized triangle it moved the edge's line by
 * up to 0.007 pixels at 1024 x 1024, and boxes widened by COVERAGE_PAD still left holes (2160
 * on a fine grid at 1024). Where the device has doubles each product is exact in double
 * (24-bit by 24-bit significands), and the difference, within 2^-53 of exact, is then rounded
 * to float: the line is off by little more than float's rounding of its own coefficients.
 * Either way the neighbour across the edge computes b x a from the same floats, the exact
 * negation, so the fill rule still gives a sample on the edge to exactly one of the two.
 * Setup on the 1M torus at 1024 took 1.05x as long. */
#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
/* in double4 halves: a double8 is a 512-bit vector on an AVX-512 CPU, and with 512-bit
 * instructions in flight the rest of setup's arithmetic ran on a vector port fewer
 * (WIDE_VECTORS): setup on the 1M torus took 0.91-0.93 of its time in halves.
 * __builtin_convertvector: inline conversions (convert_double4 is a library call here) */
ALWAYS_INLINE float4 difference_of_products4(float4 a, float4 b, float4 c, float4 d) {
    double4 ab = __builtin_convertvector(a, double4) * __builtin_convertvector(b, double4);
    double4 cd = __builtin_convertvector(c, double4) * __builtin_convertvector(d, double4);
    return __builtin_convertvector(ab - cd, float4);
}
ALWAYS_INLINE float8 difference_of_products(float8 a, float8 b, float8 c, float8 d) {
    return (float8)(difference_of_products4(a.lo, b.lo, c.lo, d.lo), difference_of_products4(a.hi, b.hi, c.hi, d.hi));
}
#else
ALWAYS_INLINE float8 difference_of_products(float8 a, float8 b, float8 c, float8 d) { return a * b - c * d; }
#endif
ALWAYS_INLINE Lanes3 coverage_edge_lanes(Lanes3 a, Lanes3 b) {
    Lanes3 r = {difference_of_products(a.y, b.z, a.z, b.y), difference_of_products(a.z, b.x, a.x, b.z),
                difference_of_products(a.x, b.y, a.y, b.x)};
    return r;
}

/* Per triangle: edge functions, depth plane, screen bounding box, facing, counts.
 *   edges[3t + i] = sign(det) (V_j x V_k), image-wide pixel coordinates: for the
 *                   coverage test only, watertight (see the top).
 *   local_edges[4t + i] = the same functions with pixel coordinates measured from
 *                   an origin o on the triangle (o.x in .w of the first, o.y of the
 *                   second; the third's .w is the facing, +1 front face, -1 back face),
 *                   and the fourth the face (clbump.h, LOCAL_EDGE_FLOAT4S):
 *                   for barycentrics, depth and shading. Image-wide, E is a small
 *                   difference of terms ~ |p| |e|: for a few-pixel triangle 50 pixels
 *                   from the corner that is ~1e-3 relative error, and det of a
 *                   sub-pixel triangle loses all its digits (depth order of a fold
 *                   flips). From o the terms are the size of the triangle: ~1e-6.
 *   depth_planes[t] = q with u = q . (px - o.x, py - o.y, 1) (-sum dw_i E_i / det: the top).
 *   bbox[t] = (xmin, ymin, xmax, ymax) in pixels, clamped to the image; xmin > xmax
 *             marks a culled triangle.
 *   counts[1..2] += clipped (crosses the near plane, partly drawn), culled (zero
 *                   area on screen, wholly before the near plane, or off-screen).
 *   large_masks[t / 8] bit t % 8: triangle t is large (binning takes it).
 *   tile_counts: see the binning below.
 * With -DSMALL_IN_SETUP and draw_small: edges, depth_planes and bbox only for groups of
 * eight with a large triangle, local_edges only for the large triangles and the small ones
 * that may hold a sample at the end, and the small triangles drawn into vis (at (sx, sy)),
 * with defer_back the small back faces only where draw_deferred_back finds they may show.
 */

/* A group's eight triangles as setup computes them from their corners, lane by lane: what
 * setup_triangles stores and draws, and what draw_deferred_back computes again for the lanes
 * it draws, with the same operations on the same inputs, so the same bits. */
typedef struct {
    Lanes4 box;        /* pixel box of the part in front of the near plane, clamped to the image;
                        * (1, 1, 0, 0) where culled */
    Lanes4 e0, e1, e2; /* the coverage edges, signed by the facing */
    Lanes4 dq;         /* the depth plane (of u), from the local origin */
    Lanes3 l0, l1, l2; /* the local edges, before the facing's sign */
    float8 ox, oy;     /* the local origin */
    float8 det, s;     /* det(V), and the facing's sign: -1 or 1 */
    int8 culled, n_in; /* culled (a mask); corners in front of the near plane, negated (0 .. -3) */
} GroupLanes;

/* Eight triangles per work-item, one per float8 lane (PoCL does not vectorise these kernels
 * across work-items): the same operations as per triangle, lane by lane, for t0 .. t0 + 7
 * (lanes from n on repeat t0). With prefetch, the lines that the drawing and the local edges'
 * stores will write are asked for as soon as the boxes are known. */
ALWAYS_INLINE GroupLanes setup_lanes(__global const int4 *faces, __global const float4 *pos, float4 m0, float4 m1,
                                     float4 m2, int t0, int n, float near, float depth_ref, int width, int height,
                                     bool prefetch,
                                     float sx, float sy, __global const ulong *vis,
                                     __global const float4 *local_edges) {
    GroupLanes g;
    float4 c0[8], c1[8], c2[8];
    UNROLL /* (left rolled, setup took 1.23-1.27x as long) */
    for (int k = 0; k < 8; ++k) {
        int4 f = faces[k < n ? t0 + k : t0];
        c0[k] = pos[f.x], c1[k] = pos[f.y], c2[k] = pos[f.z];
    }
    Lanes4 p[3] = {lanes_of_float4(c0), lanes_of_float4(c1), lanes_of_float4(c2)};
    Lanes3 v[3] = {project_lanes(p[0], m0, m1, m2), project_lanes(p[1], m0, m1, m2), project_lanes(p[2], m0, m1, m2)};
    /* the corners' depth offsets w_i - d, from their positions (not from w_i: its rounding at
     * the eye's distance is what they leave out) */
    float off = m2.w - depth_ref; /* (m2.w: the centre's view depth; 0 but near the eye) */
    float8 dw[3];
    for (int a = 0; a < 3; ++a) dw[a] = (m2.x * p[a].x + m2.y * p[a].y + m2.z * p[a].z) + off;

    /* Bounding box of the part with w >= near: clip the polygon against the
     * near plane (Sutherland-Hodgman, at most 4 points), then project. */
    float8 xmin = INFINITY, ymin = INFINITY, xmax = -INFINITY, ymax = -INFINITY;
    int8 n_in = 0;
    for (int a = 0; a < 3; ++a) {
        Lanes3 A = v[a], B = v[(a + 1) % 3];
        int8 a_in = A.z >= near, b_in = B.z >= near;
        n_in -= a_in; /* -1 where true */
        float8 x = A.x / A.z, y = A.y / A.z;
        xmin = a_in ? MINF(xmin, x) : xmin, xmax = a_in ? MAXF(xmax, x) : xmax;
        ymin = a_in ? MINF(ymin, y) : ymin, ymax = a_in ? MAXF(ymax, y) : ymax;
        int8 crosses = a_in != b_in;
        if (MASK_BITS(crosses)) { /* rare: its three divisions for every group took setup 1.05x as long */
            float8 s = (near - A.z) / (B.z - A.z);
            float8 cx = (A.x + (B.x - A.x) * s) / near, cy = (A.y + (B.y - A.y) * s) / near;
            xmin = crosses ? MINF(xmin, cx) : xmin, xmax = crosses ? MAXF(xmax, cx) : xmax;
            ymin = crosses ? MINF(ymin, cy) : ymin, ymax = crosses ? MAXF(ymax, cy) : ymax;
        }
    }
    Lanes4 box = {MAXF(xmin, 0.0f), MAXF(ymin, 0.0f), MINF(xmax, (float)width), MINF(ymax, (float)height)};
#ifdef SMALL_IN_SETUP
    if (prefetch) { /* the lines the group's drawing and stores will write, asked for now */
        prefetch_box_keys(box, sx, sy, width, height, vis);
        prefetch_local_edges(local_edges, t0);
    }
#endif

    /* local origin: vertex 0 on screen when it is in front, else the box centre */
    int8 front = v[0].z >= near;
    float8 ox = front ? v[0].x / v[0].z : 0.5f * (box.x + box.z), oy = front ? v[0].y / v[0].z : 0.5f * (box.y + box.w);
    int8 finite = FINITE_LANES(ox) & FINITE_LANES(oy);
    ox = finite ? ox : 0.0f, oy = finite ? oy : 0.0f;
    Lanes3 u[3];
    for (int a = 0; a < 3; ++a) {
        Lanes3 w = {v[a].x - ox * v[a].z, v[a].y - oy * v[a].z, v[a].z};
        u[a] = w;
    }
    Lanes3 l0 = cross3_lanes(u[1], u[2]), l1 = cross3_lanes(u[2], u[0]), l2 = cross3_lanes(u[0], u[1]);
    float8 det = dot3_lanes(u[0], l0); /* = det(V): the shift of origin has determinant 1 */

    int8 culled = !(det != 0.0f) | !FINITE_LANES(det) | (n_in == 0) | !((box.x <= box.z) & (box.y <= box.w));
    box.x = culled ? 1.0f : box.x, box.y = culled ? 1.0f : box.y, box.z = culled ? 0.0f : box.z;
    box.w = culled ? 0.0f : box.w;
    float8 s = det < 0.0f ? -1.0f : 1.0f;
    /* det < 0 is a front face: det(V) = fpix^2 (p0 - eye) . n_geo, with n_geo the
     * counter-clockwise geometric normal, and it is negative when n_geo faces the eye. */
    Lanes3 g0 = coverage_edge_lanes(v[1], v[2]), g1 = coverage_edge_lanes(v[2], v[0]),
           g2 = coverage_edge_lanes(v[0], v[1]);
    Lanes4 e0 = {s * g0.x, s * g0.y, s * g0.z, 0.0f}, e1 = {s * g1.x, s * g1.y, s * g1.z, 0.0f},
           e2 = {s * g2.x, s * g2.y, s * g2.z, 0.0f}; /* the coverage edges */
    float8 k_depth = -s * (1.0f / (s * det)); /* u = -(sum dw_i E_i) / det */
    Lanes4 dq = {((dw[0] * l0.x + dw[1] * l1.x) + dw[2] * l2.x) * k_depth,
                 ((dw[0] * l0.y + dw[1] * l1.y) + dw[2] * l2.y) * k_depth,
                 ((dw[0] * l0.z + dw[1] * l1.z) + dw[2] * l2.z) * k_depth, 0.0f};
    g.box = box, g.e0 = e0, g.e1 = e1, g.e2 = e2, g.dq = dq, g.l0 = l0, g.l1 = l1, g.l2 = l2;
    g.ox = ox, g.oy = oy, g.det = det, g.s = s, g.culled = culled, g.n_in = n_in;
    return g;
}

/* The local edges (clbump.h, LOCAL_EDGE_FLOAT4S) of the lanes k of bits, one line a triangle:
 * the edges signed by the facing, the origin in the first two's w, the facing in the third's
 * (+1 front, -1 back), and the triangle's face, which shading reads from this line instead of
 * the faces' (loaded again here: kept in the group's registers through the drawing, setup took
 * 1.13-1.17 of its time, against 1.04-1.08) */
ALWAYS_INLINE void store_local_edges(__global float4 *local_edges, int t0, int bits, GroupLanes g,
                                     __global const int4 *faces) {
    STORE_LANES_WHERE(local_edges, LOCAL_EDGE_FLOAT4S, 0, t0, bits, g.s * g.l0.x, g.s * g.l0.y, g.s * g.l0.z, g.ox)
    STORE_LANES_WHERE(local_edges, LOCAL_EDGE_FLOAT4S, 1, t0, bits, g.s * g.l1.x, g.s * g.l1.y, g.s * g.l1.z, g.oy)
    float8 facing = g.det < 0.0f ? 1.0f : -1.0f;
    STORE_LANES_WHERE(local_edges, LOCAL_EDGE_FLOAT4S, 2, t0, bits, g.s * g.l2.x, g.s * g.l2.y, g.s * g.l2.z, facing)
    STORE_WHERE(local_edges, LOCAL_EDGE_FLOAT4S, LOCAL_EDGE_FACE, t0, bits, as_float4(faces[t0 + k]))
}

#ifdef SMALL_IN_SETUP /* (a build without it has no back faces to defer, and builds none of this) */
/* ---- small back faces drawn after the front faces (defer_back) ------------------------
 * Where a mesh is closed and seen from outside, the front faces cover every sample that a
 * back face covers, nearer; drawn after them, a back face finds every key nearer than its
 * own, and its loop over its box changes nothing. On the 1M torus at 1024 the back faces'
 * drawing was a fifth of setup's time (optimisation log, twentieth session). So setup draws
 * its small front faces and records, for each group, the small back faces with samples,
 * the union of their sample ranges, and a bound on the depth u they can give any sample there;
 * draw_deferred_back, run after setup, computes the group again and draws them only where a
 * key of that union is not nearer than the bound. That is exact for any mesh, closed or not:
 * a back face it leaves out would have lost the atomic min at every sample it covers (its key
 * there is farther than the one found, which keys only fall from), so the keys, and the
 * image, are the same bits as when setup draws every triangle. */
#define DEFER_MAX_SIDE 16 /* columns and rows of a group's union at most (keys_nearer); past them
                          * (a group of scattered triangles) setup draws its back faces at once */

/* An upper bound on the depth u that the drawing computes for each lane's triangle at any sample
 * of its range (columns c0 .. c0 + cols - 1, rows r0 .. r0 + rows - 1, sample offset (sx, sy)).
 * u = (dq.x (px - ox) + dq.y (py - oy)) + dq.z is linear in the sample, so its largest exact
 * value on the range is at a corner. In float, an evaluation (the differences, the products and
 * the two sums each rounded) is within 4 S 2^-24 of exact, S = |dq.x (px - ox)| + |dq.y (py - oy)|
 * + |dq.z|; and `most`, the sum of each axis's larger term in the drawing's order, is at least the
 * computed value at every corner (rounding is monotonic). So every sample's computed u is at
 * most `most` + 8 S 2^-24, with S its largest on the range. The margin taken is 32 S 2^-24 (2e-6
 * of S): a closed mesh's front and back surfaces come that close only at its silhouette, where
 * the back face is drawn anyway. Not finite (a degenerate plane): infinity, which no key is
 * nearer than. No drawn sample has u <= -1 (inside_lanes), so the bound is at least that. */
ALWAYS_INLINE float8 depth_bound_lanes(Lanes4 dq, float8 ox, float8 oy, int8 c0, int8 r0, int8 cols, int8 rows,
                                       float sx, float sy) {
    float8 xa = (TO_FLOAT8(c0) + sx) - ox, xb = (TO_FLOAT8(c0 + cols - 1) + sx) - ox;
    float8 ya = (TO_FLOAT8(r0) + sy) - oy, yb = (TO_FLOAT8(r0 + rows - 1) + sy) - oy;
    float8 ax = dq.x * xa, bx = dq.x * xb, ay = dq.y * ya, by = dq.y * yb;
    float8 most = (MAXF(ax, bx) + MAXF(ay, by)) + dq.z;
    float8 size = (MAXF(MAXF(ax, -ax), MAXF(bx, -bx)) + MAXF(MAXF(ay, -ay), MAXF(by, -by))) + MAXF(dq.z, -dq.z);
    float8 bound = most + size * 0x1p-19f;
    return bound <= FLT_MAX ? MAXF(bound, -1.0f) : (float8)(INFINITY);
}

/* The first word of a record (deferred_record, cull_clusters): the lanes it holds, and the
 * columns and rows of the samples whose keys draw_deferred_back tests (record_keys_nearer) */
#define RECORD_X(lanes, cols, rows) ((lanes) | (cols) << 8 | (rows) << 16)

/* A group's record for draw_deferred_back: (lanes | union's columns << 8 | its rows << 16, its
 * first column, its first row, the depth key of the u bound), the lanes its small back faces with
 * samples (lanes 0 where there are none, or their union is wider or taller than DEFER_MAX_SIDE).
 * A key is nearer than every such sample's where its high half is below the record's w. */
ALWAYS_INLINE int4 deferred_record(GroupLanes g, int8 c0, int8 r0, int8 cols, int8 rows, int8 area, float sx,
                                   float sy) {
    int8 back = (area > 0) & (g.det > 0.0f);
    int lanes = MASK_BITS(back);
    if (!lanes) return (int4)(0);
    int u0 = lanes_min(back ? c0 : INT_MAX), v0 = lanes_min(back ? r0 : INT_MAX);
    int u1 = lanes_max(back ? c0 + cols - 1 : -1), v1 = lanes_max(back ? r0 + rows - 1 : -1);
    int ucols = u1 - u0 + 1, vrows = v1 - v0 + 1;
    if (ucols > DEFER_MAX_SIDE || vrows > DEFER_MAX_SIDE) return (int4)(0);
    float bound = lanes_maxf(back ? depth_bound_lanes(g.dq, g.ox, g.oy, c0, r0, cols, rows, sx, sy) : -1.0f);
    return (int4)(RECORD_X(lanes, ucols, vrows), u0, v0, (int)depth_key(bound));
}

/* The record's lanes as a lane mask (-1 where deferred) */
ALWAYS_INLINE int8 deferred_lanes(int4 record) { return ((int8)(record.x) >> LANE_INDEX & 1) != 0; }

/* ---- back-facing clusters (cull_clusters) ---------------------------------------------
 * Half of a closed mesh's triangles face away from the eye, and setup computes each of them
 * (its corners, box, edges and depth plane) only to record it for draw_deferred_back, which on
 * the 1M torus at 1024 then leaves 93 % of them undrawn. A cluster is CLUSTER_GROUPS consecutive
 * groups of eight (a mesh's neighbouring triangles are mostly listed together), with its box
 * and the cone of its normals (pipeline.back_clusters, once per mesh). Where the cone shows
 * that every triangle of it faces away by a margin, and its box lies in front of the near plane
 * and inside the image, setup leaves the whole cluster out, and draw_deferred_back tests the
 * keys of the box's samples against the nearest depth u the box can give and, only where one is not
 * nearer, sets the cluster up whole. Exact, as the deferred back faces are: a triangle left out
 * would have lost every depth test it took. The conditions also make setup count none of a
 * cluster's triangles as clipped or culled (every corner in front of the near plane, every box
 * in the image, no triangle edge-on or degenerate), so the counts are the same too. */
/* CLUSTER_GROUPS: groups of eight a cluster, -D from pipeline.raster_defines (CLUSTER_TRIANGLES / 8) */
#define CLUSTER_MAX_SIDE 32   /* columns and rows of a cluster's samples at most (keys_nearer) */
#define CLUSTER_FACING 0.2f   /* cos of the widest angle a triangle makes with the view ray (0.1-0.3 as fast) */

/* The eye in the mesh's centred coordinates: where the pixel projection M = (A | b) is 0,
 * -A^-1 b, by Cramer's rule; in double where the device has it, so that only the rows' own
 * float32 rounding is left (A's entries reach thousands). No image depends on it (a triangle
 * left out loses no depth test it could win), and the counts only through the facing test,
 * whose margin (cos 0.2 of a cluster's distance) is far wider than the eye's error. */
static inline float3 eye_of(float4 m0, float4 m1, float4 m2) {
#ifdef cl_khr_fp64
    double3 a0 = convert_double3(m0.xyz), a1 = convert_double3(m1.xyz), a2 = convert_double3(m2.xyz);
    double3 c0 = cross(a1, a2), c1 = cross(a2, a0), c2 = cross(a0, a1);
    double det = dot(a0, c0);
    double3 e = -((double)m0.w * c0 + (double)m1.w * c1 + (double)m2.w * c2) / det;
    return convert_float3(e);
#else
    float3 c0 = cross3(m1.xyz, m2.xyz), c1 = cross3(m2.xyz, m0.xyz), c2 = cross3(m0.xyz, m1.xyz);
    return -(m0.w * c0 + m1.w * c1 + m2.w * c2) / dot3(m0.xyz, c0);
#endif
}

/* Eight clusters a work-item, one per float8 lane as in setup: their records for
 * setup_triangles and draw_deferred_back, in deferred_record's layout (all eight lanes | sample
 * columns << 8 | rows << 16, first column, first row, the depth key of the u bound), or 0 where setup
 * takes a cluster's groups as usual (one cluster a work-item, scalar, took 1 ms on the 1M torus).
 * bounds[3 c .. 3 c + 2]: the box's low and high corners, and the cone (unit axis a, cos of its
 * half-angle; -1 where the cluster may never be left out). */
__kernel void cull_clusters(__global const float4 *bounds, int n_clusters, float4 m0, float4 m1, float4 m2,
                            float near, float depth_ref, int width, int height, float sx, float sy,
                            __global int4 *records) {
    int first = get_global_id(0) * 8;
    if (first >= n_clusters) return;
    int n = n_clusters - first < 8 ? n_clusters - first : 8;
    float4 lo_[8], hi_[8], cone_[8];
    for (int k = 0; k < 8; ++k) {
        int c = k < n ? first + k : first;
        lo_[k] = bounds[3 * c], hi_[k] = bounds[3 * c + 1], cone_[k] = bounds[3 * c + 2];
    }
    Lanes4 lo = lanes_of_float4(lo_), hi = lanes_of_float4(hi_), cone = lanes_of_float4(cone_);
    /* every triangle faces away: for a point p of the box (within r of its centre) and a normal
     * n within the cone's half-angle t of a, (p - eye).n >= |d| cos(phi + t) - r, d the centre
     * from the eye, phi its angle to a (both under 90 degrees, so phi + t under 180) */
    float3 eye = eye_of(m0, m1, m2);
    Lanes3 h = {0.5f * (hi.x - lo.x), 0.5f * (hi.y - lo.y), 0.5f * (hi.z - lo.z)};
    Lanes3 d = {(lo.x + h.x) - eye.x, (lo.y + h.y) - eye.y, (lo.z + h.z) - eye.z}, a = {cone.x, cone.y, cone.z};
    float8 r = sqrt_lanes(dot3_lanes(h, h)), dl = sqrt_lanes(dot3_lanes(d, d));
    float8 cos_t = cone.w, cos_phi = dot3_lanes(d, a) / dl;
    float8 sin_t = sqrt_lanes(MAXF(1.0f - cos_t * cos_t, 0.0f));
    float8 sin_phi = sqrt_lanes(MAXF(1.0f - cos_phi * cos_phi, 0.0f));
    int8 away = (LANE_INDEX < n) & (cos_t > 0.0f) & (cos_phi > 0.0f) &
                (dl * (cos_phi * cos_t - sin_phi * sin_t) - r >= CLUSTER_FACING * (dl + r));
    int8 cols = 0, rows = 0, c0 = 0, r0 = 0;
    float8 bound = 0.0f;
    if (MASK_BITS(away)) {
        /* the box's corners on screen, each in front of the near plane with a margin */
        float8 w_min = INFINITY, x0 = INFINITY, y0 = INFINITY, x1 = -INFINITY, y1 = -INFINITY;
        for (int k = 0; k < 8; ++k) {
            Lanes4 p = {k & 1 ? hi.x : lo.x, k & 2 ? hi.y : lo.y, k & 4 ? hi.z : lo.z, 0.0f};
            Lanes3 v = project_lanes(p, m0, m1, m2);
            away &= v.z >= near * (1.0f + 0x1p-8f);
            float8 x = v.x / v.z, y = v.y / v.z;
            w_min = MINF(w_min, v.z);
            x0 = MINF(x0, x), x1 = MAXF(x1, x), y0 = MINF(y0, y), y1 = MAXF(y1, y);
        }
        /* its samples (c + sx, r + sy) and the next one out each side (the corners' projection
         * and the coverage test round by under 1e-3 pixels); all of them in the image */
        away &= (x0 >= 1.0f) & (y0 >= 1.0f) & (x1 <= (float)(width - 1)) & (y1 <= (float)(height - 1));
        x0 = away ? x0 : 1.0f, y0 = away ? y0 : 1.0f, x1 = away ? x1 : 1.0f, y1 = away ? y1 : 1.0f;
        c0 = MAXF(TO_INT8(FLOOR8(x0 - sx)), 0), r0 = MAXF(TO_INT8(FLOOR8(y0 - sy)), 0);
        int8 c1 = MINF(TO_INT8(FLOOR8(x1 - sx)) + 1, width - 1), r1 = MINF(TO_INT8(FLOOR8(y1 - sy)) + 1, height - 1);
        cols = c1 - c0 + 1, rows = r1 - r0 + 1;
        /* The nearest u of the box, d / w_min - 1 (w is linear, so least at a corner), with a
         * margin of 2^-8 of d / w_min for the drawing's rounding: its depth planes come from the
         * corners in float, and are evaluated at samples inside their triangles, or outside by
         * the coverage test's rounding (~1e-6 pixels), where the facing bounds their slope. */
        bound = (depth_ref / w_min) * (1.0f + 0x1p-8f) - 1.0f;
        away &= (cols <= CLUSTER_MAX_SIDE) & (rows <= CLUSTER_MAX_SIDE) & (bound <= FLT_MAX);
    }
    int8 x = away ? RECORD_X(0xff, cols, rows) : 0;
    int xs[8] = TO_ARRAY(x), cs[8] = TO_ARRAY(c0), rs[8] = TO_ARRAY(r0);
    uint8 bits = depth_key_lanes(bound);
    uint bs[8] = TO_ARRAY(bits);
    for (int k = 0; k < n; ++k) records[first + k] = (int4)(xs[k], cs[k], rs[k], (int)bs[k]);
}
#endif

/* The arguments that setup_triangles, draw_deferred_back and setup_group share, first in each:
 * the mesh, the projection and image, and what setup writes of each group (emboss.cl's
 * EMBOSS_ARGS the same way) */
#define SETUP_ARGS                                                                                  \
    __global const int4 *faces, __global const float4 *pos, float4 m0, float4 m1, float4 m2, int nf,  \
        float near, float depth_ref, int width, int height, int tiles_x, __global float4 *edges,     \
        __global float4 *local_edges, __global float4 *depth_planes, __global float4 *bbox,          \
        volatile __global int *counts, volatile __global int *tile_counts, __global uchar *large_masks
#define SETUP_ARG_NAMES \
    faces, pos, m0, m1, m2, nf, near, depth_ref, width, height, tiles_x, edges, local_edges, depth_planes, bbox, \
        counts, tile_counts, large_masks

/* Group `group` (triangles 8 group .. 8 group + 7) as setup_triangles takes it: setup_lanes, then
 * what the frame's later kernels read of it, its counts and first binning step, and, with
 * draw_small, the drawing of its small triangles (with defer_back, the front faces only). */
ALWAYS_INLINE void setup_group(SETUP_ARGS, int draw_small, float sx, float sy, float u_near,
                               __global ulong *vis, int defer_back, __global int4 *deferred, int group) {
    int t0 = group * 8;
    int n = nf - t0 < 8 ? nf - t0 : 8;
    GroupLanes g = setup_lanes(faces, pos, m0, m1, m2, t0, n, near, depth_ref, width, height, draw_small, sx, sy, vis,
                               local_edges);
    Lanes4 box = g.box;
    /* bit k: triangle t0 + k is large (binning takes it): not culled and not small, which is
     * where tile_range is not empty (a box that is not culled lies in [0, width] x [0, height]) */
    int8 valid = LANE_INDEX < n;
    int large_bits = MASK_BITS(valid & (box.x <= box.z) & (BOX_IS_SMALL(box) == 0));
    /* what only rasterization reads: all of it, unless this group's triangles are all drawn here */
    bool coverage_data = true;
#ifdef SMALL_IN_SETUP
    coverage_data = !draw_small || large_bits;
#endif
    if (coverage_data) {
        STORE_LANES(edges, 3, 0, t0, n, g.e0.x, g.e0.y, g.e0.z, 0.0f)
        STORE_LANES(edges, 3, 1, t0, n, g.e1.x, g.e1.y, g.e1.z, 0.0f)
        STORE_LANES(edges, 3, 2, t0, n, g.e2.x, g.e2.y, g.e2.z, 0.0f)
        STORE_LANES(depth_planes, 1, 0, t0, n, g.dq.x, g.dq.y, g.dq.z, 0.0f)
        STORE_LANES(bbox, 1, 0, t0, n, box.x, box.y, box.z, box.w)
    }
    /* counts[1], counts[2] += clipped, culled; drawn = nf - both (host). Decided in lanes: only
     * the rare cases touch the shared counters, so they are seldom contended. (Lane by lane, this
     * and the large bits were an eighth of setup's samples on the 1M torus.) */
    int culled_bits = MASK_BITS(valid & g.culled), clipped_bits = MASK_BITS(valid & !g.culled & (g.n_in < 3));
    if (culled_bits) ATOMIC_ADD_INT(&counts[2], popcount(culled_bits));
    if (clipped_bits) ATOMIC_ADD_INT(&counts[1], popcount(clipped_bits));
    large_masks[group] = (uchar)large_bits; /* for bin_fill */
    float bx[8] = TO_ARRAY(box.x), by[8] = TO_ARRAY(box.y), bz[8] = TO_ARRAY(box.z), bw[8] = TO_ARRAY(box.w);
    for (int bits = large_bits; bits; bits &= bits - 1) {
        int k = NEXT_BIT(bits), t = t0 + k;
        /* binning, first step: tile_counts[tile] += large triangles that may touch it
         * (it starts at 0, and bin_fill counts it back down to 0 for the next frame) */
        int4 tr = tile_range((float4)(bx[k], by[k], bz[k], bw[k]), width, height);
        float4 f0 = edges[3 * t], f1 = edges[3 * t + 1], f2 = edges[3 * t + 2];
        for (int ty = tr.y; ty <= tr.w; ++ty)
            for (int tx = tr.x; tx <= tr.z; tx += 8)
                for (int covered /* (bin_fill's) */, hit = binned_tiles(f0, f1, f2, tr, tx, ty, &covered); hit;
                     hit &= hit - 1)
                    ATOMIC_ADD_INT(&tile_counts[ty * tiles_x + tx + NEXT_BIT(hit)], 1);
    }
    int read_bits = (1 << n) - 1; /* the lanes whose local edges rasterization or shading reads */
#ifdef SMALL_IN_SETUP
    if (draw_small) {
        int8 c0, r0, cols, rows, area;
        small_box_sample_lanes(box, valid, sx, sy, width, height, &c0, &r0, &cols, &rows, &area);
        if (defer_back) { /* the small back faces wait for draw_deferred_back */
            int4 record = deferred_record(g, c0, r0, cols, rows, area, sx, sy);
            deferred[group] = record;
            area = deferred_lanes(record) ? 0 : area;
        }
        /* the large triangles (raster_tiles reads them), and the small ones that can hold a
         * sample; the rest no kernel of the frame reads, and most small triangles of a fine
         * mesh are among them: they cover no sample, or were behind a nearer one */
        read_bits = large_bits | draw_small_lanes(g.e0, g.e1, g.e2, g.dq, g.ox, g.oy, c0, r0, cols, area, t0, width,
                                                  sx, sy, u_near, vis);
    }
#endif
    if (read_bits) store_local_edges(local_edges, t0, read_bits, g, faces);
}

__kernel void setup_triangles(SETUP_ARGS, int draw_small, float sx, float sy, float u_near,
                              __global ulong *vis, int defer_back, __global int4 *deferred, int clusters,
                              __global const int4 *cluster_records) {
    int group = get_global_id(0);
    if (group * 8 >= nf) return;
#ifdef SMALL_IN_SETUP
    if (clusters && cluster_records[group / CLUSTER_GROUPS].x) { /* the whole cluster waits */
        large_masks[group] = 0;
        return;
    }
#endif
    setup_group(SETUP_ARG_NAMES, draw_small, sx, sy, u_near, vis, defer_back, deferred, group);
}

#ifdef SMALL_IN_SETUP
/* Whether every key of columns c0 .. c0 + cols - 1, rows r0 .. r0 + rows - 1 (the image at
 * least 8 wide) has its high half (depth_key) below bound: a surface there nearer than what
 * the bound's triangles can give. Other groups' draws may be lowering these keys meanwhile, which
 * keeps it true: a key found below the bound stays below. A row's keys in loads of 8 (key by key,
 * with a branch each, draw_deferred_back took 1.7x as long on the 1M torus at 1024); in the
 * checker key by key, each load atomic as the draws' are. */
ALWAYS_INLINE bool keys_nearer(__global ulong *vis, int width, int c0, int r0, int cols, int rows, uint bound) {
#ifdef CHECKER
    for (int r = r0; r < r0 + rows; ++r)
        for (int c = c0; c < c0 + cols; ++c)
            if ((uint)(ATOMIC_LOAD_U64(&vis[r * width + c]) >> 32) >= bound) return false;
    return true;
#else
    int8 farther = 0;
    for (int c = c0; c < c0 + cols; c += 8) {
        int first = c < width - 8 ? c : width - 8; /* eight keys of the row that lie in the image */
        int8 col = first + LANE_INDEX;
        int8 far = 0;
        for (int r = r0; r < r0 + rows; ++r) {
            ulong8 keys;
            LOAD_UNALIGNED8(keys, vis + r * width + first);
            far |= TO_UINT8(keys >> 32) >= bound;
        }
        farther |= far & (col >= c) & (col < c0 + cols);
    }
    return !MASK_BITS(farther);
#endif
}

/* keys_nearer over a record's samples, against its bound (RECORD_X, deferred_record) */
ALWAYS_INLINE bool record_keys_nearer(__global ulong *vis, int width, int4 record) {
    return keys_nearer(vis, width, record.y, record.z, record.x >> 8 & 0xff, record.x >> 16, (uint)record.w);
}

/* draw_deferred_back's part for one group that setup drew, once every group's front faces are
 * drawn: where a key of its deferred back faces' union is not nearer than their bound, it computes
 * the group again (setup_lanes) and draws them, storing the local edges of those that were the
 * nearer at a sample. */
ALWAYS_INLINE void draw_deferred_group(__global const int4 *faces, __global const float4 *pos, float4 m0, float4 m1,
                                       float4 m2, int nf, float near, float depth_ref, int width, int height,
                                       __global float4 *local_edges, int4 record, float sx, float sy,
                                       float u_near, __global ulong *vis, int group) {
    if (!(record.x & 0xff) || record_keys_nearer(vis, width, record)) return;
    int t0 = group * 8, n = nf - t0 < 8 ? nf - t0 : 8;
    GroupLanes g = setup_lanes(faces, pos, m0, m1, m2, t0, n, near, depth_ref, width, height, false, sx, sy, vis,
                               local_edges);
    int8 c0, r0, cols, rows, area;
    small_box_sample_lanes(g.box, deferred_lanes(record), sx, sy, width, height, &c0, &r0, &cols, &rows, &area);
    int nearer = draw_small_lanes(g.e0, g.e1, g.e2, g.dq, g.ox, g.oy, c0, r0, cols, area, t0, width, sx, sy,
                                  u_near, vis);
    if (nearer) store_local_edges(local_edges, t0, nearer, g, faces);
}

/* One cluster's groups a work-item (CLUSTER_GROUPS), once every group's front faces are drawn:
 * a group that setup drew, its deferred back faces (draw_deferred_group); a cluster that setup
 * left out (clusters, cluster_records), where a key of its box is not nearer than the cluster
 * can be, its groups set up whole, as setup_triangles would have (large triangles binned,
 * counts counted), back faces drawn with the front faces. */
__kernel void draw_deferred_back(SETUP_ARGS, float sx, float sy, float u_near, __global ulong *vis,
                                 __global const int4 *deferred, int clusters, __global const int4 *cluster_records) {
    int cluster = get_global_id(0), g0 = cluster * CLUSTER_GROUPS, groups = (nf + 7) / 8;
    if (g0 >= groups) return;
    int g1 = g0 + CLUSTER_GROUPS < groups ? g0 + CLUSTER_GROUPS : groups;
    int4 record = clusters ? cluster_records[cluster] : (int4)(0);
    if (record.x) {
        if (record_keys_nearer(vis, width, record)) return;
        for (int group = g0; group < g1; ++group)
            setup_group(SETUP_ARG_NAMES, 1, sx, sy, u_near, vis, 0, 0, group);
        return;
    }
    for (int group = g0; group < g1; ++group)
        draw_deferred_group(faces, pos, m0, m1, m2, nf, near, depth_ref, width, height, local_edges, deferred[group],
                            sx, sy,
                            u_near, vis, group);
}
#endif

/* Exclusive prefix sum of the counts, by one work-item: a few hundred thousand tiles
 * at most, well under a millisecond, and no barriers for PoCL to compile (a
 * work-group scan cost 0.3 s of compilation on a cold cache). tile_offsets[n_tiles]
 * and counts[3] get the total, which the host compares with the bins' capacity. */
__kernel void bin_offsets(__global const int *tile_counts, int n_tiles, __global int *tile_offsets,
                          __global int *counts) {
    int run = 0;
    for (int i = 0; i < n_tiles; ++i) {
        tile_offsets[i] = run;
        run += tile_counts[i];
    }
    tile_offsets[n_tiles] = run;
    counts[3] = run;
}

/* What bin_fill tells raster_tiles of a bin entry (bin_rows, a byte beside each): the tile's
 * rows r0 .. r1 that the triangle's box can reach, at any sample offset (bits 0-2 and 3-5), and
 * BIN_COVERED where the tile lies inside its edges (tiles_touched's covered). Rows outside the
 * box are never tested: at 256 x 256 on the small meshes, where triangles span few tiles,
 * rasterization took 0.78-0.93 of its time (optimisation log). */
#define BIN_ROWS(r0, r1) ((uchar)((r0) | ((r1) << 3)))
#define BIN_ROW0(rows) ((rows) & 7)
#define BIN_ROW1(rows) (((rows) >> 3) & 7)
#define BIN_COVERED 0x40

/* The large triangles into their tiles' bins, eight triangles a work-item as in setup,
 * found from setup's masks: a pass over every triangle's box cost 1.0-1.3 ms on the 1M
 * torus, with none to bin. */
__kernel void bin_fill(__global const float4 *bbox, __global const float4 *edges, __global const uchar *large_masks,
                       int nf, int width, int height, int tiles_x, __global const int *tile_offsets,
                       volatile __global int *tile_counts, int capacity, __global uint *bins,
                       __global uchar *bin_rows) {
    int t0 = get_global_id(0) * 8;
    if (t0 >= nf) return;
    for (int bits = large_masks[get_global_id(0)]; bits; bits &= bits - 1) {
        int t = t0 + NEXT_BIT(bits);
        float4 box = bbox[t];
        int4 tr = tile_range(box, width, height), p = any_offset_range(box, width, height); /* p: its rows */
        float4 e0 = edges[3 * t], e1 = edges[3 * t + 1], e2 = edges[3 * t + 2];
        for (int ty = tr.y; ty <= tr.w; ++ty) {
            int y0 = ty * TILE, r0 = p.y > y0 ? p.y - y0 : 0, r1 = p.w < y0 + TILE - 1 ? p.w - y0 : TILE - 1;
            for (int tx = tr.x; tx <= tr.z; tx += 8) {
                int covered, hit = binned_tiles(e0, e1, e2, tr, tx, ty, &covered);
#ifdef NO_COVERED_TILES /* (a test's build: raster_tiles tests every sample's edges) */
                covered = 0;
#endif
                for (; hit; hit &= hit - 1) {
                    int k = NEXT_BIT(hit), tile = ty * tiles_x + tx + k;
                    int slot = tile_offsets[tile] + ATOMIC_ADD_INT(&tile_counts[tile], -1) - 1;
                    if (slot < capacity) {
                        bins[slot] = (uint)t;
                        bin_rows[slot] = BIN_ROWS(r0, r1) | (covered & (1 << k) ? BIN_COVERED : 0);
                    }
                }
            }
        }
    }
}

/* Row r's nearest keys so far, (depth[r], tri[r]), updated with triangle t's at the row's u where `in`:
 * nearer, or as near and of a lower index */
#define KEEP_NEARER(in)                                                                        \
    {                                                                                          \
        uint8 d = depth_key_lanes(u);                                                          \
        int8 nearer = (in) & ((d < depth[r]) | ((d == depth[r]) & ((uint8)(t) < tri[r])));     \
        depth[r] = nearer ? d : depth[r];                                                      \
        tri[r] = nearer ? (uint8)(t) : tri[r];                                                 \
    }

/* One work-item per tile, the tile's rows in float8 lanes (PoCL does not vectorise
 * across work-items here either): per binned triangle and row, the same edge values,
 * u and tests as inside_lanes says, lane by lane (the terms that do not change along a row
 * computed once per triangle; the sums in the same order, so the same bits). The
 * nearest key per sample is kept as its two halves, (depth_key(u), triangle), compared
 * lexicographically like the 64-bit key. */
__kernel void raster_tiles(__global const float4 *edges, __global const float4 *local_edges,
                           __global const float4 *depth_planes, __global const int *tile_offsets,
                           __global const uint *bins, __global const uchar *bin_rows, int capacity, int width,
                           int height, int tiles_x, int n_tiles, float ox, float oy, float u_near,
                           __global ulong *vis) {
    int tile = get_global_id(0);
    if (tile >= n_tiles) return;
    int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
    int begin = tile_offsets[tile], end = tile_offsets[tile + 1];
    end = end < capacity ? end : capacity;
#ifdef SMALL_IN_SETUP
    if (begin >= end) return; /* nothing large here: vis holds the small triangles already */
#endif
    uint8 depth[TILE], tri[TILE]; /* NO_TRIANGLE's halves where nothing was hit */
    for (int r = 0; r < TILE; ++r) depth[r] = tri[r] = (uint8)(0xffffffffu);
    float8 px = TO_FLOAT8(x0 + LANE_INDEX) + ox;
    for (int j = begin; j < end; ++j) {
        uint t = bins[j], rows = bin_rows[j];
        float4 q = depth_planes[t];
        float qx = local_edges[LOCAL_EDGE_FLOAT4S * t].w, qy = local_edges[LOCAL_EDGE_FLOAT4S * t + 1].w;
        float8 aw = q.x * (px - qx);
        if (rows & BIN_COVERED) { /* every sample inside the edges: only the near plane to test */
            for (int r = 0; r < TILE; ++r) {
                float py = (float)(y0 + r) + oy;
                float8 u = (aw + q.y * (py - qy)) + q.z;
                KEEP_NEARER((u > -1.0f) & (u <= u_near));
            }
            continue;
        }
        float4 e0 = edges[3 * t], e1 = edges[3 * t + 1], e2 = edges[3 * t + 2];
        int8 tl0 = top_left(e0) ? -1 : 0, tl1 = top_left(e1) ? -1 : 0, tl2 = top_left(e2) ? -1 : 0;
        float8 a0 = e0.x * px, a1 = e1.x * px, a2 = e2.x * px;
        for (int r = BIN_ROW0(rows), r1 = BIN_ROW1(rows); r <= r1; ++r) {
            float py = (float)(y0 + r) + oy;
            float8 E0 = (a0 + e0.y * py) + e0.z, E1 = (a1 + e1.y * py) + e1.z, E2 = (a2 + e2.y * py) + e2.z;
            float8 u = (aw + q.y * (py - qy)) + q.z;
            KEEP_NEARER(inside_lanes(E0, E1, E2, u, tl0, tl1, tl2, u_near));
        }
    }
    /* The keys into vis a row at a time: a tile row inside the image as one 64-byte store (at
     * any alignment: the width need not be a multiple of 8), the image's partial last column of
     * tiles key by key. Key by key everywhere (the compiler kept 64 scalar stores and their
     * packing), rasterization took 1.3-2.3x as long on the small meshes at 1024 (optimisation log). */
    for (int r = 0; r < TILE && y0 + r < height; ++r) {
        __global ulong *row = vis + (y0 + r) * width + x0;
        ulong8 key = (TO_ULONG8(depth[r]) << 32) | TO_ULONG8(tri[r]);
        if (x0 + TILE <= width) {
#ifdef SMALL_IN_SETUP /* small triangles are drawn already: keep the nearer */
            ulong8 was;
            LOAD_UNALIGNED8(was, row);
            key = key < was ? key : was;
#endif
            STORE_UNALIGNED8(row, key);
        } else {
            ulong k8[TILE] = TO_ARRAY(key);
            for (int k = 0; k < width - x0; ++k) {
#ifdef SMALL_IN_SETUP
                row[k] = k8[k] < row[k] ? k8[k] : row[k];
#else
                row[k] = k8[k];
#endif
            }
        }
    }
}

/* Eight small triangles per work-item, one per float8 lane (PoCL does not vectorise
 * across work-items here: each triangle's loop over its box has its own length; one
 * triangle's 2-3 pixel-wide box would fill few lanes of a row). */
__kernel void rasterize_small(__global const float4 *edges, __global const float4 *local_edges,
                              __global const float4 *depth_planes, __global const float4 *bbox, int nf, int width,
                              int height, float ox, float oy, float u_near, __global ulong *vis) {
    int t0 = get_global_id(0) * 8;
    if (t0 >= nf) return;
    float4 a[8], b[8], c[8], q[8], box[8];
    float qx[8], qy[8];
    UNROLL /* (left rolled: 1.07x as long) */
    for (int k = 0; k < 8; ++k) {
        int t = t0 + k < nf ? t0 + k : t0; /* past the end: a valid triangle, with no samples */
        a[k] = edges[3 * t], b[k] = edges[3 * t + 1], c[k] = edges[3 * t + 2], q[k] = depth_planes[t];
        /* its origin */
        qx[k] = local_edges[LOCAL_EDGE_FLOAT4S * t].w, qy[k] = local_edges[LOCAL_EDGE_FLOAT4S * t + 1].w;
        box[k] = bbox[t];
    }
    int8 c0, r0, cols, rows, area;
    small_box_sample_lanes(lanes_of_float4(box), LANE_INDEX < nf - t0, ox, oy, width, height, &c0,
                           &r0, &cols, &rows, &area);
    draw_small_lanes(lanes_of_float4(a), lanes_of_float4(b), lanes_of_float4(c), lanes_of_float4(q),
                     FROM_ARRAY(float8, qx, ), FROM_ARRAY(float8, qy, ), c0, r0, cols, area, t0, width, ox, oy, u_near,
                     vis);
}

/* vis = no surface anywhere (-DSMALL_IN_SETUP): before the small triangles are drawn,
 * since raster_tiles then keeps what it finds instead of writing every pixel. CLEAR_KEYS keys a
 * work-item, one 64-byte store (the buffer is aligned to the device's base alignment): one key a
 * work-item took 3x as long, 0.78 ms at 1024 x 1024, for PoCL's work-group overhead (16,384
 * groups). Ordinary stores: non-temporal ones cleared faster still, but setup's drawing then
 * found the keys in memory, not in the cache, and setup took 1.014x as long (bench/RESULTS.md,
 * optimisation log, fifteenth session). */
#define CLEAR_KEYS 8 /* (pipeline.CLEAR_KEYS) */
__kernel void clear_visibility(__global ulong *vis, int n) {
    int i = get_global_id(0) * CLEAR_KEYS;
    if (i + CLEAR_KEYS <= n) {
        *(__global ulong8 *)(vis + i) = (ulong8)(NO_TRIANGLE);
    } else {
        for (; i < n; ++i) vis[i] = NO_TRIANGLE;
    }
}
