"""The device's vertex order (pipeline.upload_mesh): vertices in the order the faces first use
them, for memory locality. It must change no image bit and no per-vertex result."""

from __future__ import annotations

import numpy as np
import pytest

import clbump
from clbump import pipeline, shapes
from conftest import make_scene


def shuffled(mesh: clbump.Mesh, seed: int = 1) -> clbump.Mesh:
    """The same surface with its vertices listed in a random order (and 5 unused ones)."""
    rng = np.random.default_rng(seed)
    extra = 5
    n = mesh.n_vertices + extra
    perm = rng.permutation(n)  # new index of old vertex i (old indices >= nv: the unused ones)
    def spread(a, fill):
        out = np.empty((n,) + a.shape[1:], a.dtype)
        out[perm[: mesh.n_vertices]] = a
        out[perm[mesh.n_vertices:]] = fill
        return out
    return clbump.Mesh(spread(mesh.positions, 7.0), spread(mesh.normals, (0.0, 0.0, 1.0)), spread(mesh.uvs, 0.5),
                       perm[mesh.faces])


def test_first_use_order_is_a_permutation_in_first_use_order():
    faces = np.array([[4, 2, 0], [2, 5, 4], [6, 5, 2]])
    order = pipeline.first_use_order(faces, 8)
    assert sorted(order.tolist()) == list(range(8))
    assert order.tolist() == [4, 2, 0, 5, 6, 1, 3, 7]  # then the unused 1, 3, 7 in their order


def test_first_use_order_brings_corners_together():
    mesh = shuffled(shapes.subdivide(shapes.torus(segments=64, rings=32), 1))
    order = pipeline.first_use_order(mesh.faces, mesh.n_vertices)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    before = np.median(np.ptp(mesh.faces, axis=1))
    after = np.median(np.ptp(rank[mesh.faces], axis=1))
    assert before > 1000 and after < 50


@pytest.mark.parametrize("method", ["blinn", "emboss", "normalmap"])
def test_vertex_order_changes_no_bit(renderer, monkeypatch, method):
    mesh = shuffled(shapes.torus(segments=48, rings=24))
    scene = make_scene("torus.obj", "bricks.png", size=(64, 48), method=method, camera={"eye": [0.0, 3.0, 3.0]},
                       light={"type": "point", "position": [1.0, 2.0, 2.0]})
    reordered, report = clbump.Renderer(renderer.rt).render(scene, mesh=mesh)
    r = clbump.Renderer(renderer.rt)
    dm = r.device_mesh(mesh)
    assert not np.array_equal(dm.vertex_order, np.arange(mesh.n_vertices))  # the case this is about
    frames = pipeline.read_frames(renderer.rt, dm)
    monkeypatch.setattr(pipeline, "first_use_order", lambda faces, n: np.arange(n))  # the mesh's own order
    plain_renderer = clbump.Renderer(renderer.rt)
    plain, plain_report = plain_renderer.render(scene, mesh=mesh)
    assert report.drawn > 0 and np.isfinite(reordered).all()
    assert reordered.tobytes() == plain.tobytes()
    assert report.frameless_vertices == plain_report.frameless_vertices
    plain_frames = pipeline.read_frames(renderer.rt, plain_renderer.device_mesh(mesh))
    for a, b in zip(frames, plain_frames):
        assert np.array_equal(a, b)
