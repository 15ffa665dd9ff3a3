"""The helper that compiles a scene's kernels in a second process (clbump/warmup.py).

What it must do: compile exactly the kernels, work-group sizes and builds that the render then
needs, so that the render finds every one in the caches, and never change an image. The cache
tests read PoCL's kernel cache (``kcache/<2>/<program hash>/<kernel>/<local size>-goffs0...``),
in folders of their own (``XDG_CACHE_HOME``, ``POCL_CACHE_DIR``), and skip, saying why, where
PoCL lays it out otherwise. That dummy launches touch no memory outside their buffers is
checked under Oclgrind (tests/test_oclgrind.py, "<compiling launches>").
"""

from __future__ import annotations

import json
import os
import pickle
import re
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

import clbump
from clbump import cli, warmup
from clbump.render import Renderer
from clbump.runtime import Runtime, get_runtime

from conftest import launches_of, make_scene

WG_DIR = re.compile(r"^\d+-\d+-\d+-goffs0")


def _scenes():
    """Scenes whose first renders launch different kernels, builds and work-group sizes."""
    return {
        "default": (clbump.load_scene(clbump.default_scene_path()).with_(width=96, height=64), True),
        "default separate passes": (clbump.load_scene(clbump.default_scene_path()).with_(width=96, height=64), False),
        "blinn": (make_scene(method="blinn"), True),
        "normalmap": (make_scene(method="normalmap"), True),
        "emboss normalize clamp samples=2": (make_scene(method="emboss", render={"normalize": True, "samples": 2},
                                                        bump={"wrap": "clamp"}), True),
        "emboss point light": (make_scene(method="emboss", light={"type": "point", "position": [1.0, 2.0, 3.0]}),
                               True),
        "blinn no bump": (make_scene(bump_map=None, method="blinn"), True),
        # pixel-sized triangles: setup draws the small ones (-DSMALL_IN_SETUP), and gather shading
        "sphere small": (make_scene("sphere.obj", size=(24, 24), method="normalmap"), True),
        "torus blinn odd size": (make_scene("torus.obj", size=(37, 29), method="blinn"), True),
    }


SCENES = _scenes()


def _launched(rt: Runtime, scene, fused: bool) -> list:
    """The kernels a first render of ``scene`` by a new Renderer really launches, as Launches,
    each once, in order."""
    with launches_of(rt) as launches:
        Renderer(rt, fused=fused).render(scene)
    return list(dict.fromkeys(launches))


@pytest.mark.parametrize("name", list(SCENES))
def test_recorded_launches_are_the_renders(name):
    """kernel_launches, which builds and runs nothing, lists the kernels, defines and work-group
    sizes that a render then launches, in the same order."""
    scene, fused = SCENES[name]
    rt = get_runtime()
    recorded = warmup.kernel_launches(rt, scene, fused)
    assert recorded == _launched(rt, scene, fused)
    assert len(recorded) >= 4  # the mesh's frames or setup, binning, rasterization, shading


def test_recording_builds_and_runs_nothing():
    rt = Runtime()  # its own program cache, empty
    launches = warmup.kernel_launches(rt, SCENES["default"][0])
    assert rt._programs == {} and rt._kernels == {}
    assert {la.entry for la in launches} >= {"setup_triangles", "raster_tiles", "emboss_fused"}


def test_compiling_launches_runs_each_kernel_on_zeros():
    """Every kernel of every scene above, launched as the helper launches it, without error; the
    stop function is asked before each launch."""
    rt = get_runtime()
    launches = list(dict.fromkeys(la for scene, fused in SCENES.values()
                                  for la in warmup.kernel_launches(rt, scene, fused)))
    assert warmup.compile_launches(rt, launches) == len(launches)
    asked = []
    assert warmup.compile_launches(rt, launches, stop=lambda: len(asked.append(1) or asked) > 3) == 3
    assert len(asked) == 4


def test_helper_wanted(monkeypatch):
    monkeypatch.delenv(warmup.ENV_SWITCH, raising=False)
    get_runtime()  # made in this process: not a first render
    assert not warmup.helper_wanted()
    monkeypatch.setattr(get_runtime, "cache_info", lambda: type("Info", (), {"currsize": 0})())
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert warmup.helper_wanted()
    assert not warmup.helper_wanted({warmup.ENV_SWITCH: "0"})
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert not warmup.helper_wanted()


class _Pipe:
    def __init__(self):
        self.data, self.closed = b"", False

    def write(self, data):
        assert not self.closed
        self.data += data

    def flush(self):
        pass

    def close(self):
        self.closed = True


class _Process:
    def __init__(self):
        self.stdin = _Pipe()

    def wait(self):
        return 0


def _closed_pipe(helper) -> _Pipe:
    for _ in range(1000):
        if helper._proc.stdin.closed:
            return helper._proc.stdin
        time.sleep(0.01)
    raise AssertionError("the helper's pipe was never closed")


def test_helper_gets_the_inputs_then_the_close(monkeypatch):
    """send writes (scene, fused, mesh, height map) after a length, close closes the pipe once it
    is written; where memory has no room for the render twice over, nothing is sent."""
    from clbump import memory

    monkeypatch.setattr(memory, "available_bytes", lambda: 1000)
    helper = warmup.Helper(_Process())
    heights = np.arange(6, dtype=np.float32).reshape(2, 3)
    helper.send(SCENES["default"][0], False, None, heights, render_bytes=500)
    helper.close()
    pipe = _closed_pipe(helper)
    (n,) = struct.unpack("<Q", pipe.data[:8])
    assert len(pipe.data) == 8 + n
    scene, fused, mesh, h = pickle.loads(pipe.data[8:])
    assert (scene, fused, mesh) == (SCENES["default"][0], False, None) and np.array_equal(h, heights)
    short = warmup.Helper(_Process())
    short.send(SCENES["default"][0], True, render_bytes=501)
    assert _closed_pipe(short).data == b""
    short.close()  # idempotent


class _FakeHelper:
    started = []

    def __init__(self):
        self.sent, self.closed = None, False

    @classmethod
    def start(cls):
        helper = cls()
        cls.started.append(helper)
        return helper

    def send(self, scene, fused, mesh=None, height_map=None, render_bytes=0):
        assert not self.closed
        self.sent = (scene, fused, mesh, height_map, render_bytes)

    def close(self):
        self.closed = True


def test_cli_starts_a_helper_and_sends_it_the_inputs(monkeypatch, tmp_path):
    _FakeHelper.started = []
    monkeypatch.setattr(warmup, "helper_wanted", lambda: True)
    monkeypatch.setattr(warmup, "Helper", _FakeHelper)
    assert cli.main(["render", "--size", "40x30", "--separate-passes", "-o", str(tmp_path / "a.png")]) == 0
    (helper,) = _FakeHelper.started
    scene, fused, mesh, height_map, render_bytes = helper.sent
    assert (scene.camera.width, scene.camera.height, fused, helper.closed) == (40, 30, False, True)
    assert scene.mesh_path == clbump.load_scene(clbump.default_scene_path()).mesh_path
    assert mesh.n_faces > 0 and height_map.shape == (320, 1024) and render_bytes > 0
    # bad input: the helper (started before the inputs are read) gets nothing and is closed
    assert cli.main(["render", str(tmp_path / "missing.toml"), "-o", str(tmp_path / "b.png")]) == 2
    assert len(_FakeHelper.started) == 2 and _FakeHelper.started[1].sent is None and _FakeHelper.started[1].closed


# ---------------------------------------------------------------- processes, caches of their own

def _env(cache, helper: bool) -> dict:
    return dict(os.environ, XDG_CACHE_HOME=str(cache), POCL_CACHE_DIR=str(cache / "pocl"),
                **{warmup.ENV_SWITCH: "1" if helper else "0"})


def _work_group_functions(cache) -> set:
    """PoCL's compiled work-group functions in ``cache``: (program hash, kernel, local size)."""
    top = cache / "pocl"
    found = set()
    for root, dirs, _ in os.walk(top):
        for d in dirs:
            if WG_DIR.match(d):
                found.add(os.path.relpath(os.path.join(root, d), top))
    return found


def _render(cache, out, helper: bool, *args, log=None) -> bytes:
    env = _env(cache, helper)
    if log is not None:
        env[warmup.ENV_LOG] = str(log)
    proc = subprocess.run([sys.executable, "-m", "clbump", "render", *args, "-o", str(out)], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return out.read_bytes()


def _helper_log(log, timeout=60.0) -> list:
    """The helper's log once it has exited (it stops at its next kernel after the render)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        lines = log.read_text().splitlines() if log.exists() else []
        if any(" done: " in line or " failed: " in line for line in lines):
            return lines
        time.sleep(0.05)
    raise AssertionError(f"the helper wrote no last line in {timeout} s: {lines}")


def _run_helper(cache, scene, fused=True, close_first=False) -> int:
    """``python -m clbump.warmup`` for ``scene``; stdin held open until it exits, unless
    ``close_first``. Returns its exit code."""
    proc = subprocess.Popen([sys.executable, "-m", "clbump.warmup"], stdin=subprocess.PIPE, env=_env(cache, False))
    data = pickle.dumps((scene, fused, None, None))
    proc.stdin.write(struct.pack("<Q", len(data)) + data)
    proc.stdin.flush()
    if close_first:
        proc.stdin.close()
    code = proc.wait(timeout=600)
    if not close_first:
        proc.stdin.close()
    return code


@pytest.mark.parametrize("method", ["emboss", "normalmap"])
def test_helper_compiles_what_the_render_needs(tmp_path, method):
    """From empty caches: the helper alone compiles the same work-group functions as a render
    alone, the render after it compiles none, and every image is the same bytes, with the
    helper beside the render too (the command line's default). The normal map's derivation
    runs on a grid of 65,536 items or more, for which PoCL compiles another function."""
    size = ("--size", "96x64", "--method", method)
    scene = clbump.load_scene(clbump.default_scene_path()).with_(width=96, height=64, method=method)  # as cli does
    alone = _render(tmp_path / "a", tmp_path / "a.png", False, *size)
    wanted = _work_group_functions(tmp_path / "a")
    if not wanted:
        pytest.skip("PoCL's kernel cache is not laid out as this test reads it (kcache/../<kernel>/<local>-goffs0..)")
    assert _run_helper(tmp_path / "b", scene) == 0
    assert _work_group_functions(tmp_path / "b") == wanted
    assert _render(tmp_path / "b", tmp_path / "b.png", False, *size) == alone
    assert _work_group_functions(tmp_path / "b") == wanted  # nothing more compiled
    log = tmp_path / "helper.log"
    assert _render(tmp_path / "c", tmp_path / "c.png", True, *size, log=log) == alone
    assert _work_group_functions(tmp_path / "c") >= wanted
    # the command line's helper ran, and compiled some of the render's kernels itself
    lines = _helper_log(log)
    compiled = [line for line in lines if line.split()[1] == "compiled"]
    assert compiled and not [line for line in lines if " failed: " in line], lines


def test_a_closed_helper_stops_before_compiling(tmp_path):
    """The parent closes the pipe when its render is done: a helper that finds it closed
    compiles nothing more (here: nothing at all)."""
    assert _run_helper(tmp_path, SCENES["default"][0], close_first=True) == 0
    assert _work_group_functions(tmp_path) == set()
    assert not np.any([name.endswith(".so") for _, _, files in os.walk(tmp_path) for name in files])


# The subprocess of test_declared_builtins_compile_to_the_same_machine_code: each program variant
# that the scenes build, and the extra ones, built with clbump.h's declarations of the library
# and with opencl-c.h, each of its kernels compiled (launched on zeros); prints, per variant and
# setting, each compiled kernel file's digest, by its path under the program's folder in PoCL's
# cache (a new folder for each build).
_BOTH_DECLARATIONS = r"""
import hashlib, json, os, pickle, sys
from clbump import runtime, warmup
scenes, extra = pickle.load(sys.stdin.buffer)
cache = os.environ["POCL_CACHE_DIR"]
def folders():
    return {os.path.join(a, b) for a in os.listdir(cache) if os.path.isdir(os.path.join(cache, a))
            for b in os.listdir(os.path.join(cache, a))}
out = {}
for setting in ("1", "0"):
    os.environ[runtime.ENV_DECLARED_BUILTINS] = setting
    rt = runtime.Runtime()
    variants = dict.fromkeys([*((la.source, la.defines) for scene, fused in scenes
                                for la in warmup.kernel_launches(rt, scene, fused)), *extra])
    for source, defines in variants:
        before = folders()
        program = rt.program(source, dict(defines))
        declared = rt.declares_builtins()  # (it built with the declarations)
        (folder,) = folders() - before
        launches = [warmup.Launch(source, entry, defines, (1,), (1,)) for entry in program.kernel_names.split(";")]
        warmup.compile_launches(rt, launches)
        digests = {}
        for root, _, files in os.walk(os.path.join(cache, folder)):
            for name in files:
                if name.endswith(".so"):
                    with open(os.path.join(root, name), "rb") as f:
                        path = os.path.relpath(os.path.join(root, name), os.path.join(cache, folder))
                        digests[path] = hashlib.sha256(f.read()).hexdigest()
        out.setdefault(json.dumps([source, defines]), {})[setting] = (declared, sorted(digests.items()))
print(json.dumps(out))
"""


def test_declared_builtins_compile_to_the_same_machine_code(tmp_path):
    """On PoCL's CPU device the programs are built with clbump.h's declarations of the OpenCL C
    library instead of Clang's opencl-c.h (runtime.DECLARED_BUILTINS_OPTIONS): every kernel of
    every program variant that the scenes above and the default scene build compiles to the same
    bytes either way, so they call the same library functions with the same conversions; also
    tangent.cl in float (devices without double) and raster.cl's streaming stores (large meshes).
    From caches of their own, in a process of its own."""
    rt = get_runtime()
    if not rt.declares_builtins():
        if rt.pocl_cpu:
            raise AssertionError("clbump.h's declarations of the OpenCL C library are off on PoCL's CPU device "
                                 "(CLBUMP_DECLARED_BUILTINS=0, or a header without them)")
        pytest.skip(f"the programs keep opencl-c.h on {rt.describe()}")
    scenes = [*SCENES.values(), (clbump.load_scene(clbump.default_scene_path()), True)]
    extra = [("tangent.cl", ()), ("raster.cl", (("STREAM_STORES", True), ("SMALL_IN_SETUP", False)))]
    proc = subprocess.run([sys.executable, "-c", _BOTH_DECLARATIONS], input=pickle.dumps((scenes, extra)),
                          env=_env(tmp_path, False), capture_output=True, timeout=900)
    assert proc.returncode == 0, proc.stderr.decode()
    variants = json.loads(proc.stdout)
    sources = {json.loads(variant)[0] for variant in variants}
    assert len(variants) >= 17 and sources >= {"tangent.cl", "raster.cl", "emboss.cl", "shade.cl", "normalmap.cl", "accum.cl"}
    for variant, settings in variants.items():
        (declared, files), (kept, files_kept) = settings["1"], settings["0"]
        assert declared and not kept
        if not files_kept:
            pytest.skip("PoCL's kernel cache is not laid out as this test reads it (kcache/../<kernel>/<local>-goffs0..)")
        assert [name for name, _ in files] == [name for name, _ in files_kept], variant
        assert files == files_kept, variant
