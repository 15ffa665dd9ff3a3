#!/usr/bin/env python3
"""Speed against error: clbump's methods on five scenes and four sizes, with two baselines.

    python bench/run.py [--quick] [--out DIR]

For every scene, resolution and method (blinn; emboss with shift 0.25, 0.5, 1, 2, 4;
normalmap): one warm-up frame, then ``--frames`` frames with the light turning around
the view axis (a new ``scene.with_(to_light=...)`` each frame), timed as the wall time
of ``Renderer.render`` from the call to the numpy image (the readback included), each
right after untimed frames of the same row and light (see ``run``). One
``clbump.Renderer`` per scene, so frames reuse its device buffers. Errors are against
blinn at the same settings and the same light: SSIM (scikit-image, data range 1,
``clbump.compare.compare_images``), mean and max absolute error, on ``--error-frames``
of the frames spread evenly over the turn (SSIM of a 2048^2 image costs ~1 s).

Baselines, measured side by side (same scene, size, method, lights; right after the
clbump rows they are compared with) and reported as their time / clbump's:

- ``numpy``: ``bench/numpy_baseline.py``, blinn and emboss in vectorised numpy float32;
- ``gl``: ``bench/gl_peer.py``, the seed's recipe in legacy OpenGL with a real
  accumulation buffer on Mesa's CPU rasterizer (OSMesa), emboss on the cylinder, run in a
  spawned process of its own (Mesa's and PoCL's LLVMs abort when loaded together).
  Skipped, saying why, without PyOpenGL (``pip install .[peers]``) or libOSMesa.

``--pin-malloc`` fixes glibc malloc's thresholds first (``pin_malloc``): with glibc's defaults the
numpy baseline's frames at 256 and 512 took 1.3-1.5x as long in some processes as in others, by
what the process had allocated before. The run's record says which state its frames had.

Output: the machine and a Markdown table on stdout, ``results.json``, ``results.csv``
and ``time_vs_error.png`` in ``--out`` (default ``bench/out/``), a progress bar on stderr.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
if HERE not in sys.path:
    sys.path.insert(0, HERE)

import clbump  # noqa: E402
from clbump import shapes  # noqa: E402
from clbump.compare import compare_images  # noqa: E402
from clbump.runtime import cpuinfo_field  # noqa: E402

import numpy_baseline  # noqa: E402

MESHES = os.path.dirname(clbump.default_scene_path())
METHODS = [("blinn", None)] + [("emboss", s) for s in (0.25, 0.5, 1.0, 2.0, 4.0)] + [("normalmap", None)]
TORUS_EYE = (0.0, 3.0, 3.0)  # the torus lies in the xz plane: look at it from 45 degrees up


def label(method: str, shift) -> str:
    return method if shift is None else f"{method} {shift:g}"


# -- scenes ----------------------------------------------------------------------------

@dataclass
class BenchScene:
    name: str
    scene: object               # clbump.Scene (method and size are set per row)
    mesh: object = None         # an in-memory clbump.Mesh, else scene.mesh_path is loaded
    triangles: int = 0
    peers: tuple = ("numpy",)   # the baselines that render this scene


def _file_scene(mesh_name: str, eye=(0.0, 0.0, 4.0)):
    return clbump.scene_from_dict({
        "mesh": {"path": mesh_name}, "bump": {"path": "bricks.png"},
        "camera": {"eye": list(eye)}, "render": {"method": "blinn"},
    }, path=os.path.join(MESHES, "<bench scene>"))


def make_scenes(names) -> list[BenchScene]:
    out = []
    for name in names:
        if name == "cylinder":
            bs = BenchScene(name, clbump.load_scene(clbump.default_scene_path()), peers=("numpy", "gl"))
        elif name == "sphere":
            bs = BenchScene(name, _file_scene("sphere.obj"))
        elif name == "plane":
            bs = BenchScene(name, _file_scene("plane.obj"))
        elif name == "torus":
            bs = BenchScene(name, _file_scene("torus.obj", TORUS_EYE))
        elif name == "torus-1M":
            mesh = shapes.subdivide(shapes.torus(segments=256, rings=128), 2)
            bs = BenchScene(name, _file_scene("torus.obj", TORUS_EYE), mesh=mesh)
        else:
            raise SystemExit(f"unknown scene {name!r}")
        m = bs.mesh if bs.mesh is not None else clbump.load_mesh(bs.scene.mesh_path)
        bs.triangles = m.n_faces
        out.append(bs)
    return out


def lights_around_view(scene, n: int) -> list[tuple]:
    """n directions toward the light: the scene's to_light turned about the view axis."""
    cam = scene.camera
    f = np.asarray(cam.target, float) - np.asarray(cam.eye, float)
    f /= np.linalg.norm(f)
    L = np.asarray(scene.light.to_light, float)
    L /= np.linalg.norm(L)
    along = f * (L @ f)
    perp = L - along
    side = np.cross(f, perp)
    return [tuple(float(x) for x in along + perp * math.cos(a) + side * math.sin(a))
            for a in (2 * math.pi * i / n for i in range(n))]


# -- machine and code ------------------------------------------------------------------

def _version(dist: str):
    from importlib import metadata
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _git(*args, cwd):
    try:
        return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=20).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def code_info() -> dict:
    pkg = os.path.dirname(os.path.abspath(clbump.__file__))
    root = _git("rev-parse", "--show-toplevel", cwd=pkg)
    info = {"clbump": pkg, "kernels": str(clbump.resources.data_dir("kernels"))}
    if root:
        info["commit"] = _git("rev-parse", "--short", "HEAD", cwd=root)
        info["uncommitted"] = [line.strip() for line in _git("status", "--porcelain", "--", "clbump", "kernels",
                                                             cwd=root).splitlines() if line.strip()]
        if info["uncommitted"]:
            import hashlib

            diff = _git("diff", "HEAD", "--", "clbump", "kernels", cwd=root)
            info["uncommitted_diff"] = diff
            info["uncommitted_diff_sha256"] = hashlib.sha256(diff.encode()).hexdigest()[:16]
    return info


def cpu_model(cpuinfo: str) -> str | None:
    """The first processor's model name, with its family and model numbers (a virtual machine's
    "AMD EPYC" was Zen 3, family 25, on some days and Zen 5, family 26, on others), from the
    text of /proc/cpuinfo; None if it names none."""
    name = cpuinfo_field(cpuinfo, "model name")
    if name is None:
        return None
    numbers = [f"{k} {v}" for k in ("cpu family", "model") if (v := cpuinfo_field(cpuinfo, k)) is not None]
    return f"{name} ({', '.join(numbers)})" if numbers else name


def machine_info() -> dict:
    try:
        with open("/proc/cpuinfo") as f:
            model = cpu_model(f.read())
    except OSError:
        model = None
    model = model or platform.processor() or "unknown"
    import pyopencl
    import skimage

    rt = clbump.runtime.get_runtime()
    return {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "cores": os.cpu_count(), "cpu": model, "platform": platform.platform(),
        "opencl": rt.describe(), "pocl": _version("pocl-binary-distribution"),
        "pocl_workers": ("pinned one per core (clbump asked: runtime.pocl_worker_affinity)" if rt.pocl_affinity_asked
                         else f"as PoCL starts them (POCL_AFFINITY={os.environ.get('POCL_AFFINITY', 'unset')}; "
                              "clbump did not ask for pinning)"),
        "python": platform.python_version(), "numpy": np.__version__, "pyopencl": pyopencl.VERSION_TEXT,
        "scikit-image": skimage.__version__, "loadavg_start": list(os.getloadavg()),
    }


# glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
PINNED_MMAP_THRESHOLD = 32 << 20  # glibc's largest dynamic threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX)
PINNED_TRIM_THRESHOLD = 2 * PINNED_MMAP_THRESHOLD  # as glibc's dynamic rule sets it beside that threshold


def pin_malloc() -> str:
    """Fix glibc malloc's thresholds for this process (--pin-malloc): blocks under 32 MB come
    from its heap, which it trims only past 64 MB free.

    By default glibc moves its mmap threshold up to the largest block freed so far, and trims
    its heap past twice that: how many of numpy's temporaries come as fresh pages (zeroed by the
    OS, then given back) depends on what the process allocated before. The numpy baseline's
    frames of the torus at 256 took 16.4-20.2 ms in 9 processes with glibc's defaults, 12.6-13.4
    ms in 6 with these thresholds; the small meshes' at 512 64.9-137.0 against 44.2-91.0
    (bench/RESULTS.md, twenty-sixth session). Returns what it did, for the run's record."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return "not pinned (no glibc mallopt here)"
    if not (mallopt(M_MMAP_THRESHOLD, PINNED_MMAP_THRESHOLD) and mallopt(M_TRIM_THRESHOLD, PINNED_TRIM_THRESHOLD)):
        return "not pinned (mallopt refused)"
    return f"pinned: mmap threshold {PINNED_MMAP_THRESHOLD >> 20} MB, trim threshold {PINNED_TRIM_THRESHOLD >> 20} MB"


def malloc_state(pinned: str | None) -> str:
    """The allocator settings the run's frames had, for its record."""
    tunables = os.environ.get("GLIBC_TUNABLES")
    return pinned or (f"GLIBC_TUNABLES={tunables}" if tunables else
                      "glibc's defaults (dynamic mmap and trim thresholds: see pin_malloc)")


# -- measuring ---------------------------------------------------------------------------

def _stats(ms) -> dict:
    """Median, min, max, quartiles of per-frame times."""
    a = np.asarray(ms, dtype=float)
    q1, med, q3 = np.percentile(a, [25, 50, 75])
    return {"median_ms": float(med), "min_ms": float(a.min()), "max_ms": float(a.max()),
            "q1_ms": float(q1), "q3_ms": float(q3), "frames": len(a), "ms": [float(x) for x in a]}


class GLWorker:
    """The GL peer in a spawned process (see gl_peer.py); ``reason`` says why it is off."""

    def __init__(self):
        self.pool, self.info = None, {}
        self.reason = None
        try:
            import concurrent.futures
            import multiprocessing

            self.pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
            import gl_peer

            self.reason, self.info = self.pool.submit(gl_peer.probe).result(timeout=120)
        except Exception as exc:
            self.reason = f"the GL worker process failed: {type(exc).__name__}: {exc}"
        if self.reason:
            self.close()

    def frame(self, scene):
        """(ms, (H, W) uint8) of one frame, timed in the worker."""
        import gl_peer

        return self.pool.submit(gl_peer.frame, scene).result(timeout=600)

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)
            self.pool = None


@dataclass
class Config:
    scenes: list
    resolutions: list
    frames: int
    error_frames: int
    numpy_resolutions: list
    numpy_scenes: list
    numpy_frames: int
    gl_resolutions: list
    gl_frames: int
    full_frames: bool = False
    # before each timed frame, untimed frames of its row and light for at least this long
    # (at least one): the machine's state after other work (see ``run``)
    warm_ms: float = 5.0
    # up to this size numpy times every frame, not numpy_frames of them: its frames there
    # are tens of milliseconds, and five of them gave medians 1.5x apart from run to run
    # (at 256, the sphere's blinn 16.5 ms in one run, 10.8 ms in another)
    numpy_every_frame_to: int = 512
    extra: dict = field(default_factory=dict)


FULL = Config(scenes=["cylinder", "sphere", "plane", "torus", "torus-1M"], resolutions=[256, 512, 1024, 2048],
              frames=21, error_frames=5, numpy_resolutions=[256, 512, 1024, 2048], numpy_scenes=["cylinder", "sphere",
              "plane", "torus", "torus-1M"], numpy_frames=5, gl_resolutions=[256, 512, 1024, 2048], gl_frames=11)
QUICK = Config(scenes=["cylinder", "sphere"], resolutions=[256], frames=3, error_frames=3,
               numpy_resolutions=[128], numpy_scenes=["cylinder", "sphere"], numpy_frames=3,
               gl_resolutions=[128], gl_frames=3, numpy_every_frame_to=0)


class Series:
    """The frames of one row (renderer, method) at one scene and size, gathered as the run goes."""

    def __init__(self, common: dict, renderer: str):
        self.row = dict(common, renderer=renderer)
        self.ms, self.reports, self.cmp_blinn, self.cmp_same = [], [], [], []
        self.failed = False

    def fail(self, exc):
        self.failed = True
        self.row["error"] = f"{type(exc).__name__}: {exc}"

    def finish(self) -> dict:
        row = self.row
        if self.failed:
            return row
        row.update(_stats(self.ms))
        if self.reports:
            reps = self.reports
            stages = list(dict.fromkeys(k for r in reps for k in r.stage_ms if k not in ("load", "build")))
            row["stage_ms"] = {k: float(np.median([r.stage_ms.get(k, 0.0) for r in reps])) for k in stages}
            row["device_ms"] = float(np.median([r.frame_ms for r in reps]))
            row["load_ms"] = float(np.median([r.stage_ms.get("load", 0.0) for r in reps]))
            builds = sum(r.stage_ms.get("build", 0.0) for r in reps)
            if builds:
                row["build_ms_in_timed_frames"] = builds
            row["passes"] = reps[-1].passes
            row["drawn"] = reps[-1].drawn
        c = self.cmp_blinn
        if c:
            row.update({"ssim": float(np.mean([x["ssim"] for x in c])), "ssim_min": float(min(x["ssim"] for x in c)),
                        "mean_abs": float(np.mean([x["mean_abs"] for x in c])),
                        "max_abs": float(max(x["max_abs"] for x in c)), "error_frames": len(c)})
        if self.cmp_same:  # agreement with clbump's image of the same method and light
            row["ssim_vs_clbump"] = self.cmp_same[0]["ssim"]  # SSIM of the first such frame (it costs ~1 s at 2048)
            row["max_abs_vs_clbump"] = float(max(x["max_abs"] for x in self.cmp_same))
        return row


def _compare(a, b, ssim=True) -> dict:
    if ssim:
        return compare_images(a, b)
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    return {"mean_abs": float(d.mean()), "max_abs": float(d.max())}


def _rotated(items: list, i: int) -> list:
    k = i % len(items) if items else 0
    return items[k:] + items[:k]


def run(cfg: Config, gl: GLWorker | None, progress) -> tuple[list, list]:
    """Every scene and size; within one, the rows' frames are interleaved.

    Frame i of every method (and of each baseline measured at this setting) is rendered
    before frame i + 1 of any, so a change in the machine's load (it may be shared)
    reaches all rows alike and the side-by-side ratios stay fair. Within frame i the
    clbump rows come first, then the baselines, each group in an order that rotates from
    frame to frame.

    Each timed frame comes right after untimed frames of its own row (the same light),
    so that it finds the machine as the frames of an animation of that row would, not as
    the rows before it left it: a clbump frame of 1-10 ms right after a numpy frame
    (9 ms to 1.5 s of other work through the same caches) ran 10-20 % slower, and
    emboss, with five rows sharing its height map, ran faster than with one, normalmap
    slower. One untimed frame is enough for the caches, but not for the cores: after 20 ms
    in which a core idled (numpy work on the calling thread, or a sleep), a frame of the
    torus at 256 x 256 took 2.4-2.6x its steady time, the next 1.4-1.5x, the third
    1.10-1.16x, and from the fourth on within 7 % (the sphere at 512: 1.5x, 1.16x, 1.07x).
    So the untimed frames go on for ``cfg.warm_ms`` (5 ms), at least one: one frame of a
    baseline or of clbump at 1024 and up, several at 256 and 512 (RESULTS.md, optimisation log).
    Errors are computed right after the frames they compare.
    """
    rows, notes = [], []
    gl_on = gl is not None and gl.pool is not None
    scenes = make_scenes(cfg.scenes)
    for k, bs in enumerate(scenes):
        # one per scene: frames reuse its device buffers, and (unless --full-frames) the
        # visibility buffer, since only the light moves between frames
        renderer = clbump.Renderer(reuse_visibility=not cfg.full_frames)
        np_cache = {}                 # the scene's numpy renderer, made on first use
        sizes = sorted(set(cfg.resolutions) | (set(cfg.numpy_resolutions) if bs.name in cfg.numpy_scenes else set())
                       | (set(cfg.gl_resolutions) if "gl" in bs.peers and gl_on else set()))
        for res in sizes:
            base = bs.scene.with_(width=res, height=res)
            lights = lights_around_view(base, cfg.frames)
            sub = sorted(set(np.linspace(0, cfg.frames - 1, cfg.error_frames).round().astype(int).tolist()))
            np_idx = set(range(cfg.frames)) if res <= cfg.numpy_every_frame_to else set(sub[: cfg.numpy_frames])
            jobs = []  # (series, kind, scene)
            for method, shift in METHODS:
                scene = base.with_(method=method, shift=shift if shift is not None else base.shift)
                common = {"scene": bs.name, "triangles": bs.triangles, "resolution": res, "method": method,
                          "shift": shift, "label": label(method, shift)}
                if res not in cfg.resolutions:
                    common["side_by_side_only"] = True
                jobs.append((Series(common, "clbump"), "clbump", scene))
                if (method in numpy_baseline.METHODS and "numpy" in bs.peers and bs.name in cfg.numpy_scenes
                        and res in cfg.numpy_resolutions):
                    jobs.append((Series(common, "numpy"), "numpy", scene))
                if method == "emboss" and "gl" in bs.peers and gl_on and res in cfg.gl_resolutions:
                    jobs.append((Series(common, "gl"), "gl", scene))

            def render(kind, scene, series):
                """One frame: (wall ms, image, report or None)."""
                if kind == "clbump":
                    t0 = time.perf_counter()
                    img, rep = renderer.render(scene, mesh=bs.mesh)
                    return (time.perf_counter() - t0) * 1e3, img, rep
                if kind == "numpy":
                    nr = np_cache.get("r")
                    if nr is None:
                        mesh = bs.mesh if bs.mesh is not None else clbump.load_mesh(scene.mesh_path)
                        if scene.transform is not None and bs.mesh is None:
                            mesh = mesh.transformed(np.array(scene.transform))
                        nr = np_cache["r"] = numpy_baseline.NumpyRenderer(
                            mesh, clbump.load_height_map(scene.bump.path), scene.bump.scale, scene.bump.wrap,
                            reuse_visibility=not cfg.full_frames)
                    t0 = time.perf_counter()
                    img = nr.render(scene)
                    return (time.perf_counter() - t0) * 1e3, img, None
                ms, img8 = gl.frame(scene)  # timed in the worker: shiftcoords, passes, readback
                return ms, img8.astype(np.float32) / 255, None

            def wanted(kind, i):
                return kind == "clbump" or (kind == "numpy" and i in np_idx) or (kind == "gl" and i < cfg.gl_frames)

            progress.set_description(f"{bs.name} {res} warm-up")
            for series, kind, scene in jobs:  # warm-up: builds, buffers, per-mesh data
                try:
                    render(kind, scene.with_(to_light=lights[0]), series)
                except Exception as exc:  # record and go on: one broken kernel must not lose the run
                    series.fail(exc)
            progress.update(1)
            ours = [j for j in jobs if j[1] == "clbump"]
            peers = [j for j in jobs if j[1] != "clbump"]
            for i, L in enumerate(lights):
                progress.set_description(f"{bs.name} {res} frame {i + 1}/{len(lights)}")
                images = {}
                for series, kind, scene in _rotated(ours, i) + _rotated(peers, i):
                    if series.failed or not wanted(kind, i):
                        continue
                    try:
                        warm_until = time.perf_counter() + cfg.warm_ms / 1e3
                        while True:  # untimed, at least one: this row's caches and the cores (below)
                            render(kind, scene.with_(to_light=L), series)
                            if time.perf_counter() >= warm_until:
                                break
                        ms, img, rep = render(kind, scene.with_(to_light=L), series)
                    except Exception as exc:
                        series.fail(exc)
                        continue
                    series.ms.append(ms)
                    if rep is not None:
                        series.reports.append(rep)
                    if i in sub:
                        images[kind, series.row["label"]] = img
                if i in sub:
                    ref = images.get(("clbump", "blinn"))
                    for series, kind, _ in jobs:
                        img = images.get((kind, series.row["label"]))
                        if img is None:
                            continue
                        if ref is not None:
                            series.cmp_blinn.append(_compare(img, ref))
                        same = images.get(("clbump", series.row["label"]))
                        if kind != "clbump" and same is not None:
                            series.cmp_same.append(_compare(img, same, ssim=not series.cmp_same))
                    if ref is None:
                        for series, _, _ in jobs:
                            if not series.failed:
                                series.fail(RuntimeError("no blinn reference (clbump blinn failed)"))
                del images
                progress.update(1)
            finished = [series.finish() for series, _, _ in jobs]
            by_label = {r["label"]: r for r in finished if r["renderer"] == "clbump"}
            for r in finished:
                c = by_label.get(r["label"])
                if r["renderer"] != "clbump" and "median_ms" in r and c is not None and "median_ms" in c:
                    r["ratio"] = r["median_ms"] / c["median_ms"]
            rows += finished
        if gl_on and "gl" in bs.peers and not any("gl" in later.peers for later in scenes[k + 1:]):
            # The GL peer's process has no more frames to render: shut down, it holds no memory or
            # threads through the later scenes. (The torus's frames at 256 had taken 0.47-0.49 ms in
            # sweeps with it and 0.35-0.36 in one without, but shut down here they still took
            # 0.45-0.53: bench/RESULTS.md, twenty-fourth and twenty-fifth sessions.)
            gl.close()
            gl_on = False
    return rows, notes


# -- output ------------------------------------------------------------------------------

def _f(x, fmt):
    return "" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def markdown_tables(rows) -> str:
    ratio = {}
    for r in rows:
        if r["renderer"] != "clbump" and "ratio" in r:
            ratio[r["scene"], r["resolution"], r["label"], r["renderer"]] = r["ratio"]
    lines = ["| scene | res | method | median ms | spread (min-max) | SSIM | mean abs | max abs | numpy x | GL x |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        if r["renderer"] != "clbump":
            continue
        if "error" in r:
            lines.append(f"| {r['scene']} | {r['resolution']} | {r['label']} | failed: {r['error']} |  |  |  |  |  |  |")
            continue
        key = (r["scene"], r["resolution"], r["label"])
        lines.append(
            f"| {r['scene']} | {r['resolution']} | {r['label']} | {_f(r['median_ms'], '.2f')} | "
            f"{_f(r['min_ms'], '.2f')}-{_f(r['max_ms'], '.2f')} | {_f(r.get('ssim'), '.4f')} | "
            f"{_f(r.get('mean_abs'), '.4f')} | {_f(r.get('max_abs'), '.3f')} | "
            f"{_f(ratio.get(key + ('numpy',)), '.1f')} | {_f(ratio.get(key + ('gl',)), '.2f')} |")
    base = [r for r in rows if r["renderer"] != "clbump"]
    if base:
        lines += ["", "Baselines (x clbump = baseline median / clbump median, measured side by side):", "",
                  "| scene | res | method | baseline | median ms | spread (min-max) | x clbump | SSIM vs blinn "
                  "| mean abs vs blinn | SSIM vs clbump (same method) |",
                  "|---|---:|---|---|---:|---:|---:|---:|---:|---:|"]
        for r in base:
            if "error" in r:
                lines.append(f"| {r['scene']} | {r['resolution']} | {r['label']} | {r['renderer']} | failed: "
                             f"{r['error']} |  |  |  |  |  |")
                continue
            lines.append(
                f"| {r['scene']} | {r['resolution']} | {r['label']} | {r['renderer']} | {_f(r['median_ms'], '.2f')} | "
                f"{_f(r['min_ms'], '.2f')}-{_f(r['max_ms'], '.2f')} | {_f(r.get('ratio'), '.2f')} | "
                f"{_f(r.get('ssim'), '.4f')} | {_f(r.get('mean_abs'), '.4f')} | {_f(r.get('ssim_vs_clbump'), '.4f')} |")
    return "\n".join(lines)


PAIRS = [("normalmap", "blinn"), ("normalmap", "emboss 1"), ("blinn", "emboss 1")]


def paired_ratios(rows) -> list[dict]:
    """Per scene and size, the median over frames of one method's frame time over
    another's in the same frame (``PAIRS``; emboss at the seed's shift 1).

    The rows' frames are interleaved, so frame i of both ran within milliseconds of
    each other: a burst of load on the machine slows both, and the ratio of the pair
    keeps what the ratio of the two rows' medians can lose when it catches more of one
    row's frames than of the other's."""
    by = {}
    for r in rows:
        if r["renderer"] == "clbump" and "ms" in r:
            by.setdefault((r["scene"], r["resolution"]), {})[r["label"]] = np.asarray(r["ms"])
    out = []
    for (scene, res), ms in by.items():
        entry = {"scene": scene, "resolution": res}
        for a, b in PAIRS:
            if a in ms and b in ms and len(ms[a]) == len(ms[b]):
                entry[f"{a} / {b}"] = float(np.median(ms[a] / ms[b]))
        out.append(entry)
    return out


def paired_table(paired) -> str:
    names = [f"{a} / {b}" for a, b in PAIRS]
    lines = ["| scene | res | " + " | ".join(names) + " |", "|---|---:|" + "---:|" * len(names)]
    for e in paired:
        lines.append(f"| {e['scene']} | {e['resolution']} | " + " | ".join(_f(e.get(n), ".3f") for n in names) + " |")
    return "\n".join(lines)


def stage_table(rows, resolution) -> str:
    """Median device time per stage (ms) of the clbump rows at one resolution."""
    sel = [r for r in rows if r["renderer"] == "clbump" and r["resolution"] == resolution and "stage_ms" in r]
    if not sel:
        return ""
    stages = []
    for r in sel:
        stages += [k for k in r["stage_ms"] if k not in stages]
    lines = ["| scene | method | wall ms | device ms | " + " | ".join(stages) + " |",
             "|---|---|---:|---:|" + "---:|" * len(stages)]
    for r in sel:
        lines.append(f"| {r['scene']} | {r['label']} | {r['median_ms']:.2f} | {r['device_ms']:.2f} | "
                     + " | ".join(_f(r["stage_ms"].get(k), ".2f") for k in stages) + " |")
    return "\n".join(lines)


def write_csv(rows, path):
    stages = []
    for r in rows:
        stages += [k for k in r.get("stage_ms", {}) if k not in stages]
    cols = ["scene", "triangles", "resolution", "renderer", "method", "shift", "label", "frames", "median_ms",
            "min_ms", "max_ms", "q1_ms", "q3_ms", "device_ms", "load_ms", "ssim", "ssim_min", "mean_abs", "max_abs",
            "error_frames", "ratio", "ssim_vs_clbump", "max_abs_vs_clbump", "side_by_side_only", "error"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols + [f"stage_{s}_ms" for s in stages])
        for r in rows:
            w.writerow([r.get(c, "") for c in cols] + [r.get("stage_ms", {}).get(s, "") for s in stages])


METHOD_MARKERS = {"blinn": "o", "emboss 0.25": "v", "emboss 0.5": "<", "emboss 1": "s", "emboss 2": ">",
                  "emboss 4": "^", "normalmap": "D"}
SHORT = {"blinn": "b", "emboss 0.25": "e.25", "emboss 0.5": "e.5", "emboss 1": "e1", "emboss 2": "e2",
         "emboss 4": "e4", "normalmap": "nm"}


def plot(rows, path, title=""):
    """Time against error, one panel per resolution and metric.

    x: median ms per frame (log); y: 1 - SSIM or mean |error| against blinn. One marker
    per method and setting; per scene one line, through its emboss shift sweep
    (0.25 -> 4), with blinn and normalmap as markers of the same colour. The baselines
    are drawn hollow: numpy (first scene only: its errors equal clbump's) and the GL peer.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ok = [r for r in rows if "error" not in r and "ssim" in r and not r.get("side_by_side_only")]
    sizes = sorted({r["resolution"] for r in ok if r["renderer"] == "clbump"})
    if not sizes:
        return
    scenes = list(dict.fromkeys(r["scene"] for r in ok))
    colours = dict(zip(scenes, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    fig, axes = plt.subplots(2, len(sizes), figsize=(4.3 * len(sizes), 8.2), squeeze=False)
    for col, res in enumerate(sizes):
        for rowi, metric in enumerate(("1-ssim", "mean_abs")):
            ax = axes[rowi][col]
            for sc in scenes:
                for rend, style in (("clbump", "-"), ("numpy", ":"), ("gl", "--")):
                    if rend == "numpy" and sc != scenes[0]:
                        continue
                    pts = [r for r in ok if r["scene"] == sc and r["resolution"] == res and r["renderer"] == rend]
                    if not pts:
                        continue
                    colour = colours[sc] if rend == "clbump" else ("0.45" if rend == "numpy" else "black")

                    def y_of(r):
                        return 1 - r["ssim"] if metric == "1-ssim" else r["mean_abs"]

                    sweep = sorted((r for r in pts if r["method"] == "emboss"), key=lambda r: r["shift"])
                    ax.plot([r["median_ms"] for r in sweep], [y_of(r) for r in sweep], style, color=colour, lw=1.2)
                    for r in pts:
                        ax.plot(r["median_ms"], y_of(r), METHOD_MARKERS.get(r["label"], "x"), color=colour, ms=6,
                                mfc=colour if rend == "clbump" else "none")
                        if sc == scenes[0] and rend == "clbump":
                            ax.annotate(SHORT.get(r["label"], r["label"]), (r["median_ms"], y_of(r)),
                                        textcoords="offset points", xytext=(4, 3), fontsize=7)
            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            lo, hi = ax.get_xlim()
            ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}") if hi / lo < 12 else NullFormatter())
            ax.tick_params(axis="x", which="minor", labelsize=7)
            ax.grid(True, which="both", alpha=0.3)
            if rowi == 0:
                ax.set_title(f"{res} x {res}")
            else:
                ax.set_xlabel("median ms per frame (log scale)")
            if col == 0:
                ax.set_ylabel("1 - SSIM against blinn" if metric == "1-ssim" else "mean |error| against blinn")
    handles = [Line2D([], [], color=colours[s], lw=1.5, label=f"clbump, {s}") for s in scenes]
    if any(r["renderer"] == "numpy" for r in ok):
        handles.append(Line2D([], [], color="0.45", ls=":", marker="o", mfc="none", label=f"numpy baseline, {scenes[0]}"))
    if any(r["renderer"] == "gl" for r in ok):
        handles.append(Line2D([], [], color="black", ls="--", marker="s", mfc="none",
                              label="GL peer (OSMesa, accumulation buffer), cylinder"))
    handles += [Line2D([], [], marker=m, ls="none", color="0.2", label=f"{lab} ({SHORT[lab]})")
                for lab, m in METHOD_MARKERS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=max(2, min(6, int(4.3 * len(sizes) / 2.7))), fontsize=8,
               frameon=False)
    import textwrap

    note = "lines: emboss shift sweep 0.25 -> 4 texels; blinn (b) and normalmap (nm) are single points"
    width = int(4.3 * len(sizes) * 13)
    fig.suptitle("\n".join(textwrap.wrap(title, width) + textwrap.wrap(note, width)), fontsize=9)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=75)
    plt.close(fig)


class _Progress:
    """tqdm when installed, else a line per step on stderr."""

    def __init__(self, total):
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, file=sys.stderr, unit="step", dynamic_ncols=True)
        except ImportError:
            self.bar, self.n, self.total = None, 0, total

    def set_description(self, text):
        if self.bar is not None:
            self.bar.set_description(text)
        else:
            self.text = text

    def update(self, n):
        if self.bar is not None:
            self.bar.update(n)
        else:
            self.n += n
            print(f"[{self.n}/{self.total}] {getattr(self, 'text', '')}", file=sys.stderr, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def count_steps(cfg: Config, gl_on: bool) -> int:
    """Progress steps: per scene and size, a warm-up and the frames."""
    n = 0
    for sc in cfg.scenes:
        sizes = set(cfg.resolutions) | (set(cfg.numpy_resolutions) if sc in cfg.numpy_scenes else set())
        if gl_on and sc == "cylinder":
            sizes |= set(cfg.gl_resolutions)
        n += len(sizes) * (cfg.frames + 1)
    return n


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="smoke run (seconds; CI): 2 scenes, 256, 3 frames, "
                                                        "baselines at 128")
    p.add_argument("--out", default=os.path.join(HERE, "out"), help="folder for results.json/.csv and the plot "
                                                                     "(default bench/out/)")
    p.add_argument("--scenes", help="comma-separated subset of cylinder,sphere,plane,torus,torus-1M")
    p.add_argument("--sizes", help="comma-separated resolutions (square), e.g. 256,512")
    p.add_argument("--frames", type=int, help="timed frames per row (after one warm-up frame)")
    p.add_argument("--no-numpy", action="store_true", help="skip the numpy baseline")
    p.add_argument("--no-gl", action="store_true", help="skip the OpenGL/OSMesa peer")
    p.add_argument("--full-frames", action="store_true",
                   help="rasterize every frame (as if the camera moved too); by default a frame whose camera is "
                        "the last one's shades the visibility buffer it has, as an animation of the light can")
    p.add_argument("--pin-malloc", action="store_true",
                   help="fix glibc malloc's mmap and trim thresholds for the run (see pin_malloc), so that the "
                        "numpy baseline's temporaries do not come as fresh pages in some processes and not others")
    p.add_argument("--warm-ms", type=float, help="untimed frames of a row before each timed frame, for at least "
                                                  "this long (default %g ms)" % Config.warm_ms)
    return p.parse_args(argv)


def config_from(args) -> Config:
    """The run's Config: the full sweep's (or --quick's), narrowed and changed by the options."""
    cfg = Config(**{k: (list(v) if isinstance(v, list) else v) for k, v in vars(QUICK if args.quick else FULL).items()})
    if args.scenes:
        cfg.scenes = args.scenes.split(",")
        cfg.numpy_scenes = [s for s in cfg.numpy_scenes if s in cfg.scenes]
    if args.sizes:
        cfg.resolutions = [int(s) for s in args.sizes.split(",")]
        cfg.numpy_resolutions = [s for s in cfg.numpy_resolutions if s in cfg.resolutions] or cfg.numpy_resolutions
        cfg.gl_resolutions = [s for s in cfg.gl_resolutions if s in cfg.resolutions] or cfg.gl_resolutions
    if args.frames:
        cfg.frames = args.frames
        cfg.error_frames = min(cfg.error_frames, args.frames)
        cfg.numpy_frames = min(cfg.numpy_frames, args.frames)
        cfg.gl_frames = args.frames
    if args.no_numpy:
        cfg.numpy_scenes = []
    cfg.full_frames = args.full_frames
    if args.warm_ms is not None:
        cfg.warm_ms = args.warm_ms
    return cfg


def main(argv=None) -> int:
    args = parse_args(argv)
    cfg = config_from(args)
    os.makedirs(args.out, exist_ok=True)

    t_start = time.perf_counter()
    pinned = pin_malloc() if args.pin_malloc else None
    machine = machine_info()
    machine["malloc"] = malloc_state(pinned)
    code = code_info()
    skipped = []
    gl = None
    if args.no_gl:
        skipped.append("GL peer: skipped (--no-gl)")
    else:
        gl = GLWorker()
        if gl.reason:
            skipped.append(f"GL peer: skipped: {gl.reason}")
        else:
            machine["gl"] = gl.info
    every = [r for r in cfg.numpy_resolutions if r <= cfg.numpy_every_frame_to]
    numpy_note = (f"numpy baseline: blinn and emboss only, at {', '.join(map(str, cfg.numpy_resolutions))} on "
                  f"{', '.join(cfg.numpy_scenes) or 'no scene'}, "
                  + (f"every frame at {', '.join(map(str, every))} and " if every else "")
                  + f"{cfg.numpy_frames} frames each" + (" above" if every else "")
                  + ("" if args.quick else " (a subset of the lights: it is slower than clbump)"))
    gl_note = (f"GL peer: emboss on the cylinder at {', '.join(map(str, cfg.gl_resolutions))}, {cfg.gl_frames} frames "
               "each" if gl is not None and gl.pool is not None else None)

    print("# clbump benchmark: speed against error\n")
    print(f"- date: {machine['date']}")
    print(f"- frames: {'full (setup, binning and rasterization every frame)' if cfg.full_frames else 'light only (the visibility buffer of the unchanged camera is reused)'}")
    print(f"- machine: {machine['cores']} cores, {machine['cpu']} ({machine['platform']})")
    print(f"- OpenCL: {machine['opencl']} (pocl-binary-distribution {machine['pocl']}); PoCL's worker threads: "
          f"{machine['pocl_workers']}")
    print(f"- Python {machine['python']}, numpy {machine['numpy']}, pyopencl {machine['pyopencl']}, "
          f"scikit-image {machine['scikit-image']}")
    if "gl" in machine:
        g = machine["gl"]
        print(f"- GL peer: {g['renderer']}, OpenGL {g['version']}, accumulation buffer {g['accum_bits']} bits, "
              f"PyOpenGL {g['pyopengl']}, llvmpipe threads: {g['lp_num_threads']}")
    commit = code.get("commit", "unknown (not a git checkout)")
    dirty = code.get("uncommitted")
    print(f"- clbump: {code['clbump']}, commit {commit}"
          + (f", uncommitted changes (diff sha256 {code['uncommitted_diff_sha256']}, saved as uncommitted.diff): "
             f"{'; '.join(dirty)}" if dirty else (", no uncommitted changes in clbump/ or "
                                                                          "kernels/" if dirty is not None else "")))
    print(f"- malloc: {machine['malloc']}")
    print(f"- load average at start: {' '.join(f'{x:.2f}' for x in machine['loadavg_start'])}")
    print(f"- command: {' '.join(['python', 'bench/run.py'] + list(argv if argv is not None else sys.argv[1:]))}")
    print(f"- frames: 1 warm-up + {cfg.frames} timed, light turning about the view axis, each timed frame right "
          f"after untimed ones of its row and light for {cfg.warm_ms:g} ms (at least one); errors against blinn "
          f"(same light) on {cfg.error_frames} of them, spread over the turn")
    print(f"- {numpy_note}")
    if gl_note:
        print(f"- {gl_note}")
    for s in skipped:
        print(f"- {s}")
    print()
    sys.stdout.flush()

    progress = _Progress(count_steps(cfg, gl is not None and gl.pool is not None))
    try:
        rows, notes = run(cfg, gl, progress)
    finally:
        progress.close()
        if gl is not None:
            gl.close()
    machine["loadavg_end"] = list(os.getloadavg())
    machine["seconds"] = time.perf_counter() - t_start
    code_end = code_info()
    if any(code_end.get(k) != code.get(k) for k in ("commit", "uncommitted", "uncommitted_diff_sha256")):
        notes.append(f"the clbump checkout changed during the run: commit {code.get('commit')} -> "
                     f"{code_end.get('commit')}, uncommitted {code.get('uncommitted')} -> {code_end.get('uncommitted')}")

    print(markdown_tables(rows))
    paired = paired_ratios(rows)
    if paired:
        print("\nMethods frame by frame (median over frames of the ratio of two rows' times in the same frame):\n")
        print(paired_table(paired))
    main_sizes = [s for s in cfg.resolutions]
    st = stage_table(rows, max(main_sizes))
    if st:
        print(f"\nMedian device time per stage at {max(main_sizes)} x {max(main_sizes)} (ms, from report.stage_ms):\n")
        print(st)
    failed = [r for r in rows if "error" in r]
    print(f"\n{len(rows)} rows, {len(failed)} failed, {machine['seconds']:.0f} s; load average at end: "
          f"{' '.join(f'{x:.2f}' for x in machine['loadavg_end'])}")
    for n in notes:
        print(f"NOTE: {n}")

    result = {"machine": machine, "code": code, "code_at_end": code_end,
              "command": ["bench/run.py"] + list(argv if argv is not None else sys.argv[1:]),
              "config": vars(cfg), "skipped": skipped, "notes": [numpy_note] + ([gl_note] if gl_note else []) + notes,
              "rows": rows, "paired": paired}
    diff = code.pop("uncommitted_diff", None)
    code_end.pop("uncommitted_diff", None)
    if diff:
        with open(os.path.join(args.out, "uncommitted.diff"), "w") as f:
            f.write(diff + "\n")
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(result, f, indent=1)
    write_csv(rows, os.path.join(args.out, "results.csv"))
    plot(rows, os.path.join(args.out, "time_vs_error.png"),
         title=f"clbump {commit}{' (+ uncommitted)' if dirty else ''}, {machine['cores']} cores {machine['cpu']}, "
               f"{machine['date'][:10]}")
    print(f"wrote {os.path.join(args.out, 'results.json')}, results.csv, time_vs_error.png")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
