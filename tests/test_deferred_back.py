"""Small back faces drawn after the front faces (pipeline.defers_back_faces, raster.cl's
draw_deferred_back): setup draws the front faces, and a second kernel draws a group's back
faces only where a key of their boxes is not nearer than they can be. A back face left out
would have lost every depth test it took, so the keys, and the images, must be the same bits as
when setup draws every triangle at once, on any mesh: closed (the back faces hidden), open and
seen from behind (every back face shows), seen from inside, with its triangles in scattered order
(groups too spread out to defer), at widths that are not a multiple of 8."""

from __future__ import annotations

import numpy as np
import pytest

import clbump
from clbump import pipeline, shapes
from conftest import make_scene


def render_both(renderer, monkeypatch, scene, mesh):
    """(image, report) with the back faces deferred, then drawn at once; each by a fresh renderer."""
    out = []
    for defer in (True, False):
        monkeypatch.setattr(pipeline, "DEFER_BACK_FACES", defer)
        r = clbump.Renderer(renderer.rt, reuse_visibility=False)
        image, rep = r.render(scene, mesh=mesh)
        out.append((r, image, rep))
    monkeypatch.setattr(pipeline, "DEFER_BACK_FACES", True)
    return out


def deferred_records(r, mesh, size):
    """The last frame's records (raster.cl deferred_record): an (groups, 4) int32 array."""
    frame = r.frame_for(r.device_mesh(mesh, False), *size)
    records = np.empty((-(-mesh.n_faces // 8), 4), np.int32)
    r.rt.cl.enqueue_copy(r.rt.queue, records, frame.buffers["deferred"]).wait()
    return records


def scattered(mesh, seed=3):
    """The mesh with its triangles in a random order."""
    order = np.random.default_rng(seed).permutation(mesh.n_faces)
    return clbump.Mesh(mesh.positions, mesh.normals, mesh.uvs, mesh.faces[order])


TORUS = shapes.torus(segments=64, rings=32)  # 4,096 triangles, closed
CASES = {  # name: (mesh, size, camera, the back faces (hidden, shown or both), the light if not the default)
    # closed, from outside: the back faces all hidden but at the silhouette
    "closed torus": (TORUS, (96, 80), {"eye": [0.0, 2.5, 3.0]}, "hidden"),
    "closed torus, odd width": (TORUS, (101, 67), {"eye": [1.0, 2.0, 3.0]}, "hidden"),
    # open, from behind: every face is a back face, and each one shows
    "plane from behind": (shapes.plane(divisions=48), (80, 80), {"eye": [0.3, 0.2, -2.0]}, "shown",
                          {"type": "directional", "to_light": [0.3, 0.2, -1.0]}),
    # open, both sides in view: the inside of a tube through its open end
    "open cylinder": (shapes.cylinder(segments=96, rings=24), (72, 72), {"eye": [0.4, 1.6, 2.2]}, None),
    # from inside a closed mesh: the back faces are what the eye sees
    "inside a sphere": (shapes.uv_sphere(segments=96, rings=48), (96, 96),
                        {"eye": [0.1, 0.0, 0.2], "target": [0.0, 0.0, -1.0], "fov_y": 90.0}, "shown",
                        {"type": "point", "position": [0.0, 0.2, 0.0]}),
    # open, from just below, looking along it: back faces, large ones cut by the near plane
    # (clipped) and far ones small, a few groups of them deferred
    "floor from below, clipped": (shapes.plane(size=20.0, divisions=128), (128, 128),
                                  {"eye": [0.0, 0.0, -0.05], "target": [0.0, 1.0, -0.05], "up": [0.0, 0.0, 1.0]},
                                  None, {"type": "directional", "to_light": [0.2, 0.3, -1.0]}),
    # scattered groups: most unions too wide to defer
    "scattered torus": (scattered(TORUS), (96, 80), {"eye": [0.0, 2.5, 3.0]}, None),
    # the narrowest image that defers (its keys' rows of 8 from the image's left edge)
    "8 wide": (TORUS, (8, 256), {"eye": [0.0, 2.5, 3.0]}, None),
}


@pytest.mark.parametrize("method", ["blinn", "emboss"])
@pytest.mark.parametrize("case", list(CASES))
def test_deferred_back_faces_keep_every_bit(renderer, monkeypatch, case, method):
    mesh, size, camera, back, *light = CASES[case]
    scene = make_scene("torus.obj", "bricks.png", size=size, method=method, camera=camera,
                       **({"light": light[0]} if light else {}))
    (r, deferred, rep), (_, at_once, rep_at_once) = render_both(renderer, monkeypatch, scene, mesh)
    # draw_deferred_back ran, and only where asked
    assert len(rep.events.by_stage["setup"]) == len(rep_at_once.events.by_stage["setup"]) + 1
    assert deferred.tobytes() == at_once.tobytes(), case
    assert (rep.drawn, rep.clipped, rep.culled) == (rep_at_once.drawn, rep_at_once.clipped, rep_at_once.culled)
    assert np.isfinite(deferred).all() and (deferred > scene.background).mean() > 0.05
    records = deferred_records(r, mesh, size)
    lanes = records[:, 0] & 0xFF
    groups = int((lanes != 0).sum())
    if back is not None:  # setup found back faces to defer, in a tenth of the groups or more
        assert groups > 0.1 * len(records), (case, groups)
    if case == "floor from below, clipped":
        assert rep.clipped > 0 and groups > 0
    if case == "scattered torus":  # few groups' back faces close enough together to defer
        assert groups < 0.1 * len(records), groups


def test_hidden_back_faces_are_tested_not_drawn(renderer):
    """On the closed torus from outside, most deferred groups' unions hold only keys nearer than
    their bound, in the frame's final keys: their back faces were not drawn. (The rest lie on a
    silhouette: over the background, or over a farther part of the torus.)"""
    size, torus = (256, 256), shapes.torus(segments=256, rings=128)  # a pixel a triangle, as the 1M torus at 1024
    scene = make_scene("torus.obj", "bricks.png", size=size, method="blinn", camera={"eye": [0.0, 2.5, 3.0]})
    r = clbump.Renderer(renderer.rt, reuse_visibility=False)
    image, _ = r.render(scene, mesh=torus)
    records = deferred_records(r, torus, size)
    vis = np.empty(size[0] * size[1], np.uint64)
    frame = r.frame_for(r.device_mesh(torus, False), *size)
    r.rt.cl.enqueue_copy(r.rt.queue, vis, frame.vis).wait()
    high = (vis >> np.uint64(32)).astype(np.uint32).reshape(size[1], size[0])
    tested = drawn = 0
    for lanes_etc, c0, r0, bound in records:
        if not lanes_etc & 0xFF:
            continue
        cols, rows = lanes_etc >> 8 & 0xFF, lanes_etc >> 16
        assert 1 <= cols <= 16 and 1 <= rows <= 16
        keys = high[r0:r0 + rows, c0:c0 + cols]
        tested += 1
        drawn += bool((keys >= np.int32(bound).view(np.uint32)).any())
    assert tested > 100 and drawn < 0.3 * tested, (tested, drawn)


@pytest.mark.parametrize("method", ["blinn", "normalmap"])
def test_full_frames_replayed_with_deferred_back_faces(renderer, monkeypatch, method):
    """A moving camera's full frames replay the last one's commands, the deferred back faces'
    kernel with the new projection rows too: the bits of a renderer that chooses them anew."""
    scene = make_scene("torus.obj", "bricks.png", size=(96, 80), method=method)
    frames = [scene.with_(eye=e) for e in [(0.0, 3.0, 3.0), (2.5, 1.0, 2.0), (-1.0, -2.0, 3.5), (0.5, 0.2, 4.0)]]
    expected = [clbump.Renderer(renderer.rt).render(s)[0] for s in frames]
    r = clbump.Renderer(renderer.rt, reuse_visibility=False)
    _, rep = r.render(scene)
    assert len(rep.events.by_stage["setup"]) == 4  # counts, clearing, setup_triangles, draw_deferred_back
    for i, (s, want) in enumerate(zip(frames, expected)):
        if i == 1:
            monkeypatch.setattr(pipeline, "setup", None)  # from here on replayed: calling it fails
        image, _ = r.render(s)
        assert image.tobytes() == want.tobytes(), i
    assert all(np.abs(a - b).max() > 0.05 for a, b in zip(expected, expected[1:]))


def test_the_rule(renderer):
    n = 4096
    assert pipeline.defers_back_faces(pipeline.Frame(renderer.rt, n, 64, 64), 1)  # 1 pixel a triangle
    assert pipeline.defers_back_faces(pipeline.Frame(renderer.rt, n, 64, 32), 1)  # 0.5
    assert not pipeline.defers_back_faces(pipeline.Frame(renderer.rt, n, 63, 32), 1)  # under 0.5
    assert not pipeline.defers_back_faces(pipeline.Frame(renderer.rt, n, 64, 64), 2)  # samples: not drawn by setup
    assert not pipeline.defers_back_faces(pipeline.Frame(renderer.rt, n, 7, 600), 1)  # under 8 wide
    assert not pipeline.defers_back_faces(pipeline.Frame(renderer.rt, n, 256, 256), 1)  # 16 a triangle: not setup's
