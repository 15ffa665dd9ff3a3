"""bench/: the quick benchmark runs and writes sane numbers; the numpy baseline agrees with clbump."""

from __future__ import annotations

import csv
import importlib
import json
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest

import clbump
from clbump.compare import compare_images

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench")

pytestmark = pytest.mark.skipif(not os.path.isfile(os.path.join(BENCH, "run.py")),
                                reason=f"no benchmark sources at {BENCH} (not a source checkout)")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """`python bench/run.py --quick --out DIR` in a subprocess: (DIR, stdout, parsed JSON)."""
    pytest.importorskip("matplotlib")
    out = tmp_path_factory.mktemp("bench")
    proc = subprocess.run([sys.executable, os.path.join(BENCH, "run.py"), "--quick", "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout:\n{proc.stdout[-4000:]}\nstderr:\n{proc.stderr[-4000:]}"
    with open(out / "results.json") as f:
        return out, proc.stdout, json.load(f)


def test_quick_run_writes_json_csv_png(quick_run):
    out, stdout, result = quick_run
    for name in ("results.json", "results.csv", "time_vs_error.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    with open(out / "time_vs_error.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    with open(out / "results.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == len(result["rows"])
    assert "| scene | res | method | median ms |" in stdout
    for key in ("cores", "cpu", "opencl", "python", "numpy", "pyopencl", "date"):
        assert result["machine"].get(key), key


def test_quick_run_rows_are_finite(quick_run):
    _, _, result = quick_run
    rows = result["rows"]
    assert rows
    failed = [(r["scene"], r["resolution"], r["renderer"], r["label"], r["error"]) for r in rows if "error" in r]
    assert not failed, failed
    labels = {r["label"] for r in rows if r["renderer"] == "clbump"}
    assert labels == {"blinn", "emboss 0.25", "emboss 0.5", "emboss 1", "emboss 2", "emboss 4", "normalmap"}
    for r in rows:
        where = (r["scene"], r["resolution"], r["renderer"], r["label"])
        assert r["frames"] >= 3 and len(r["ms"]) == r["frames"], where
        for key in ("median_ms", "min_ms", "max_ms"):
            assert math.isfinite(r[key]) and r[key] > 0, (where, key, r[key])
        assert r["min_ms"] <= r["median_ms"] <= r["max_ms"], where
        assert 0 < r["ssim"] <= 1 + 1e-12, (where, r["ssim"])
        for key in ("mean_abs", "max_abs"):
            assert math.isfinite(r[key]) and 0 <= r[key] <= 1, (where, key, r[key])
        if r["renderer"] == "clbump":
            assert r["stage_ms"] and all(math.isfinite(v) and v >= 0 for v in r["stage_ms"].values()), where
            assert "load" not in r["stage_ms"] and "build" not in r["stage_ms"], where
            if r["method"] == "blinn":
                assert r["ssim"] == 1.0 and r["mean_abs"] == 0.0 and r["max_abs"] == 0.0, where
        else:
            assert math.isfinite(r["ratio"]) and r["ratio"] > 0, where


def test_quick_run_measures_the_numpy_baseline_side_by_side(quick_run):
    _, _, result = quick_run
    rows = result["rows"]
    numpy_rows = [r for r in rows if r["renderer"] == "numpy"]
    assert {r["label"] for r in numpy_rows} == {"blinn", "emboss 0.25", "emboss 0.5", "emboss 1", "emboss 2",
                                                "emboss 4"}
    clb = {(r["scene"], r["resolution"], r["label"]) for r in rows if r["renderer"] == "clbump"}
    for r in numpy_rows:
        assert (r["scene"], r["resolution"], r["label"]) in clb
        assert r["ssim_vs_clbump"] > 0.99, r
    gl = [r for r in rows if r["renderer"] == "gl"]
    if gl:
        assert all(r["scene"] == "cylinder" and r["method"] == "emboss" for r in gl)
    else:  # skipped: the run says why
        assert any(s.startswith("GL peer: skipped") for s in result["skipped"]), result["skipped"]


def test_quick_run_pairs_the_methods_frame_by_frame(quick_run):
    _, stdout, result = quick_run
    clb = {(r["scene"], r["resolution"], r["label"]): np.asarray(r["ms"]) for r in result["rows"]
           if r["renderer"] == "clbump"}
    paired = result["paired"]
    assert {(e["scene"], e["resolution"]) for e in paired} == {(s, res) for s, res, _ in clb}
    for e in paired:
        nm, bl = clb[e["scene"], e["resolution"], "normalmap"], clb[e["scene"], e["resolution"], "blinn"]
        assert e["normalmap / blinn"] == pytest.approx(float(np.median(nm / bl)), rel=1e-12)
        assert all(math.isfinite(e[k]) and e[k] > 0 for k in ("normalmap / emboss 1", "blinn / emboss 1"))
    assert "| scene | res | normalmap / blinn | normalmap / emboss 1 | blinn / emboss 1 |" in stdout


class QuietProgress:
    """The progress bar bench/run.py's ``run`` reports to, silent."""

    def set_description(self, text):
        pass

    def update(self, n):
        pass


def bench_module(name: str):
    """A module of bench/ (run, floors, numpy_baseline), imported from there."""
    sys.path.insert(0, BENCH)
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(BENCH)


@pytest.fixture(scope="module")
def bench_run():
    return bench_module("run")


def test_paired_ratios_keep_a_pair_through_a_burst(bench_run):
    # normalmap takes 2/3 of blinn's time; a burst of load triples frames 2-4 of
    # normalmap and frames 2-3 of blinn (it was over before blinn's frame 4): the rows'
    # medians say normalmap is 2x slower, the frame pairs keep 2/3
    nm = [2.0, 2.0, 6.0, 6.0, 6.0]
    bl = [3.0, 3.0, 9.0, 9.0, 3.0]
    rows = [{"scene": "s", "resolution": 64, "renderer": "clbump", "label": label, "ms": ms}
            for label, ms in (("normalmap", nm), ("blinn", bl), ("emboss 1", bl))]
    rows.append({"scene": "s", "resolution": 64, "renderer": "numpy", "label": "blinn", "ms": [50.0] * 5})
    (entry,) = bench_run.paired_ratios(rows)
    assert np.median(nm) / np.median(bl) == 2.0
    assert entry["normalmap / blinn"] == pytest.approx(2 / 3)
    assert entry["normalmap / emboss 1"] == pytest.approx(2 / 3) and entry["blinn / emboss 1"] == 1.0


def test_each_timed_frame_follows_an_untimed_frame_of_its_row(bench_run, monkeypatch):
    calls = []  # (renderer, method, shift, to_light) of every frame, in order
    for owner, name in ((clbump.Renderer, "clbump"), (bench_run.numpy_baseline.NumpyRenderer, "numpy")):
        def render(self, scene, *args, _real=owner.render, _name=name, **kwargs):
            calls.append((_name, scene.method, scene.shift, scene.light.to_light))
            return _real(self, scene, *args, **kwargs)

        monkeypatch.setattr(owner, "render", render)

    cfg = bench_run.Config(scenes=["plane"], resolutions=[32], frames=3, error_frames=2, numpy_resolutions=[32],
                           numpy_scenes=["plane"], numpy_frames=1, gl_resolutions=[], gl_frames=0, warm_ms=0.0,
                           numpy_every_frame_to=0)
    rows, _ = bench_run.run(cfg, None, QuietProgress())
    n_ours = len(bench_run.METHODS)
    n_numpy = sum(m in bench_run.numpy_baseline.METHODS for m, _ in bench_run.METHODS)  # blinn, emboss x 5
    assert all(r["frames"] == (3 if r["renderer"] == "clbump" else 1) for r in rows)
    frames = calls[n_ours + n_numpy:]  # after the warm-up frame of each row
    assert len(frames) == 2 * (3 * n_ours + n_numpy)
    pairs = list(zip(frames[0::2], frames[1::2]))  # (untimed, timed)
    assert all(a == b for a, b in pairs)
    # frame 0: clbump's rows, then numpy's; every later frame, clbump's alone
    assert [p[0][0] for p in pairs[:n_ours + n_numpy]] == ["clbump"] * n_ours + ["numpy"] * n_numpy
    groups = [pairs[:n_ours], pairs[n_ours + n_numpy:2 * n_ours + n_numpy], pairs[2 * n_ours + n_numpy:]]
    for i, group in enumerate(groups):  # every row once, one light, the first row rotating
        assert len({p[0][1:3] for p in group}) == n_ours and len({p[0][3] for p in group}) == 1
        (_, method, shift, _), _ = group[0]
        assert method == bench_run.METHODS[i][0] and bench_run.METHODS[i][1] in (None, shift)
    assert len({g[0][0][3] for g in groups}) == 3


def test_the_gl_peer_stops_after_its_last_scene(bench_run, monkeypatch):
    """The GL peer's process is shut down once no later scene has GL frames, before the next
    scene's first frame, and GL frames were taken before that."""
    events = []

    class FakeGL:
        pool = object()

        def frame(self, scene):
            events.append("gl frame")
            return 1.0, np.zeros((scene.camera.height, scene.camera.width), np.uint8)

        def close(self):
            events.append("gl closed")

    real = clbump.Renderer.render

    def render(self, scene, *args, **kwargs):
        events.append(f"clbump {os.path.basename(scene.mesh_path)}")
        return real(self, scene, *args, **kwargs)

    monkeypatch.setattr(clbump.Renderer, "render", render)
    cfg = bench_run.Config(scenes=["cylinder", "plane"], resolutions=[32], frames=2, error_frames=1,
                           numpy_resolutions=[], numpy_scenes=[], numpy_frames=0, gl_resolutions=[32], gl_frames=1,
                           warm_ms=0.0, numpy_every_frame_to=0)
    rows, _ = bench_run.run(cfg, FakeGL(), QuietProgress())
    assert any(r["renderer"] == "gl" and r["scene"] == "cylinder" for r in rows)
    assert events.count("gl closed") == 1
    closed = events.index("gl closed")
    assert "gl frame" in events[:closed] and "gl frame" not in events[closed:]
    assert not any(e == "clbump plane.obj" for e in events[:closed])  # before the plane's frames
    assert any(e == "clbump plane.obj" for e in events[closed:])


def test_numpy_times_every_frame_up_to_its_size(bench_run):
    """Up to numpy_every_frame_to, the numpy rows have as many timed frames as clbump's;
    above it, numpy_frames."""
    cfg = bench_run.Config(scenes=["plane"], resolutions=[32, 48], frames=3, error_frames=2,
                           numpy_resolutions=[32, 48], numpy_scenes=["plane"], numpy_frames=1, gl_resolutions=[],
                           gl_frames=0, warm_ms=0.0, numpy_every_frame_to=32)
    rows, _ = bench_run.run(cfg, None, QuietProgress())
    numpy = {(r["resolution"], r["label"]): r["frames"] for r in rows if r["renderer"] == "numpy"}
    assert len(numpy) == 2 * sum(m in bench_run.numpy_baseline.METHODS for m, _ in bench_run.METHODS)
    assert all(n == (3 if res == 32 else 1) for (res, _), n in numpy.items())
    assert all(r["frames"] == 3 for r in rows if r["renderer"] == "clbump")


def test_untimed_frames_last_the_warm_time(bench_run, monkeypatch):
    """With warm_ms > 0, each timed frame follows untimed frames of its row and light that
    began at least warm_ms before it."""
    calls = []  # (start time, renderer, method, shift, to_light)
    real = clbump.Renderer.render

    def render(self, scene, *args, **kwargs):
        calls.append((time.perf_counter(), "clbump", scene.method, scene.shift, scene.light.to_light))
        return real(self, scene, *args, **kwargs)

    monkeypatch.setattr(clbump.Renderer, "render", render)

    cfg = bench_run.Config(scenes=["plane"], resolutions=[32], frames=2, error_frames=1, numpy_resolutions=[],
                           numpy_scenes=[], numpy_frames=0, gl_resolutions=[], gl_frames=0, warm_ms=20.0)
    rows, _ = bench_run.run(cfg, None, QuietProgress())
    assert all(r["frames"] == 2 for r in rows)
    frames = calls[len(bench_run.METHODS):]  # after the warm-up frame of each row
    groups = []  # runs of consecutive frames of one row and light: untimed ones, then the timed one
    for c in frames:
        if groups and groups[-1][-1][1:] == c[1:]:
            groups[-1].append(c)
        else:
            groups.append([c])
    assert len(groups) == 2 * len(bench_run.METHODS)
    for g in groups:
        assert len(g) >= 2  # a 32 x 32 frame takes well under 20 ms
        assert g[-1][0] - g[0][0] >= 0.019  # the deadline is set just before the first untimed call


def test_the_warm_time_is_an_option(bench_run):
    assert bench_run.config_from(bench_run.parse_args([])).warm_ms == bench_run.Config.warm_ms == 5.0
    cfg = bench_run.config_from(bench_run.parse_args(["--warm-ms", "30", "--scenes", "sphere"]))
    assert cfg.warm_ms == 30.0 and cfg.scenes == ["sphere"] and cfg.numpy_scenes == ["sphere"]


# A 16 MB block, then whether malloc mapped it on its own (mallinfo2's hblks: blocks mmapped)
# or took it from its heap; with --pin-malloc first where the argument says so
_MALLOC_PROBE = """
import ctypes, ctypes.util, sys
sys.path.insert(0, sys.argv[1])
import run
class Info(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]
libc = ctypes.CDLL(ctypes.util.find_library("c"))
if not hasattr(libc, "mallinfo2"):
    print("no mallinfo2"); sys.exit(0)
libc.mallinfo2.restype = Info
libc.malloc.restype = ctypes.c_void_p
state = run.pin_malloc() if sys.argv[2] == "pin" else run.malloc_state(None)
before = libc.mallinfo2().hblks
block = libc.malloc(16 << 20)
print(state, "|", "mmapped" if libc.mallinfo2().hblks > before else "heap")
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc: Linux only")
def test_pin_malloc_keeps_large_blocks_in_the_heap():
    # without it, glibc maps a 16 MB block of its own (its threshold starts at 128 KB and rises
    # only to blocks freed before); pinned, the block comes from the heap, as the numpy
    # baseline's temporaries of up to 32 MB then do
    out = {}
    for mode in ("default", "pin"):
        proc = subprocess.run([sys.executable, "-c", _MALLOC_PROBE, BENCH, mode], capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        out[mode] = proc.stdout.strip().splitlines()[-1]
    if "no mallinfo2" in out["default"]:
        pytest.skip("no glibc 2.33+ mallinfo2 to read the allocator's state")
    assert out["default"].startswith("glibc's defaults") and out["default"].endswith("| mmapped"), out
    assert out["pin"].startswith("pinned: mmap threshold 32 MB, trim threshold 64 MB") and out["pin"].endswith(
        "| heap"), out


def test_pin_malloc_is_an_option(bench_run):
    assert not bench_run.parse_args([]).pin_malloc and bench_run.parse_args(["--pin-malloc"]).pin_malloc


def test_the_machine_record_tells_cpu_families_apart(bench_run):
    """Two machines that both call themselves "AMD EPYC" (Zen 3 and Zen 5) are told apart by
    the first processor's family and model; a cpuinfo without them keeps the name."""
    zen5 = ("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\n"
            "model name\t: AMD EPYC\n\nprocessor\t: 1\ncpu family\t: 99\nmodel\t\t: 9\nmodel name\t: other\n")
    assert bench_run.cpu_model(zen5) == "AMD EPYC (cpu family 26, model 2)"
    assert bench_run.cpu_model("processor\t: 0\nmodel name\t: Some CPU\n") == "Some CPU"
    assert bench_run.cpu_model("processor\t: 0\nflags\t: fpu\n") is None


def test_frames_rotate_within_each_group(bench_run):
    assert bench_run._rotated([1, 2, 3], 0) == [1, 2, 3]
    assert bench_run._rotated([1, 2, 3], 4) == [2, 3, 1]
    assert bench_run._rotated([], 5) == []


@pytest.fixture(scope="module")
def numpy_baseline():
    return bench_module("numpy_baseline")


@pytest.mark.parametrize("method", ["blinn", "emboss"])
def test_numpy_baseline_agrees_with_clbump(renderer, numpy_baseline, method):
    scene = clbump.load_scene(clbump.default_scene_path()).with_(method=method, width=128, height=128)
    mesh = clbump.load_mesh(scene.mesh_path)
    nr = numpy_baseline.NumpyRenderer(mesh, clbump.load_height_map(scene.bump.path), scene.bump.scale,
                                      scene.bump.wrap)
    for to_light in ((1.0, 1.0, 1.0), (-0.6, 0.3, 1.0)):
        s = scene.with_(to_light=to_light)
        ours = nr.render(s)
        assert ours.dtype == np.float32 and ours.shape == (128, 128)
        theirs, _ = renderer.render(s)
        m = compare_images(ours, theirs)
        assert m["ssim"] > 0.99, (method, to_light, m)
        assert m["mean_abs"] < 2e-3, (method, to_light, m)


def test_numpy_baseline_reuses_visibility_only_for_the_same_camera(numpy_baseline):
    """Like clbump, the baseline keeps the last camera's visibility: a light-only frame gives
    the same image as one drawn from scratch, and a new camera draws from scratch."""
    scene = clbump.load_scene(clbump.default_scene_path()).with_(width=64, height=64)
    mesh = clbump.load_mesh(scene.mesh_path)
    h = clbump.load_height_map(scene.bump.path)
    cached = numpy_baseline.NumpyRenderer(mesh, h, scene.bump.scale)
    fresh = numpy_baseline.NumpyRenderer(mesh, h, scene.bump.scale, reuse_visibility=False)
    for method in ("blinn", "emboss"):
        for k, light in enumerate(((1.0, 1.0, 1.0), (-0.6, 0.3, 1.0))):
            s = scene.with_(method=method, to_light=light, eye=(0.0, 0.2 * k, 4.0) if method == "emboss" else (0, 0, 4))
            assert np.array_equal(cached.render(s), fresh.render(s)), (method, light)


def test_floors_count_a_triangle_visit_per_run_and_triangle():
    """bench/floors.py charges a shading pass the triangle's data once per (4 x 2-pixel
    run, triangle) with eight lanes, once per pixel with one."""
    floors = bench_module("floors")
    ids = np.array([[0, 0, 0, 0, 1, 1, 2, 2, -1, -1, 3, 3, 5, 5],
                    [0, 0, 0, 0, 1, 1, 1, 1, -1, -1, -1, -1, 6, -1],
                    [-1] * 4 + [4] * 4 + [-1, 4, 7, 7, 7, 7]])
    # rows 0-1: {0}, {1, 2}, {3}, {5, 6} (a short run); row 2 (a short run below): {}, {4}, {4, 7}, {7}
    assert floors.shading_visits(ids, 8) == 1 + 2 + 1 + 2 + 0 + 1 + 2 + 1
    assert floors.shading_visits(ids, "gather") == int(np.sum(ids >= 0)) == 30
    assert floors.shading_visits(ids, 1) == 30


def test_ab_parses_defines_and_drops_zero(bench_run):
    ab = bench_module("ab")
    assert ab.parse_defines(["TAP_GATHER=0", "HAS_BUMP", "SMALL=4", "NAME=x"]) == {
        "TAP_GATHER": 0, "HAS_BUMP": True, "SMALL": 4, "NAME": "x"}


def _ab(*args):
    return subprocess.run([sys.executable, os.path.join(BENCH, "ab.py"), "--scenes", "plane", "--sizes", "64",
                           "--methods", "blinn", "--frames", "4", *args], capture_output=True, text=True, timeout=300)


def test_ab_sees_a_kernel_change_in_the_images():
    """Blinn without its bump (HAS_BUMP dropped on B's side): every frame's images differ, the row
    says so, and the exit status is 1."""
    proc = _ab("--b-define", "HAS_BUMP=0")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    row = [line for line in proc.stdout.splitlines() if line.startswith("| plane | 64 | blinn")]
    assert len(row) == 1 and row[0].rstrip(" |").split("| ")[-1].startswith("4 (max "), proc.stdout


def test_ab_of_the_same_kernels_times_both_and_finds_the_same_bits(tmp_path):
    """The same kernels on both sides (one given as extra define that no kernel reads): the same
    bits in every frame, exit 0, a paired ratio and every frame's times in the CSV."""
    out = tmp_path / "ab.csv"
    proc = _ab("--b-define", "CLBUMP_AB_UNUSED", "--csv", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    row = [line for line in proc.stdout.splitlines() if line.startswith("| plane | 64 | blinn")][0]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[-1] == "0"
    a_ms, b_ms, paired = float(cells[3]), float(cells[4]), float(cells[5])
    assert a_ms > 0 and b_ms > 0 and 0.2 < paired < 5
    with open(out) as f:
        frames = list(csv.DictReader(f))
    assert sorted({(r["side"], r["index"]) for r in frames}) == [(s, str(i)) for s in "AB" for i in range(4)]
    assert all(float(r["frame"]) >= float(r["shade"]) and float(r["shade"]) > 0 for r in frames if r["side"] == "A")


def test_ab_extracts_a_revisions_kernels(tmp_path):
    root = os.path.dirname(BENCH)
    head = subprocess.run(["git", "show", "HEAD:kernels/raster.cl"], cwd=root, capture_output=True, text=True)
    if head.returncode:
        pytest.skip(f"not a git checkout with a HEAD ({root}): {head.stderr.strip()}")
    ab = bench_module("ab")
    folder = ab.extract_kernels("HEAD", str(tmp_path))
    assert open(os.path.join(folder, "raster.cl")).read() == head.stdout
    assert os.path.isfile(os.path.join(folder, "clbump.h"))
    with pytest.raises(SystemExit, match="no-such-revision"):
        ab.extract_kernels("no-such-revision", str(tmp_path / "x"))


def test_ab_forces_a_sides_shading_build():
    """--a-lanes / --b-lanes: one pixel a work-item against 8 lanes, which give the same bits
    (tests/test_lanes.py), so the row finds no differing frame and says which builds ran."""
    proc = _ab("--a-lanes", "1", "--b-lanes", "8")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "lanes 1" in proc.stdout and "lanes 8" in proc.stdout
    row = [line for line in proc.stdout.splitlines() if line.startswith("| plane | 64 | blinn")][0]
    assert row.rstrip(" |").split("| ")[-1] == "0"


def test_ab_runs_a_revisions_whole_package_beside_the_tree():
    """--base-python: A is HEAD's own package (its Python and kernels, imported under another
    name), B the working tree's; their images have the same bits and the row pairs wall times."""
    root = os.path.dirname(BENCH)
    if subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True).returncode:
        pytest.skip(f"not a git checkout with a HEAD ({root})")
    proc = _ab("--base", "HEAD", "--base-python")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "A: the package of HEAD" in proc.stdout
    lines = proc.stdout.splitlines()
    head = [line for line in lines if line.startswith("| scene |")][0]
    cells = [c.strip() for c in head.strip("|").split("|")]
    (row,) = [line for line in lines if line.startswith("| plane | 64 | blinn")]
    row = [c.strip() for c in row.strip("|").split("|")]
    assert row[-1] == "0" and 0.2 < float(row[cells.index("paired wall")]) < 5
    bad = _ab("--base-python")
    assert bad.returncode == 2 and "--base-python needs --base" in bad.stderr


@pytest.mark.parametrize("other", ["against", "base-python"])
def test_cold_runs_each_side_in_caches_of_its_own(tmp_path, other):
    """bench/cold.py: one run of a small default scene, cold and warm, with and without the
    helper, and each of those again with an environment variable (--against) or with another
    interpreter's clbump (--base-python, here this one's), each from empty caches; the same image
    every time, and the user's caches (here the test's own XDG_CACHE_HOME) left alone."""
    home_cache = tmp_path / "user-cache"
    env = dict(os.environ, XDG_CACHE_HOME=str(home_cache), POCL_CACHE_DIR=str(home_cache / "pocl"))
    out = tmp_path / "cold.json"
    flag = (["--against", "CLBUMP_DECLARED_BUILTINS=0"] if other == "against" else ["--base-python", sys.executable])
    proc = subprocess.run([sys.executable, os.path.join(BENCH, "cold.py"), "--runs", "1", "--out", str(out),
                           *flag, "--", "--size", "48x32"], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    with open(out) as f:
        result = json.load(f)
    (run,) = result["runs"]
    for side in ("alone", "helper", "alone_against", "helper_against"):
        for key in (side + "_cold_s", side + "_warm_s"):
            assert 0 < run[key] < 600, key
    assert run["paired"] == pytest.approx(run["helper_cold_s"] / run["alone_cold_s"])
    for side in ("alone", "helper"):
        assert run[side + "_against_paired"] == pytest.approx(run[side + "_against_cold_s"] / run[side + "_cold_s"])
    if other == "against":
        assert result["against"] == "CLBUMP_DECLARED_BUILTINS=0" and result["base_python"] is None
        assert "with CLBUMP_DECLARED_BUILTINS=0, alone: cold" in proc.stdout
        bad = subprocess.run([sys.executable, os.path.join(BENCH, "cold.py"), "--against", "CLBUMP_DECLARED_BUILTINS"],
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and "give NAME=VALUE" in bad.stderr
    else:
        assert result["base_python"] == sys.executable and result["against"] is None
        assert f"the base ({sys.executable}), with the helper: cold" in proc.stdout
        assert "paired against this install" in proc.stdout
        bad = subprocess.run([sys.executable, os.path.join(BENCH, "cold.py"), "--against", "X=1",
                              "--base-python", sys.executable], capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and "not both" in bad.stderr
    assert result["summary"]["images_identical"] and result["render_args"] == ["--size", "48x32"]
    # every render used caches of its own (the benchmark's own process starts PoCL, which makes
    # its cache folder, but compiles nothing)
    assert not [f for _, _, files in os.walk(home_cache) for f in files if not f.startswith("tempfile")]
    assert "medians of 1 runs" in proc.stdout
