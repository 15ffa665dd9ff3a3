"""Light-only frames that record the last light-only frame's commands again (Renderer._run_frame).

A frame of the camera before (one sample a pixel) whose scene differs from the last such frame's
only in the light's direction or position records that frame's commands again, with the new light
vector and image bound in. Such a frame must give the bits a renderer that chooses its commands
anew gives, and any other change of the scene must make it choose them anew."""

from __future__ import annotations

import numpy as np
import pytest

import clbump
from clbump import pipeline
from conftest import fresh, make_scene

LIGHTS = [(1.0, 1.0, 1.0), (-0.5, 0.2, 1.0), (0.3, -0.8, 0.6), (0.0, 0.0, 1.0)]


@pytest.mark.parametrize("method, tables", [
    ("blinn", {}), ("emboss", {}), ("normalmap", {}),
    ("emboss", {"light": {"type": "point", "position": [2.0, 1.0, 3.0]}}),
    ("blinn", {"light": {"type": "point", "position": [-1.0, 2.0, 3.0]}}),
    ("emboss", {"render": {"normalize": True}, "bump": {"wrap": "clamp"}}),
])
def test_replayed_frames_have_the_bits_of_frames_chosen_anew(renderer, monkeypatch, method, tables):
    scene = make_scene("torus.obj", "bricks.png", size=(48, 40), method=method, camera={"eye": [0.0, 3.0, 3.0]},
                       **tables)
    where = "position" if scene.light.type == "point" else "to_light"
    lit = [scene.with_(**{where: tuple(2.0 * x for x in L) if where == "position" else L}) for L in LIGHTS]
    expected = [fresh(renderer, s) for s in lit]
    r = clbump.Renderer(renderer.rt)
    r.render(scene)  # draws the visibility buffer
    for i, (s, want) in enumerate(zip(lit, expected)):
        if i == 2:  # from here on the stages are not called: their commands are replayed
            for stage in ("shift_coords", "tangent_lights", "emboss_passes", "shade_blinn", "shade_normalmap"):
                monkeypatch.setattr(pipeline, stage, None)  # calling one fails
        image, rep = r.render(s)
        assert rep.reused_visibility
        assert image.tobytes() == want.tobytes(), (method, i)
        assert np.isfinite(image).all() and (image > s.background).mean() > 0.02
        assert rep.passes and all(len(v) == 1 for v in rep.events.by_stage.values())
    monkeypatch.undo()
    # the images differ from light to light: the new light vector reached the kernels
    a, _ = r.render(scene.with_(**{where: (1.0, 0.0, 1.0)}))
    b, _ = r.render(scene.with_(**{where: (0.0, 1.0, 1.0)}))
    assert np.abs(a - b).max() > 0.05


CHANGES = [
    {"albedo": 0.5}, {"ambient": 0.1}, {"background": 0.25}, {"shift": 2.0}, {"normalize": True},
    {"intensity": 0.7}, {"method": "normalmap"}, {"method": "blinn"},
]


@pytest.mark.parametrize("change", CHANGES, ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()))
def test_any_other_change_chooses_the_commands_anew(renderer, change):
    scene = make_scene("sphere.obj", "bricks.png", size=(40, 40), method="emboss")
    r = clbump.Renderer(renderer.rt)
    r.render(scene)
    r.render(scene.with_(to_light=(0.2, 0.4, 1.0)))  # a light-only frame: its commands are kept
    changed = scene.with_(to_light=(0.3, 0.1, 1.0), **change)
    image, rep = r.render(changed)
    assert rep.reused_visibility
    expected = fresh(renderer, changed)
    assert image.tobytes() == expected.tobytes(), change
    assert image.tobytes() != fresh(renderer, scene.with_(to_light=(0.3, 0.1, 1.0))).tobytes(), change


def test_bump_changes_choose_the_commands_anew(renderer):
    """A new height map (another texture) or scale, and the wrap mode, are the scene's too."""
    scene = make_scene("sphere.obj", "bricks.png", size=(40, 40), method="emboss")
    r = clbump.Renderer(renderer.rt)
    h = clbump.load_height_map(scene.bump.path)
    r.render(scene, height_map=h)
    r.render(scene.with_(to_light=(0.2, 0.4, 1.0)), height_map=h)
    lit = scene.with_(to_light=(0.3, 0.1, 1.0))
    for heights, s in ((1.0 - h, lit), (h, lit.with_(bump=clbump.scene.Bump(scene.bump.path, 0.05, "repeat"))),
                       (h, lit.with_(bump=clbump.scene.Bump(scene.bump.path, 0.02, "clamp")))):
        image, rep = r.render(s, height_map=heights)
        assert rep.reused_visibility
        expected, _ = clbump.Renderer(renderer.rt).render(s, height_map=heights)
        assert image.tobytes() == expected.tobytes()


EYES = [(0.0, 3.0, 3.0), (2.5, 1.0, 2.0), (-1.0, -2.0, 3.5), (0.5, 0.2, 4.0)]


@pytest.mark.parametrize("method, samples", [("blinn", 1), ("emboss", 1), ("normalmap", 1), ("emboss", 2)])
def test_full_frames_replayed_have_the_bits_of_frames_chosen_anew(renderer, monkeypatch, method, samples):
    """Full frames (setup, binning and rasterization every frame) of a moving camera and light
    record the last full frame's commands again with setup's projection rows, the light vector
    and the image bound in: the same bits as a renderer that chooses them anew."""
    scene = make_scene("torus.obj", "bricks.png", size=(48, 40), method=method, render={"samples": samples})
    frames = [scene.with_(eye=e, to_light=L) for e, L in zip(EYES, LIGHTS)]
    expected = [fresh(renderer, s) for s in frames]
    r = clbump.Renderer(renderer.rt, reuse_visibility=False)
    r.render(scene)
    for i, (s, want) in enumerate(zip(frames, expected)):
        if i == 2:  # from here on no stage is called: the commands are replayed
            for stage in ("setup", "bin_triangles", "rasterize", "shift_coords", "tangent_lights", "emboss_passes",
                          "shade_blinn", "shade_normalmap"):
                monkeypatch.setattr(pipeline, stage, None)
        image, rep = r.render(s)
        assert not rep.reused_visibility
        assert image.tobytes() == want.tobytes(), (method, i)
        assert np.isfinite(image).all() and (image > s.background).mean() > 0.02
    # the views differ: the new projection reached setup
    assert all(np.abs(a - b).max() > 0.05 for a, b in zip(expected, expected[1:]))


def test_grown_bins_choose_the_full_frame_commands_anew(renderer):
    """A frame that overflows the bins grows them (Renderer.render) and draws again: the
    recorded commands hold the old bins, so that frame must choose its commands anew."""
    scene = make_scene("plane.obj", "bricks.png", size=(64, 64), method="blinn", camera={"eye": [0.0, 0.0, 8.0]})
    r = clbump.Renderer(renderer.rt, reuse_visibility=False)
    _, rep = r.render(scene)
    frame = r.frame_for(r.mesh_for(scene, True), 64, 64)
    fitted = rep.tile_pairs
    frame.grow_bins(renderer.rt, fitted)  # just enough for this view
    scene = scene.with_(method="emboss")  # another method: its commands are recorded with these bins
    image, _ = r.render(scene)
    assert image.tobytes() == fresh(renderer, scene).tobytes()
    near = scene.with_(eye=(0.0, 0.0, 2.0))  # more tiles: it overflows the bins
    image, rep = r.render(near)
    assert rep.tile_pairs > fitted and frame.bin_capacity >= rep.tile_pairs  # (grown)
    assert image.tobytes() == fresh(renderer, near).tobytes()


def test_light_only_frames_after_the_camera_moved_replay(renderer, monkeypatch):
    """The light-only plan holds no camera: once a moved camera's visibility is drawn, its
    light-only frames replay the plan recorded at the camera before, with the same bits as a
    renderer that chooses the commands anew."""
    scene = make_scene("torus.obj", "bricks.png", size=(48, 40), method="emboss", camera={"eye": [0.0, 3.0, 3.0]})
    moved = scene.with_(eye=(2.0, 1.0, 3.0))
    r = clbump.Renderer(renderer.rt)
    r.render(scene)
    r.render(scene.with_(to_light=LIGHTS[1]))  # records the light-only plan
    r.render(moved)  # a full frame: the moved camera's visibility
    expected = fresh(renderer, moved.with_(to_light=LIGHTS[2]))
    before = fresh(renderer, scene.with_(to_light=LIGHTS[2]))
    for stage in ("shift_coords", "emboss_passes"):
        monkeypatch.setattr(pipeline, stage, None)  # calling one fails: the commands are replayed
    image, rep = r.render(moved.with_(to_light=LIGHTS[2]))
    assert rep.reused_visibility
    assert image.tobytes() == expected.tobytes()
    assert np.abs(image - before).max() > 0.05  # the moved view, not the view before


@pytest.mark.parametrize("method", ["blinn", "emboss", "normalmap"])
def test_replays_of_renderers_sharing_kernels_keep_their_own_arguments(renderer, method):
    """Renderers on one runtime share its kernels, whose arguments stay set between enqueues:
    frames of two renderers' plans, interleaved with a full frame of a third, must each give
    the bits of a frame chosen anew, with their own buffers, light and image (a replay that set
    only the arguments it changes, trusting the kernel's others to be its own, fails here)."""
    scenes = [make_scene("torus.obj", "bricks.png", size=(48, 40), method=method, camera={"eye": [0.0, 3.0, 3.0]}),
              make_scene("torus.obj", "bricks.png", size=(48, 40), method=method, camera={"eye": [0.0, -3.0, 3.0]})]
    lit = [[s.with_(to_light=L) for L in LIGHTS] for s in scenes]
    expected = [[fresh(renderer, s) for s in row] for row in lit]
    a, b, other = (clbump.Renderer(renderer.rt) for _ in range(3))
    a.render(scenes[0])  # their visibility buffers
    b.render(scenes[1])
    for i in range(len(LIGHTS)):
        for r, row, want in ((a, lit[0], expected[0]), (b, lit[1], expected[1])):
            image, rep = r.render(row[i])
            assert rep.reused_visibility
            assert image.tobytes() == want[i].tobytes(), (method, i, r is a)
        if i == 1:  # the same kernels enqueued by a frame that is not a replay
            other.render(scenes[1].with_(to_light=LIGHTS[3], eye=(0.5, -3.0, 3.0)))
    # and within one renderer, frames of a plan replayed again after the other's
    c = clbump.Renderer(renderer.rt)
    for i in range(len(LIGHTS)):
        for k in (0, 1):
            c.render(scenes[k])  # a full frame, then light-only frames of that camera
            for j in (i, (i + 1) % len(LIGHTS)):
                image, rep = c.render(lit[k][j])
                assert image.tobytes() == expected[k][j].tobytes(), (method, i, k, j)
