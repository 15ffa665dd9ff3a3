"""Every real mesh in ../shared/meshes: rendered finitely and right, or refused, per mesh.

Each mesh is rendered with blinn under a procedural brick bump (1 % of its
bounding radius) at 48x48, framed by its bounding sphere, and compared with the
float64 reference. What is expected of each, and why, is in EXPECT.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

import clbump
from clbump.camera import frame_sphere
from conftest import compare_with_reference, mesh_file

REFUSE = "zero UV area"
# file -> (outcome, degenerate-UV triangles (None: at least the faces without vt), why)
EXPECT = {
    "spot/spot_quadrangulated.obj": ("render", 0, "quads fanned; a mirrored UV island"),
    "spot/spot_triangulated.obj": ("render", 0, "mirrored UV island, no MTL"),
    "blub/blub_control_mesh.obj": ("render", 0, "triangles, quads and pentagons (fans)"),
    "blub/blub_quadrangulated.obj": ("render", 0, "quads"),
    "blub/blub_triangulated.obj": ("render", 0, "clean"),
    "bob/bob_tri.obj": ("render", 0, "genus 1"),
    "suzanne/suzanne.obj": ("render", 0, "open, per-face normals"),
    "teapot_mcguire/teapot.obj": ("render", 0, "large coordinates, valence-48 poles"),
    "cube_mcguire/cube.obj": ("render", 0, "negative OBJ indices"),
    "cube_cross_uv/cube_with_uv.obj": ("render", 0, "no normals: computed, shared across seams"),
    "rounded_cube_blender/rounded_cube.obj": ("render", 0, "clean"),
    "icosphere_uv/sphere-ico.obj": ("render", 0, "all UVs mirrored"),
    "ico4uv/ico4uv.obj": ("render", 0, "all UVs mirrored, off-origin"),
    "capsule_poles/capsule.obj": ("render", 0, "zero-area pole triangles"),
    "fuze/fuze.obj": ("render", 0, "space in the texture's name, tiny mesh"),
    "tube/tube.obj": ("render", 28, "28 zero-UV-area triangles shaded unbumped; MTL missing"),
    "tetrahedron/textured_tetrahedron.obj": ("render", 0, "minimal"),
    "chair_mixed_uv/chair_model.obj": ("render", None, "faces without vt: their UVs are (0, 0), unbumped"),
    "quadknot/quadknot.obj": ("refuse", 2880, "3 vt on a line: no triangle has UV area"),
    "robot_palette_uv/robot.obj": ("refuse", 1248, "palette UVs: no triangle has UV area"),
}


def scene_for(path: str, mesh: clbump.Mesh, size: int = 48):
    c, r = mesh.bounding_sphere()
    eye, target = frame_sphere(c, r, 40.0, size, size, direction=(0.3, 0.4, 1.0))
    return clbump.scene_from_dict(
        {"mesh": {"path": path}, "bump": {"path": mesh_file("bricks.png"), "scale": 0.01 * r},
         "camera": {"eye": list(eye), "target": list(target), "width": size, "height": size},
         "render": {"method": "blinn"}}, path, "/")


def test_every_shared_mesh_is_listed(shared_dir):
    on_disk = {os.path.relpath(os.path.join(d, f), os.path.join(shared_dir, "meshes"))
               for d, _, files in os.walk(os.path.join(shared_dir, "meshes")) for f in files if f.endswith(".obj")}
    assert on_disk == set(EXPECT)


@pytest.mark.parametrize("name", list(EXPECT))
def test_shared_mesh(shared_dir, renderer, name):
    outcome, degenerate, why = EXPECT[name]
    path = os.path.join(shared_dir, "meshes", name)
    mesh = clbump.load_mesh(path)
    scene = scene_for(path, mesh)
    if outcome == "refuse":
        with pytest.raises(clbump.InputError, match=REFUSE) as info:
            renderer.render(scene, mesh=mesh)
        assert path in str(info.value)
        # without a bump map it is an ordinary Lambert render
        img, report = renderer.render(scene.with_(bump=None), mesh=mesh)
        assert np.all(np.isfinite(img)) and img.max() > 0
        assert report.degenerate_uv == degenerate
        return
    img, ref, report, max_diff, differ = compare_with_reference(renderer, scene, mesh=mesh)
    assert np.all(np.isfinite(img)) and 0 <= img.min() and img.max() <= 1
    assert report.drawn + report.clipped > 0 and img.max() > 0, why
    if degenerate is None:
        without_vt = int(mesh.notes[0].split()[0])
        assert report.degenerate_uv >= without_vt > 0
    else:
        assert report.degenerate_uv == degenerate, why
    assert max_diff <= 1e-3, f"{name}: {max_diff}"
    if name.startswith("chair"):
        # A polygon soup whose faces come in coincident pairs of opposite winding: the
        # two are at the same depth, so which one wins is decided by rounding in either
        # renderer (z-fighting in the input). Everything else must agree.
        return
    assert differ <= 0.005, f"{name}: {differ:.2%} of covered pixels differ in coverage"


def test_mtl_bump_map_is_used(shared_dir, tmp_path):
    """A bump map named by the MTL (map_bump) is found; the mesh is not copied: a
    small OBJ in tmp points at the shared cube's bump.mtl."""
    cube = os.path.join(shared_dir, "meshes", "cube_mcguire")
    obj = tmp_path / "cube.obj"
    text = open(os.path.join(cube, "cube.obj")).read()
    lines = [ln for ln in text.splitlines() if not ln.startswith("mtllib")]
    obj.write_text(f"mtllib {os.path.join(cube, 'bump.mtl')}\n" + "\n".join(lines) + "\n")
    mesh = clbump.load_mesh(str(obj))
    assert mesh.bump_path == os.path.join(cube, "bump.png")
    assert clbump.load_height_map(mesh.bump_path).shape == (256, 256)


def test_fuze_texture_name_with_space_is_not_a_bump(shared_dir):
    mesh = clbump.load_mesh(os.path.join(shared_dir, "meshes", "fuze", "fuze.obj"))
    assert mesh.bump_path is None  # its MTL has only map_Kd "fuze uv.jpg"


@pytest.mark.parametrize("name", [n for n, e in EXPECT.items() if e[0] == "render"])
def test_shared_mesh_same_bits_at_both_lane_counts(shared_dir, renderer, name):
    """The 8-lane and one-lane shading builds (clbump.h, "runs") agree bit for bit on every
    real mesh and method, hard cases included (at 64x64, whatever each would choose)."""
    path = os.path.join(shared_dir, "meshes", name)
    mesh = clbump.load_mesh(path)
    for method in ("blinn", "emboss", "normalmap"):
        scene = scene_for(path, mesh, size=64).with_(method=method)
        wide, report = clbump.Renderer(renderer.rt, lanes=8).render(scene, mesh=mesh)
        narrow, _ = clbump.Renderer(renderer.rt, lanes=1).render(scene, mesh=mesh)
        assert report.drawn > 0 and np.isfinite(wide).all()
        assert wide.tobytes() == narrow.tobytes(), method


# the meshes whose clusters of back faces (pipeline.culls_back_clusters) setup leaves out in at
# least one of the views below (the others are too coarse: their clusters' normals spread too far)
CLUSTERS_LEFT_OUT = {"spot/spot_quadrangulated.obj", "spot/spot_triangulated.obj", "blub/blub_quadrangulated.obj",
                     "blub/blub_triangulated.obj", "bob/bob_tri.obj", "teapot_mcguire/teapot.obj",
                     "ico4uv/ico4uv.obj", "capsule_poles/capsule.obj", "fuze/fuze.obj"}


@pytest.mark.parametrize("name", [n for n, e in EXPECT.items() if e[0] == "render"])
def test_shared_mesh_same_bits_with_back_faces_left_out(shared_dir, renderer, monkeypatch, name):
    """At two image pixels a triangle (at least 16 x 16), where setup draws the small triangles
    (forced for the tiniest meshes), defers the back faces and leaves out clusters of them: the
    same bits and counts as drawing every triangle at once, on every real mesh from three sides
    (the capsule's zero-area pole triangles among them, counted culled either way)."""
    from clbump import pipeline

    monkeypatch.setattr(pipeline, "SMALL_IN_SETUP_MAX_PIXELS_PER_TRIANGLE", 10 ** 9)
    path = os.path.join(shared_dir, "meshes", name)
    mesh = clbump.load_mesh(path)
    size = max(16, int(np.sqrt(2 * mesh.n_faces)))
    c, r = mesh.bounding_sphere()
    left_out = 0
    for direction in ((0.3, 0.4, 1.0), (-1.0, 0.2, -0.5), (0.0, -1.0, 0.1)):
        eye, target = frame_sphere(c, r, 40.0, size, size, direction=direction)
        scene = scene_for(path, mesh).with_(width=size, height=size, eye=tuple(eye), target=tuple(target))
        out = []
        for on in (False, True):  # (on last: the checks below read the rule)
            monkeypatch.setattr(pipeline, "DEFER_BACK_FACES", on)
            monkeypatch.setattr(pipeline, "CULL_BACK_CLUSTERS", on)
            r_ = clbump.Renderer(renderer.rt, reuse_visibility=False)
            out.append((r_,) + r_.render(scene, mesh=mesh))
        (_, at_once, rep_at_once), (rc, left, rep) = out
        assert left.tobytes() == at_once.tobytes(), direction
        assert (rep.drawn, rep.clipped, rep.culled) == (rep_at_once.drawn, rep_at_once.clipped, rep_at_once.culled)
        frame = rc.frame_for(rc.device_mesh(mesh, False), size, size)
        assert frame.small_drawn_by_setup(1) and pipeline.culls_back_clusters(frame, 1)
        records = np.empty((-(-mesh.n_faces // pipeline.CLUSTER_TRIANGLES), 4), np.int32)
        rc.rt.cl.enqueue_copy(rc.rt.queue, records, frame.buffers["clusters"]).wait()
        left_out += int((records[:, 0] != 0).sum())
    assert (left_out > 0) == (name in CLUSTERS_LEFT_OUT), left_out
