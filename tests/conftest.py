"""Shared fixtures: the project's meshes, ../shared when present, and scene builders."""

from __future__ import annotations

import os
from contextlib import contextmanager

import numpy as np
import pytest

import clbump
from clbump import reference
from clbump.render import Renderer

# No helper processes compiling ahead (clbump/warmup.py) unless a test asks for them
# (tests/test_warmup.py): the command line starts one for a process's first render, and the
# bad-input tests, which call it in this process before any render, would each start one.
os.environ.setdefault("CLBUMP_COMPILE_AHEAD", "0")

MESHES = os.path.dirname(clbump.default_scene_path())
SHARED = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", "shared"))


def load_hard_cases():
    """meshes/hard_cases.py: ``clbump.meshes.hard_cases`` where clbump is installed, else (clbump
    imported from a source checkout, as ``python -m pytest`` in the repository does) by path."""
    try:
        from clbump.meshes import hard_cases
    except ImportError:
        import importlib.util

        path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "meshes", "hard_cases.py")
        spec = importlib.util.spec_from_file_location("hard_cases", path)
        hard_cases = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(hard_cases)
    return hard_cases


def mesh_file(name: str) -> str:
    return os.path.join(MESHES, name)


@pytest.fixture(scope="session")
def renderer() -> Renderer:
    return Renderer()


@pytest.fixture(scope="session")
def shared_dir() -> str:
    if not os.path.isdir(os.path.join(SHARED, "meshes")):
        pytest.skip(f"the shared test data ({SHARED}) is absent: these tests need ../shared/meshes")
    return SHARED


def fresh(renderer, scene):
    """The image of a renderer that has drawn nothing before (so has seen no file and keeps no
    plan), on ``renderer``'s runtime."""
    image, _ = Renderer(renderer.rt).render(scene)
    return image


def make_scene(mesh_name="cylinder.obj", bump_map="bricks.png", size=(64, 64), method="blinn", **tables):
    """A Scene from the contract's tables; mesh and bump name files in meshes/ (or absolute)."""
    data = {"mesh": {"path": mesh_file(mesh_name)}, "camera": {"width": size[0], "height": size[1]},
            "render": {"method": method}}
    if bump_map is not None:
        data["bump"] = {"path": mesh_file(bump_map)}
    for table, values in tables.items():
        data.setdefault(table, {}).update(values)
    return clbump.scene_from_dict(data, path=os.path.join(MESHES, "<test scene>"))


def compare_with_reference(renderer, scene, mesh=None, h=None):
    """OpenCL vs float64 reference: (max |diff| on same-triangle pixels, coverage-differ fraction)."""
    img, report = renderer.render(scene, mesh=mesh, height_map=h)
    m = mesh if mesh is not None else clbump.load_mesh(scene.mesh_path)
    if scene.transform is not None and mesh is None:
        m = m.transformed(np.array(scene.transform))
    if h is None and scene.bump is not None:
        h = clbump.load_height_map(scene.bump.path)
    ref, tri, _ = reference.render_blinn(scene, m, h, return_hits=True)
    ids = renderer.triangle_ids(scene, mesh=mesh)
    centre = tri[len(tri) // 2] if scene.samples == 1 else None
    assert np.all(np.isfinite(img))
    if centre is None:
        return img, ref, report, None, None
    same = (ids == centre) & (ids >= 0)
    covered = (ids >= 0) | (centre >= 0)
    differ = float((covered & (ids != centre)).sum()) / max(1, int(covered.sum()))
    max_diff = float(np.abs(img - ref)[same].max()) if same.any() else 0.0
    return img, ref, report, max_diff, differ


@contextmanager
def launches_of(rt):
    """Every kernel ``rt`` launches while the block runs, as ``warmup.Launch`` (kernel, defines,
    work-group size, grid), in order, repeats kept: what the helper that compiles ahead must
    compile (tests/test_warmup.py, tests/test_oclgrind.py)."""
    from clbump.warmup import Launch

    launches, enqueue = [], rt.enqueue

    def recording(kernel, grid, *args):
        key = next(key for key, k in rt._kernels.items() if k is kernel)
        launches.append(Launch.of(key, grid))
        return enqueue(kernel, grid, *args)

    rt.enqueue = recording  # Runtime.launch and Events.submit both go through it
    try:
        yield launches
    finally:
        del rt.enqueue
