"""Each stage's time next to its floor: bytes over the measured bandwidth, arithmetic
over the measured rate, both measured in this run.

    python bench/floors.py [--size 1024] [--frames 15]

The byte and operation counts per item are a model read off the kernels (counted
below, next to each stage); a floor is max(bytes / bandwidth, flops / rate) with the
copy bandwidth of a 64 MB float4 copy kernel and the float8 multiply-add rate of
PoCL on this machine. Gathers are counted as the bytes they fetch, which makes the
floors optimistic for the image-space passes (their reads are scattered).
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import clbump  # noqa: E402
from clbump import pipeline, shapes  # noqa: E402
from clbump.runtime import event_ms, get_runtime, kernel_source  # noqa: E402

PROBE = r"""
__kernel void copy4(__global const float4 *a, __global float4 *b) { int i = get_global_id(0); b[i] = a[i]; }
__kernel void madd8(__global float8 *x, float a, float b, int n) {
    int i = get_global_id(0);
    float8 v0 = x[i], v1 = v0 + 1.0f, v2 = v0 + 2.0f, v3 = v0 + 3.0f; /* independent chains */
    for (int k = 0; k < n; ++k) { v0 = v0 * a + b; v1 = v1 * a + b; v2 = v2 * a + b; v3 = v3 * a + b; }
    x[i] = v0 + v1 + v2 + v3;
}
"""

# Per-item bytes moved and arithmetic operations, read off the kernels.
VISIBLE_LOCAL_EDGES = 64  # bytes a triangle holding a pixel: its local edges and face, which shading reads
MODEL = {
    # setup_triangles, per triangle: faces 16 B + 3 corner positions 48 B in; edges (48 B),
    # local edges (64 B: with the face), depth plane and box (16 B each) out; 3 projections (54),
    # near clip and box (~30), 6 cross products (54; the 3 of the coverage edges in double,
    # at half the rate: 27 more, and ~27 conversions), depth plane and the rest (~40)
    "setup": ("triangles", 208, 234),
    # ... where setup draws the small triangles (Frame.small_in_setup, one sample): the
    # same in; out, the local edges (64 B) of the triangles that shading reads, which are at
    # least those holding a pixel at the end (counted: VISIBLE_LOCAL_EDGES; since the
    # nineteenth session setup writes no others' but those of triangles that were the nearer
    # at a sample for a while), and the edges, depth planes and boxes only for groups with a
    # large triangle (not counted: none on the 1M torus); plus the small triangles' samples at
    # rasterize_small's cost (1 B and ~22 operations a sample), and the visibility buffer's
    # clearing before it (8 B a pixel)
    "setup, drawing": ("triangles", 64, 234),
    # bin_offsets: a count in and an offset out per tile; bin_fill: box and edges per
    # triangle (64 B), an atomic and a bin entry per pair (~12 B)
    "bin": ("tiles+pairs", 8, 2),
    # raster_tiles, per (triangle, tile) pair: 64 samples x (3 edges, depth plane, tests:
    # ~22 operations), the triangle's 64 B (1 B per sample); rasterize_small the same
    # per sample of a small triangle's box; per pixel an 8 B key out (not counted). Since
    # the eighteenth session raster_tiles tests only the rows a triangle's box reaches, and
    # in the tiles it covers only the near plane: this counts more work than it does
    "rasterize": ("tested samples", 1, 22),
    # The shading passes, per covered pixel: its key 8 B in, 4 B out, its texture taps,
    # plus the triangle's data once per (run, triangle) visit (shading_visits: once per
    # pixel with LANES=1 or GATHER, once per distinct triangle of a 4 x 2-pixel run with LANES=8).
    # Entries: (unit, bytes per pixel, bytes per visit, operations per pixel).
    # emboss_fused: 8 height taps 32 B; visit: local edges with the face 64, uvs 24,
    # shifts 48 = 136 B; ~100 operations
    "passes (fused)": ("covered pixels", 44, 136, 100),
    # shade_blinn: 4 difference taps 32 B; visit: local edges with the face 64, uvs 24,
    # normals 48, positions 48 (the fallback normal), P_u and P_v 32 = 216 B; ~125 operations
    "shade:blinn": ("covered pixels", 44, 216, 125),
    # gathered, its corners from a record (shade.cl, corner records): visit: record 64, local
    # edges with the face 64, P_u and P_v 32 = 160 B (positions only for the rare fallback normal)
    "shade:blinn, gathered": ("covered pixels", 44, 160, 125),
    # shade_normalmap: 4 normal-map taps (two slopes each) 32 B; visit: local edges with the
    # face 64, uvs 24, lights 48 = 136 B; ~70 operations
    "shade:normalmap": ("covered pixels", 44, 136, 70),
    # the image, read from the device buffer and written into numpy (where it is copied: where
    # the kernels write the host's array, report.image_in_place, the frame reads back its counts only)
    "readback": ("pixels", 8, 0),
}


def measure_machine(rt, reps: int = 9):
    import pyopencl as cl

    prog = cl.Program(rt.ctx, PROBE).build()
    n = 4 * 1024 * 1024  # float4: 64 MB
    a = rt.buffer(n * 16)
    b = rt.buffer(n * 16)
    copy = cl.Kernel(prog, "copy4")
    copy.set_args(a, b)
    t = []
    for _ in range(reps):
        e = cl.enqueue_nd_range_kernel(rt.queue, copy, (n,), (64,))
        e.wait()
        t.append(event_ms(e))
    bandwidth = 2 * n * 16 / (np.median(t[2:]) * 1e-3)  # bytes read + written per second
    m = 1024 * 64
    x = rt.buffer(np.ones(m * 8, np.float32))
    madd = cl.Kernel(prog, "madd8")
    iters = 256
    madd.set_args(x, np.float32(0.999), np.float32(0.001), np.int32(iters))
    t = []
    for _ in range(reps):
        e = cl.enqueue_nd_range_kernel(rt.queue, madd, (m,), (64,))
        e.wait()
        t.append(event_ms(e))
    rate = m * 8 * iters * 4 * 2 / (np.median(t[2:]) * 1e-3)  # a multiply and an add each
    return bandwidth, rate


def raster_small() -> int:
    """raster.cl's SMALL, read from its source: a box of at most this many pixels is drawn on its
    own (a copy here had kept 48 after the kernel's became 128 in c4fac61)."""
    return int(re.search(r"^#define SMALL (\d+)", kernel_source("raster.cl"), re.M).group(1))


SMALL = raster_small()


def small_box_samples(renderer, scene, mesh, front_only=False) -> int:
    """Samples in the boxes of the triangles drawn one by one (by rasterize_small, or by
    setup where it draws them); with front_only, of the front faces only (where setup draws
    the back faces after them, it skips those it finds hidden: pipeline.defers_back_faces)."""
    # every box written: a build where setup does not draw the small triangles (it then
    # writes boxes only for groups of eight with a large triangle)
    least = pipeline.SMALL_IN_SETUP_MAX_PIXELS_PER_TRIANGLE
    pipeline.SMALL_IN_SETUP_MAX_PIXELS_PER_TRIANGLE = 0
    try:
        plain = clbump.Renderer(renderer.rt)
        plain.triangle_ids(scene, mesh=mesh)
    finally:
        pipeline.SMALL_IN_SETUP_MAX_PIXELS_PER_TRIANGLE = least
    dm = plain.device_mesh(mesh, False) if mesh is not None else plain.mesh_for(scene, False)
    frame = plain.frame_for(dm, scene.camera.width, scene.camera.height)
    box = np.empty((dm.n_faces, 4), np.float32)
    plain.rt.cl.enqueue_copy(plain.rt.queue, box, frame.bbox, is_blocking=True)
    w, h = box[:, 2] - box[:, 0] + 1, box[:, 3] - box[:, 1] + 1
    small = (box[:, 0] <= box[:, 2]) & (w * h <= SMALL)
    if front_only:  # the facing, in the third local edge's w (+1 front), which this build writes for all
        local_edges = np.empty((dm.n_faces, pipeline.LOCAL_EDGE_FLOAT4S, 4), np.float32)
        plain.rt.cl.enqueue_copy(plain.rt.queue, local_edges, frame.local_edges, is_blocking=True)
        small &= local_edges[:, 2, 3] > 0
    return int(np.sum(np.ceil(w[small]) * np.ceil(h[small])))


# cull_clusters, per cluster: its box and cone in (48 B) and its record out (16 B); its cone test
# and eight corners projected, each divided (~150 operations)
CLUSTER = (64, 150)


def left_out_clusters(renderer, dm, frame) -> tuple:
    """(clusters, triangles of left-out clusters that draw_deferred_back did not set up again) of
    the last frame (pipeline.culls_back_clusters), read off its cluster records and final keys.
    A cluster is set up again where a key of its box is not nearer than its bound when the kernel
    tests it; keys only fall after that (large triangles drawn later), so this counts at most the
    triangles that were left out."""
    if not pipeline.culls_back_clusters(frame, 1) or "clusters" not in frame.buffers:
        return 0, 0
    per = frame.raster_defines["CLUSTER_GROUPS"] * pipeline.TRIANGLES_PER_ITEM
    n = -(-dm.n_faces // per)
    records = np.empty((n, 4), np.int32)
    vis = np.empty(frame.width * frame.height, np.uint64)
    renderer.rt.cl.enqueue_copy(renderer.rt.queue, records, frame.buffers["clusters"], is_blocking=True)
    renderer.rt.cl.enqueue_copy(renderer.rt.queue, vis, frame.vis, is_blocking=True)
    high = (vis >> np.uint64(32)).astype(np.uint32).reshape(frame.height, frame.width)
    skipped = 0
    for c in np.nonzero(records[:, 0])[0]:
        x, c0, r0, bound = records[c]
        keys = high[r0:r0 + (x >> 16), c0:c0 + (x >> 8 & 0xFF)]
        if (keys < np.int32(bound).view(np.uint32)).all():
            skipped += min(per, dm.n_faces - c * per)
    return n, skipped


BUILD_NAMES = {1: "1 lane", 8: "8 lanes", "gather": "8 lanes, gathered"}


def shading_visits(ids: np.ndarray, build) -> int:
    """(run, triangle) pairs the shading kernels load a triangle's data for: one per
    covered pixel with one lane or gathering (each lane loads its own), one per distinct
    triangle of each 4 x 2-pixel run with eight one-triangle lanes."""
    if build in (1, "gather"):
        return int(np.sum(ids >= 0))
    cols, rows = pipeline.RUN_SHAPES[pipeline.SHADING_BUILDS[build]["LANES"]]
    h, w = ids.shape
    runs = np.full((-(-h // rows) * rows, -(-w // cols) * cols), -1, np.int64)
    runs[:h, :w] = ids
    runs = runs.reshape(runs.shape[0] // rows, rows, runs.shape[1] // cols, cols).swapaxes(1, 2)
    runs = np.sort(runs.reshape(-1, rows * cols), axis=1)
    distinct = (runs[:, 1:] != runs[:, :-1]) & (runs[:, 1:] >= 0)
    return int(np.sum(distinct) + np.sum(runs[:, 0] >= 0))


def stage_items(stage, method, report, covered, n_tiles, small_samples=0, drawn_in_setup=False,
                image_copied=True):
    if stage == "setup":
        return report.triangles
    if stage == "bin":
        return n_tiles + report.tile_pairs
    if stage == "rasterize":
        return (report.tile_pairs * 64 + (0 if drawn_in_setup else small_samples)) * report.samples ** 2
    if stage in ("passes (fused)", "shade"):
        return covered * report.samples ** 2
    if stage == "readback":
        return report.width * report.height if image_copied else None
    return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--frames", type=int, default=15)
    args = ap.parse_args(argv)
    rt = get_runtime()
    bandwidth, rate = measure_machine(rt)
    print(f"# Stage floors, {time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores, {platform.processor() or platform.machine()}")
    print(f"device: {rt.describe()}")
    print(f"measured: copy bandwidth {bandwidth / 1e9:.1f} GB/s (read + write), float8 multiply-add "
          f"{rate / 1e9:.1f} GFLOP/s\n")
    renderer = clbump.Renderer(reuse_visibility=False)  # every stage, every frame
    default = clbump.load_scene(clbump.default_scene_path()).with_(width=args.size, height=args.size)
    big = shapes.subdivide(shapes.torus(segments=256, rings=128), 2)
    cases = [("cylinder", default, None), ("1M torus", default.with_(eye=(0.0, 2.5, 3.0)), big)]
    print("| scene | method | stage | median ms | items | MB | Mflop | floor ms | ratio |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    for name, scene, mesh in cases:
        for method in ("emboss", "blinn", "normalmap"):
            sc = scene.with_(method=method)
            renderer.render(sc, mesh=mesh)
            stages = []
            for k in range(args.frames):
                a = 2 * np.pi * k / args.frames
                img, rep = renderer.render(sc.with_(to_light=(np.cos(a), np.sin(a), 1.0)), mesh=mesh)
                stages.append(rep.stage_ms)
            ids = renderer.triangle_ids(sc, mesh=mesh)
            covered = int(np.sum(ids >= 0))
            dm = renderer.device_mesh(mesh, False) if mesh is not None else renderer.mesh_for(sc, False)
            frame = renderer.frame_for(dm, sc.camera.width, sc.camera.height)
            build = frame.shading_build
            drawn_in_setup = frame.small_drawn_by_setup(sc.samples)
            visits = shading_visits(ids, build)
            small = small_box_samples(renderer, sc, mesh, pipeline.defers_back_faces(frame, sc.samples))
            clusters, skipped = left_out_clusters(renderer, dm, frame)
            n_tiles = -(-sc.camera.width // 8) * -(-sc.camera.height // 8)
            for stage in stages[0]:
                if stage in ("load", "build"):
                    continue
                ms = float(np.median([s.get(stage, 0.0) for s in stages]))
                key = f"shade:{method}" if stage == "shade" else stage
                if build == "gather" and f"{key}, gathered" in MODEL:  # a model of its own there
                    key = f"{key}, gathered"
                if stage == "setup" and drawn_in_setup:
                    key = "setup, drawing"
                items = stage_items(stage, method, rep, covered, n_tiles, small, drawn_in_setup,
                                    image_copied=not rep.image_in_place)
                if key not in MODEL or items is None:
                    print(f"| {name} | {method} | {stage} | {ms:.2f} | | | | | |")
                    continue
                if len(MODEL[key]) == 4:  # a shading pass: per pixel, and per triangle visit
                    _, b_pixel, b_visit, f = MODEL[key]
                    nbytes = items * b_pixel + visits * b_visit * rep.samples ** 2
                    flops = items * f
                    stage = f"{stage} ({BUILD_NAMES[build]})"
                else:
                    _, b, f = MODEL[key]
                    nbytes, flops = items * b, items * f
                if key == "setup, drawing":  # the visible triangles' local edges, the small
                    # triangles' samples (the front faces' where the back faces wait), and the clearing;
                    # not the triangles of clusters left out, but the clusters' own test
                    _, b, f = MODEL["rasterize"]
                    visible = np.unique(ids[ids >= 0]).size
                    taken = items - skipped
                    nbytes = (taken * MODEL[key][1] + visible * VISIBLE_LOCAL_EDGES + small * b
                              + rep.width * rep.height * 8 + clusters * CLUSTER[0])
                    flops = taken * MODEL[key][2] + small * f + clusters * CLUSTER[1]
                    items = taken
                    stage = "setup (draws the small triangles)"
                mb, mflop = nbytes / 1e6, flops / 1e6
                floor = max(nbytes / bandwidth, flops / rate) * 1e3
                ratio = f"{ms / floor:.1f}" if floor > 0 else ""  # nothing to do (no large triangle to bin)
                print(f"| {name} | {method} | {stage} | {ms:.2f} | {items} | {mb:.1f} | {mflop:.1f} | "
                      f"{floor:.2f} | {ratio} |")


if __name__ == "__main__":
    main()
