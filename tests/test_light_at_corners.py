"""The per-vertex light computed at the shading's corners (pipeline.light_at_corners,
-DLIGHT_AT_CORNERS) instead of by a per-frame pass over every vertex: the same operations,
so the same bits, and no per-vertex pass in the frame."""

from __future__ import annotations

import numpy as np
import pytest

import clbump
from clbump import shapes
from clbump import pipeline
from conftest import make_scene

VERTEX_STAGE = {"emboss": "shift", "normalmap": "light"}


def render_with(renderer, monkeypatch, scene, least):
    """The image and report of a fresh renderer with the rule's threshold set to ``least``
    vertices per pixel (0: always at the corners)."""
    monkeypatch.setattr(pipeline, "LIGHT_AT_CORNERS_MIN_VERTICES_PER_PIXEL", least)
    return clbump.Renderer(renderer.rt).render(scene)


@pytest.mark.parametrize("method, tables", [
    ("normalmap", {}), ("emboss", {}),
    ("normalmap", {"light": {"type": "point", "position": [1.0, 2.0, 2.0]}}),
    ("emboss", {"light": {"type": "point", "position": [-1.0, 1.5, 2.5]}}),
    ("emboss", {"render": {"normalize": True}, "bump": {"wrap": "clamp"}}),
])
def test_light_at_corners_has_the_bits_of_the_per_vertex_pass(renderer, monkeypatch, method, tables):
    # the torus at 64 x 48: 21 pixels a triangle, the gathered build
    scene = make_scene("torus.obj", "bricks.png", size=(64, 48), method=method, camera={"eye": [0.0, 2.5, 3.0]},
                       **tables)
    at_corners, rep = render_with(renderer, monkeypatch, scene, 0)
    by_pass, rep_pass = render_with(renderer, monkeypatch, scene, 10 ** 9)
    assert VERTEX_STAGE[method] not in rep.events.by_stage and VERTEX_STAGE[method] in rep_pass.events.by_stage
    assert at_corners.tobytes() == by_pass.tobytes()
    assert np.isfinite(at_corners).all() and (at_corners > scene.background).mean() > 0.2
    # the light reaches the corners: another light, another image
    where = "position" if scene.light.type == "point" else "to_light"
    other, _ = render_with(renderer, monkeypatch, scene.with_(**{where: (-2.0, 0.5, 1.0)}), 0)
    assert np.abs(other - at_corners).max() > 0.05


def test_the_rule_takes_fine_meshes_in_small_images_only(renderer):
    dm = clbump.Renderer(renderer.rt).device_mesh(shapes.torus(segments=64, rings=32), False)
    nv = dm.n_vertices  # 65 x 33 = 2145
    small = pipeline.Frame(renderer.rt, dm.n_faces, 16, 16)  # 256 pixels: 8.4 vertices a pixel, gathered
    large = pipeline.Frame(renderer.rt, dm.n_faces, 40, 40)  # 1600: 1.3 a pixel
    assert small.shading_build == "gather" and nv >= 3 * 256
    assert pipeline.light_at_corners(small, dm, 1, "emboss") and pipeline.light_at_corners(small, dm, 1, "normalmap")
    assert not pipeline.light_at_corners(large, dm, 1, "emboss") and not pipeline.light_at_corners(large, dm, 1,
                                                                                                   "normalmap")
    assert not pipeline.light_at_corners(small, dm, 2, "emboss")  # supersampled: once per offset
    assert not pipeline.light_at_corners(small, dm, 1, "emboss", fused=False)  # the separate passes read the pass
    assert not pipeline.light_at_corners(small, dm, 1, "blinn")  # no per-vertex light
