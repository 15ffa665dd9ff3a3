"""The shading kernels' three builds: 8-pixel runs in float8 lanes visiting one triangle at
a time (-DLANES=8) or all their lanes at once, each gathering its own triangle
(-DLANES=8 -DGATHER), and one pixel per work-item (-DLANES=1) compute the same floats in
the same order, so they must give the same bits, whatever the runs hold (one triangle,
several, background, the short run at the right edge of an image whose width is not a
multiple of 8)."""

from __future__ import annotations

import numpy as np
import pytest

import clbump
from clbump import pipeline, shapes
from conftest import make_scene

CASES = [
    # (mesh, texture, size, tables)
    ("cylinder.obj", "bricks.png", (67, 45), {}),
    ("sphere.obj", "dimples.png", (40, 33), {"bump": {"wrap": "clamp"}}),
    ("torus.obj", "bricks.png", (64, 64), {"camera": {"eye": [0.0, 3.0, 3.0]},
                                          "light": {"type": "point", "position": [1.0, 2.0, 2.0]}}),
    ("plane.obj", "bricks.png", (29, 64), {"render": {"samples": 2}}),
    ("sphere.obj", None, (24, 17), {}),
]


@pytest.mark.parametrize("method", ["blinn", "emboss", "normalmap"])
@pytest.mark.parametrize("mesh,texture,size,tables", CASES, ids=lambda c: c if isinstance(c, str) else None)
def test_lanes_give_the_same_bits_as_one_pixel_per_work_item(renderer, method, mesh, texture, size, tables):
    tables = {k: dict(v) for k, v in tables.items()}
    if method == "emboss" and texture is not None:
        tables.setdefault("render", {})["normalize"] = True  # every emboss pass
    scene = make_scene(mesh, texture, size=size, method=method, **tables)
    wide, report = clbump.Renderer(renderer.rt, lanes=8).render(scene)
    narrow, _ = clbump.Renderer(renderer.rt, lanes=1).render(scene)
    gathered, _ = clbump.Renderer(renderer.rt, lanes="gather").render(scene)
    assert np.isfinite(wide).all()
    assert report.drawn > 0 and (wide != scene.background).mean() > 0.1  # something was shaded
    assert wide.tobytes() == narrow.tobytes()
    assert gathered.tobytes() == narrow.tobytes()
    if method == "emboss":  # and both are the glAccum passes' bits
        separate, _ = clbump.Renderer(renderer.rt, fused=False).render(scene)
        assert wide.tobytes() == separate.tobytes()


def test_runs_with_many_triangles_give_the_same_bits(renderer):
    """A million-triangle-like density at a small size: most runs hold several triangles."""
    mesh = shapes.subdivide(shapes.torus(segments=64, rings=32), 1)
    scene = make_scene("torus.obj", "bricks.png", size=(48, 40), method="normalmap",
                       camera={"eye": [0.0, 3.0, 3.0]})
    ids = renderer.triangle_ids(scene, mesh=mesh)
    runs = ids[:, :40].reshape(40, 5, 8)
    mixed = np.array([len(set(r[r >= 0])) for r in runs.reshape(-1, 8)])
    assert (mixed >= 3).sum() > 20  # the case this test is about
    for method in ("blinn", "emboss", "normalmap"):
        s = scene.with_(method=method)
        wide, _ = clbump.Renderer(renderer.rt, lanes=8).render(s, mesh=mesh)
        narrow, _ = clbump.Renderer(renderer.rt, lanes=1).render(s, mesh=mesh)
        gathered, _ = clbump.Renderer(renderer.rt, lanes="gather").render(s, mesh=mesh)
        assert wide.tobytes() == narrow.tobytes() == gathered.tobytes(), method


def test_lanes_are_chosen_by_pixels_per_triangle(renderer):
    for method, (g, k) in pipeline.SHADING_CROSSOVERS.items():
        assert pipeline.shading_lanes(1024, 1024, 1024, method) == 8
        assert pipeline.shading_lanes(1024, 1024, 1 << 20, method) == "gather"
        assert pipeline.shading_lanes(k * 100, 1, 100, method) == (1 if k > g else "gather")
        assert pipeline.shading_lanes(k * 100 + 1, 1, 100, method) == 8
        assert pipeline.shading_lanes(g * 100, 1, 100, method) == "gather"
        assert pipeline.shading_lanes(g * 100 + 1, 1, 100, method) == (1 if k > g else 8)
    # the cylinder at 128 x 128, 16 px per triangle: blinn and normalmap gather, emboss one pixel at a time
    scene = make_scene("cylinder.obj", "bricks.png", size=(128, 128), method="emboss")
    r = clbump.Renderer(renderer.rt)
    r.render(scene)
    (dm,) = r._meshes.values()
    frame = dm.extras["frame_buffers"][128, 128]
    assert [frame.lanes_for(m) for m in ("blinn", "emboss", "normalmap")] == ["gather", 1, "gather"]
    forced = clbump.Renderer(renderer.rt, lanes=8)
    forced.render(scene)
    (dm,) = forced._meshes.values()
    assert dm.extras["frame_buffers"][128, 128].lanes_for("emboss") == 8
    with pytest.raises(ValueError, match="lanes"):
        clbump.Renderer(renderer.rt, lanes=4)
    with pytest.raises(ValueError, match="lanes"):
        clbump.Renderer(renderer.rt, lanes="8")
