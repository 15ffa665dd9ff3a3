"""A/B: one kernel tree against another, side by side in one process.

    python bench/ab.py --base HEAD --scenes torus-1M --sizes 1024 --full-frames
    python bench/ab.py --scenes cylinder --sizes 1024 --b-define TAP_GATHER=0

"A" builds the kernels of ``--base`` (a git revision, extracted with ``git archive``; default:
the working tree's own kernels), "B" the working tree's. ``--a-define`` / ``--b-define`` add
``-D`` build options to every kernel of one side (``NAME`` or ``NAME=VALUE``; ``NAME=0`` drops
a define that the pipeline would set); ``--a-lanes`` / ``--b-lanes`` force a side's shading build
(``Renderer(lanes=...)``: 1, 8 or gather). Both sides run the working tree's Python, so only kernel
and build-option changes are A/B'd that way. With ``--base-python``, A runs the whole package of
``--base`` instead, its Python and its kernels (``clbump/`` extracted and imported under another
name, with its own runtime): for a change in ``clbump/``, or a kernel change that comes with a
change of how ``clbump/`` launches it. Then the wall time of ``render`` counts most ("paired
wall"), and A takes none of the other options.

Each row (scene, size, method) renders frames with the two sides alternating, which goes first
alternating too, each timed frame right after ``--warm`` untimed frames of its own side and light
(so it finds the caches as an animation's frame would, not as the other side left them). Times are
device time from the profiling events: the frame (every stage, the readback included) and each
stage, and the wall time of the ``render`` call ("wall"). "paired" is the median over frames of
B's time / A's in the same frame, which cancels
the machine's slow and fast spells that two separate runs would see. Every timed frame's two images
are compared bit for bit, and a row whose images differ says at how many pixels.

Prints a markdown table and, with ``--csv``, writes the per-frame times.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

import clbump  # noqa: E402
from clbump.runtime import Runtime  # noqa: E402

import run as bench  # noqa: E402  (the benchmark's scenes and lights)


class DefinesRuntime(Runtime):
    """A Runtime whose every program gets ``defines`` on top of the pipeline's own
    (a value of 0 or False drops a define the pipeline sets)."""

    def __init__(self, kernel_dir=None, defines: dict | None = None):
        super().__init__(kernel_dir)
        self.extra = dict(defines or {})

    def program(self, name: str, defines: dict | None = None):
        merged = {**(defines or {}), **self.extra}
        return super().program(name, {k: v for k, v in merged.items() if v not in (0, "0", False)})


def parse_defines(items) -> dict:
    out = {}
    for item in items or []:
        name, _, value = item.partition("=")
        out[name] = True if not value else (int(value) if value.lstrip("-").isdigit() else value)
    return out


def extract(rev: str, dest: str, *folders) -> None:
    """``folders`` of git revision ``rev`` into ``dest``."""
    archive = subprocess.run(["git", "archive", rev, *folders], cwd=ROOT, capture_output=True)
    if archive.returncode:
        raise SystemExit(f"ab.py: git archive {rev} {' '.join(folders)}: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", dest], input=archive.stdout, check=True)


def extract_kernels(rev: str, dest: str) -> str:
    """``kernels/`` of git revision ``rev`` into ``dest``; returns the folder."""
    extract(rev, dest, "kernels")
    return os.path.join(dest, "kernels")


def base_renderer(rev: str, dest: str, reuse: bool):
    """A Renderer of revision ``rev``'s own package (its ``clbump/``, imported as
    ``clbump_base``, on a runtime of its own that builds that revision's kernels). The package's
    modules import each other relatively, so it runs under another name beside the tree's."""
    extract(rev, dest, "clbump", "kernels")
    os.rename(os.path.join(dest, "clbump"), os.path.join(dest, "clbump_base"))
    sys.path.insert(0, dest)
    render = importlib.import_module("clbump_base.render")
    runtime = importlib.import_module("clbump_base.runtime")
    return render.Renderer(runtime.Runtime(Path(dest) / "kernels"), reuse_visibility=reuse)


def device_ms(report) -> dict:
    """The frame's device time per stage (its profiling events), and their sum as "frame"."""
    return {"frame": report.frame_ms, **report.events.milliseconds()}


def run_row(sides, bs, size: int, method: str, frames: int, warm: int):
    """Alternate the sides' frames for one row (full frames or light-only as the sides'
    renderers were made); returns per-side lists of stage dicts and the differing-pixel count
    of each frame."""
    scene = dataclasses.replace(bs.scene, method=method,
                                camera=dataclasses.replace(bs.scene.camera, width=size, height=size))
    lights = bench.lights_around_view(scene, frames)
    times = {name: [] for name, _ in sides}
    differing = []
    for _, r in sides:  # first frames: kernel builds, buffers
        for _ in range(2):
            r.render(scene, mesh=bs.mesh)
    for i, light in enumerate(lights):
        s = dataclasses.replace(scene, light=dataclasses.replace(scene.light, to_light=light))
        images = {}
        for name, r in (sides if i % 2 == 0 else sides[::-1]):
            for _ in range(warm):
                r.render(s, mesh=bs.mesh)
            t0 = time.perf_counter()
            images[name], report = r.render(s, mesh=bs.mesh)
            wall = (time.perf_counter() - t0) * 1e3
            times[name].append({**device_ms(report), "wall": wall})
        a, b = (images[name] for name, _ in sides)
        differing.append(int(np.count_nonzero(a.view(np.uint32) != b.view(np.uint32))))
    return times, differing


def summarize(times, differing) -> dict:
    ta, tb = times.values()
    row = {"A ms": statistics.median(t["frame"] for t in ta), "B ms": statistics.median(t["frame"] for t in tb)}
    for stage in ta[0]:
        if stage in tb[0]:
            row[stage] = statistics.median(b[stage] / a[stage] if a[stage] > 0 else 1.0 for a, b in zip(ta, tb))
    row["frames differing"] = sum(1 for d in differing if d)
    row["max pixels differing"] = max(differing)
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", help="git revision whose kernels A builds (default: the working tree's)")
    p.add_argument("--base-python", action="store_true",
                   help="A runs the whole package of --base, not only its kernels")
    p.add_argument("--a-define", action="append", help="-D option for A's kernels (NAME or NAME=VALUE)")
    p.add_argument("--b-define", action="append", help="-D option for B's kernels")
    p.add_argument("--a-lanes", choices=("1", "8", "gather"), help="A's shading build (default: chosen per frame)")
    p.add_argument("--b-lanes", choices=("1", "8", "gather"), help="B's shading build")
    p.add_argument("--scenes", default="cylinder", help="comma-separated, of run.py's scenes")
    p.add_argument("--sizes", default="1024")
    p.add_argument("--methods", default="blinn,emboss,normalmap")
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--warm", type=int, default=1, help="untimed frames of a side before each timed one")
    p.add_argument("--full-frames", action="store_true", help="setup, binning and rasterization every frame")
    p.add_argument("--csv", help="write every frame's stage times here")
    args = p.parse_args(argv)
    if args.base_python and (args.base is None or args.a_define or args.a_lanes):
        p.error("--base-python needs --base, and A then takes no --a-define or --a-lanes")
    if args.base is None and not (args.a_define or args.b_define or args.a_lanes or args.b_lanes):
        p.error("nothing to compare: give --base, --a-define, --b-define, --a-lanes or --b-lanes")
    lanes = {side: None if v is None else (v if v == "gather" else int(v))
             for side, v in (("A", args.a_lanes), ("B", args.b_lanes))}

    with tempfile.TemporaryDirectory() as tmp:
        reuse = not args.full_frames
        if args.base_python:
            ra = base_renderer(args.base, tmp, reuse)
        else:
            kernels_a = extract_kernels(args.base, tmp) if args.base else None
            ra = clbump.Renderer(DefinesRuntime(kernels_a, parse_defines(args.a_define)), reuse_visibility=reuse,
                                 lanes=lanes["A"])
        rb = clbump.Renderer(DefinesRuntime(None, parse_defines(args.b_define)), reuse_visibility=reuse,
                             lanes=lanes["B"])
        sides = [("A", ra), ("B", rb)]
        a_is = f"the package of {args.base}" if args.base_python else f"kernels of {args.base or 'the working tree'}"
        print(f"A: {a_is} {args.a_define or ''} lanes {ra.lanes or 'chosen'}; "
              f"B: the working tree's {args.b_define or ''} lanes {rb.lanes or 'chosen'}; {rb.rt.describe()}")
        print(f"{'full' if args.full_frames else 'light-only'} frames, {args.frames} each, {args.warm} untimed before each")
        rows, per_frame = [], []
        for bs in bench.make_scenes(args.scenes.split(",")):
            for size in (int(s) for s in args.sizes.split(",")):
                for method in args.methods.split(","):
                    times, differing = run_row(sides, bs, size, method, args.frames, args.warm)
                    row = {"scene": bs.name, "size": size, "method": method, **summarize(times, differing)}
                    rows.append(row)
                    print("  " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                           for k, v in row.items()), flush=True)
                    for side, ts in times.items():
                        per_frame += [{"scene": bs.name, "size": size, "method": method, "side": side, "index": i, **t}
                                      for i, t in enumerate(ts)]
    stages = sorted({k for r in rows for k in r} - {"scene", "size", "method", "A ms", "B ms", "frame",
                                                    "frames differing", "max pixels differing"})
    head = ["scene", "size", "method", "A ms", "B ms", "paired B/A frame", *(f"paired {s}" for s in stages),
            "frames differing"]
    print("\n| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r in rows:
        cells = [r["scene"], r["size"], r["method"], f"{r['A ms']:.2f}", f"{r['B ms']:.2f}", f"{r['frame']:.3f}",
                 *(f"{r[s]:.3f}" if s in r else "" for s in stages),
                 f"{r['frames differing']} (max {r['max pixels differing']} px)" if r["frames differing"] else "0"]
        print("| " + " | ".join(str(c) for c in cells) + " |")
    if args.csv:
        keys = sorted({k for f in per_frame for k in f}, key=lambda k: (k not in ("scene", "size", "method", "side", "index"), k))
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(per_frame)
    return 1 if any(r["frames differing"] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
