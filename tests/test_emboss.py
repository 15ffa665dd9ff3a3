"""emboss: tangent frames, the render-shift-subtract passes, and how close they get to Blinn."""

from __future__ import annotations

import os

import numpy as np
import pytest

import clbump
from clbump import pipeline, reference, shapes
from clbump.compare import compare_images
from conftest import make_scene, mesh_file


def mirrored(mesh: clbump.Mesh, axis: int = 0) -> clbump.Mesh:
    """The mesh with the upper half of its u (axis 0) or v range mirrored: u -> 1 - u."""
    uv = mesh.uvs.copy()
    upper = uv[:, axis] > 0.5
    uv[upper, axis] = 1.0 - uv[upper, axis]
    return clbump.Mesh(mesh.positions, mesh.normals, uv, mesh.faces, source=mesh.source + " mirrored")


def frame_meshes():
    yield "cylinder", clbump.load_mesh(mesh_file("cylinder.obj"))
    yield "sphere", clbump.load_mesh(mesh_file("sphere.obj"))
    yield "torus", clbump.load_mesh(mesh_file("torus.obj"))
    yield "plane16", clbump.load_mesh(mesh_file("plane16.obj"))
    yield "plane16-mirrored", mirrored(clbump.load_mesh(mesh_file("plane16.obj")))
    yield "cylinder-mirrored", mirrored(shapes.cylinder(segments=63, rings=4))
    yield "capsule-like-poles", shapes.subdivide(shapes.uv_sphere(1.0, 16, 8), 1)


@pytest.mark.parametrize("name,mesh", list(frame_meshes()), ids=lambda x: x if isinstance(x, str) else "")
def test_tangent_frames_match_float64(renderer, name, mesh):
    rt = renderer.rt
    dm = renderer.device_mesh(mesh)
    frames = pipeline.tangent_frames(rt, dm)
    T, sign, B, lengths = pipeline.read_frames(rt, dm)
    Tr, Br, sr, lr, frameless = reference.tangent_frames(mesh)
    assert frames.frameless == int(frameless.sum())
    assert np.abs(T - Tr).max() <= 1e-5 and np.abs(B - Br).max() <= 1e-5
    assert np.array_equal(sign, sr)
    assert np.abs(lengths - lr).max() <= 1e-5 * max(1.0, lr.max())
    N = mesh.normals
    # orthonormal, and right-handed up to the stored sign: T x B = sign N
    for a, b in ((T, T), (B, B)):
        assert np.abs(np.einsum("ij,ij->i", a, b) - 1).max() <= 1e-5
    for a, b in ((T, B), (T, N), (B, N)):
        assert np.abs(np.einsum("ij,ij->i", a, b)).max() <= 1e-5
    assert np.abs(np.cross(T, B) - sign[:, None] * N).max() <= 1e-5
    if "mirrored" in name:
        assert (sign < 0).any() and (sign > 0).any()
    else:
        assert (sign > 0).all()


def test_tangent_frames_of_real_meshes(shared_dir, renderer):
    """Mirrored islands (spot, fuze), all-mirrored (icosphere), degenerate UVs (tube)."""
    for name in ("spot/spot_triangulated.obj", "icosphere_uv/sphere-ico.obj", "fuze/fuze.obj", "tube/tube.obj"):
        mesh = clbump.load_mesh(os.path.join(shared_dir, "meshes", name))
        dm = renderer.device_mesh(mesh)
        frames = pipeline.tangent_frames(renderer.rt, dm)
        T, sign, B, lengths = pipeline.read_frames(renderer.rt, dm)
        Tr, Br, sr, lr, frameless = reference.tangent_frames(mesh)
        # well-conditioned vertices (tangent sums that did not nearly cancel) match to 1e-5
        assert frames.frameless == int(frameless.sum()), name
        ok = ~frameless
        assert np.abs(T - Tr)[ok].max() <= 1e-5 and np.abs(B - Br)[ok].max() <= 1e-5, name
        assert np.array_equal(sign[ok], sr[ok])
        assert np.all(np.isfinite(T)) and np.all(np.isfinite(B))
        if "sphere-ico" in name:
            assert (sign < 0).all()
        if "spot" in name or "fuze" in name:
            assert (sign < 0).any() and (sign > 0).any()


def test_frameless_vertices_get_valid_frames_and_are_counted(renderer):
    # a quad whose UVs all sit on one point: every triangle UV-degenerate, every vertex frameless
    # (normalmap: it builds frames without a bump too; unbumped emboss needs none)
    quad = shapes.plane(divisions=1)
    flat = clbump.Mesh(quad.positions, quad.normals, np.full_like(quad.uvs, 0.25), quad.faces)
    scene = make_scene("plane.obj", None, size=(16, 16), method="normalmap")
    img, report = renderer.render(scene, mesh=flat)
    assert report.frameless_vertices == 4
    assert report.degenerate_uv == 2
    assert np.all(np.isfinite(img))
    T, sign, B, _ = pipeline.read_frames(renderer.rt, renderer.device_mesh(flat))
    assert np.allclose(np.einsum("ij,ij->i", T, quad.normals), 0, atol=1e-6)
    assert np.allclose(np.linalg.norm(T, axis=1), 1, atol=1e-6)


@pytest.mark.parametrize("method", ["emboss", "normalmap"])
@pytest.mark.parametrize("normalize", [False, True])
def test_opencl_matches_float64_reference(renderer, method, normalize):
    for mesh, bump, extra in [("cylinder.obj", "bricks.png", {}),
                              ("torus.obj", "bricks.png", {"camera": {"eye": [0, 3, 3]},
                                                           "light": {"type": "point", "position": [1, 2, 1]}}),
                              ("plane16.obj", "dimples.png", {"camera": {"eye": [0.4, -0.3, -3.0]},
                                                              "light": {"to_light": [0.3, 0.2, -1.0]}})]:
        scene = make_scene(mesh, bump, size=(40, 32), method=method, render={"normalize": normalize}, **extra)
        img, _ = renderer.render(scene)
        m, h = clbump.load_mesh(scene.mesh_path), clbump.load_height_map(scene.bump.path)
        ref = reference.render(scene, m, h)
        ids = renderer.triangle_ids(scene)
        tri, _ = reference.visibility(m, scene.camera, reference.sample_points(40, 32, 1))
        same = (ids == tri[0]) & (ids >= 0)
        assert same.sum() > 300
        # float32 against float64: measured 4e-7 to 5e-5 (emboss's / eps amplifies rounding);
        # the other normal-map encoding (unit normals, filtered) in either: 2.6e-3-3.1e-3 on the
        # cylinder and the torus
        assert np.abs(img - ref)[same].max() <= 2e-4, (method, mesh)


def _emboss_vs_blinn(renderer, mesh_name, texture, shift=1.0, size=512, **tables):
    scene = make_scene(mesh_name, texture, size=(size, size), method="emboss", render={"shift": shift}, **tables)
    e, _ = renderer.render(scene)
    b, _ = renderer.render(scene.with_(method="blinn"))
    return e, b, scene


@pytest.mark.parametrize("mesh", ["cylinder.obj", "sphere.obj"])
def test_error_falls_as_the_shift_shrinks(renderer, mesh):
    errors = [compare_images(*_emboss_vs_blinn(renderer, mesh, "bricks.png", s, size=256)[:2])["mean_abs"]
              for s in (4.0, 2.0, 1.0)]
    assert errors[0] > errors[1] > errors[2], errors


def test_small_bumps_agree_within_what_gouraud_explains(renderer):
    """As scale -> 0 emboss -> Gouraud diffuse and blinn -> per-pixel Lambert; the gap left
    is Gouraud vs per-pixel diffuse (measured at scale 0: mean 2e-4, max 8e-4 on the
    cylinder at 256x256), and the rest shrinks in proportion to the scale."""
    def gap(bump, scale):
        e, b, _ = _emboss_vs_blinn(renderer, "cylinder.obj", bump, size=256, bump={"scale": scale})
        return float(np.abs(e - b).mean())

    gouraud = gap("dimples.png", 0.0)
    assert 5e-5 < gouraud < 1e-3  # Gouraud vs per-pixel is a real, small difference
    assert gap("dimples.png", 0.0005) <= 1.1 * gouraud
    excess = [gap("bricks.png", s) - gouraud for s in (0.002, 0.001, 0.0005)]
    assert excess[0] > 0 and excess[1] <= 0.6 * excess[0] and excess[2] <= 0.6 * excess[1], excess


BRICKS, SMOOTH = "bricks.png", "dimples.png"
CASES = [(m, t) for m in ("cylinder.obj", "plane.obj", "sphere.obj") for t in (BRICKS, SMOOTH)]


@pytest.mark.parametrize("mesh,texture", CASES)
def test_accuracy_at_least_the_seed_recipe_on_mesa(renderer, mesh, texture):
    """The seed's own recipe in legacy GL on Mesa: SSIM ~0.92 on bricks, ~0.996 on
    smooth dimples, at 512x512 and shift 1. We require >= 0.90 and >= 0.99."""
    e, b, _ = _emboss_vs_blinn(renderer, mesh, texture)
    ssim = compare_images(e, b)["ssim"]
    assert ssim >= (0.90 if texture == BRICKS else 0.99), (mesh, texture, ssim)


@pytest.mark.parametrize("mesh", ["cylinder.obj", "plane.obj", "sphere.obj"])
def test_normalize_raises_ssim_on_bricks(renderer, mesh):
    e, b, scene = _emboss_vs_blinn(renderer, mesh, BRICKS)
    n, report = renderer.render(scene.with_(normalize=True))
    plain, normalized = compare_images(e, b)["ssim"], compare_images(n, b)["ssim"]
    assert normalized > plain + 0.01, (plain, normalized)
    assert len(report.passes) == 5 and "1/|N'|" in report.passes[3]


@pytest.mark.parametrize("side", ["-x", "+x", "-y", "+y"])
def test_emboss_sign_on_a_ramp(renderer, side):
    """h rises along +u (= +x) or +v (= +y): the surface faces away from the rise, so a
    light on the opposite side brightens it and a light on the rising side darkens it."""
    axis = side[1]
    ramp = "ramp_u.png" if axis == "x" else "ramp_v.png"
    d = {"x": [1.0, 0.0], "y": [0.0, 1.0]}[axis]
    s = -1.0 if side[0] == "-" else 1.0
    L = [s * d[0], s * d[1], 1.0]
    scene = make_scene("plane.obj", ramp, size=(64, 64), method="emboss", bump={"scale": 0.3, "wrap": "clamp"},
                       light={"to_light": L}, camera={"eye": [0, 0, 2.5]})
    bumped, _ = renderer.render(scene)
    flat, _ = renderer.render(scene.with_(bump=None))
    blinn, _ = renderer.render(scene.with_(method="blinn"))
    inner = np.s_[16:48, 16:48]
    change = float((bumped - flat)[inner].mean())
    expected = float((blinn - flat)[inner].mean())
    assert abs(change) > 0.05
    assert np.sign(change) == np.sign(expected) == (1.0 if s < 0 else -1.0)
    assert abs(change - expected) < 0.2 * abs(expected)


@pytest.mark.parametrize("normalize", [False, True])
@pytest.mark.parametrize("samples", [1, 2])
def test_fused_passes_give_the_same_bits_as_separate_passes(renderer, normalize, samples):
    scene = make_scene("torus.obj", "bricks.png", size=(64, 48), method="emboss", camera={"eye": [0, 3, 3]},
                       light={"type": "point", "position": [1.0, 2.0, 0.5]},
                       render={"samples": samples, "normalize": normalize})
    fused, rf = renderer.render(scene)
    separate, rs = clbump.Renderer(renderer.rt, fused=False).render(scene)
    assert fused.tobytes() == separate.tobytes()
    assert [p.replace(" (fused)", "") for p in rf.passes] == rs.passes


@pytest.mark.parametrize("method, vertex_stage, pass_stage",
                         [("emboss", "shift", "passes (fused)"), ("normalmap", "light", "shade")])
def test_a_supersampled_frame_lights_its_vertices_once(renderer, monkeypatch, method, vertex_stage, pass_stage):
    """The per-vertex light (emboss's shifts, normalmap's tangent-space light) does not depend
    on the sample offset: one kernel a frame, then one pass per offset, all reading it; the
    same bits as with the per-vertex kernel run again before every offset's pass."""
    scene = make_scene("torus.obj", "bricks.png", size=(48, 32), method=method, camera={"eye": [0, 3, 3]},
                       render={"samples": 3})
    image, rep = clbump.Renderer(renderer.rt, reuse_visibility=False).render(scene)
    assert len(rep.events.by_stage[vertex_stage]) == 1
    assert len(rep.events.by_stage[pass_stage]) == 9
    assert (image > scene.background).mean() > 0.2 and np.isfinite(image).all()
    # the per-vertex kernel moved from the frame to every offset's pass
    shading, vertex = ("emboss_passes", "shift_coords") if method == "emboss" else ("shade_normalmap",
                                                                                     "tangent_lights")
    per_frame, per_offset = getattr(pipeline, vertex), getattr(pipeline, shading)

    def light_then_pass(rt, scene, dm, tex, frame, _, offset, out, weight, ev, *fused):
        lv = pipeline.light_vector(scene, dm)
        light = (per_frame(rt, scene, dm, tex, frame, lv, ev) if method == "emboss"
                 else per_frame(rt, scene, dm, frame, lv, ev))
        return per_offset(rt, scene, dm, tex, frame, light, offset, out, weight, ev, *fused)

    monkeypatch.setattr(pipeline, vertex, lambda *args: None)
    monkeypatch.setattr(pipeline, shading, light_then_pass)
    again, rep = clbump.Renderer(renderer.rt, reuse_visibility=False).render(scene)
    assert len(rep.events.by_stage[vertex_stage]) == 9
    assert again.tobytes() == image.tobytes()


def test_emboss_is_bitwise_repeatable(renderer):
    scene = make_scene("torus.obj", "bricks.png", size=(96, 96), method="emboss",
                       camera={"eye": [0, 3, 3]}, render={"samples": 2, "normalize": True})
    a, _ = renderer.render(scene)
    b, _ = clbump.Renderer().render(scene)  # frames rebuilt: the atomics run in another order
    assert a.tobytes() == b.tobytes()


def test_only_what_the_scene_needs_is_built(renderer):
    fresh = clbump.Renderer(renderer.rt)
    blinn = make_scene("sphere.obj", None, size=(32, 32))
    fresh.render(blinn)
    (dm,) = fresh._meshes.values()
    (frame,) = dm.extras["frame_buffers"].values()
    assert "accum" not in frame.buffers and "supersample" not in frame.buffers
    assert "frames" not in dm.extras  # no tangent frames for blinn
    emboss = make_scene("sphere.obj", None, size=(32, 32), method="emboss")
    _, report = fresh.render(emboss)
    assert report.passes == ["Gouraud diffuse L_z [accum +] (fused)", "return (fused)"]  # no height: no bump passes
    _, report = fresh.render(make_scene("sphere.obj", "dimples.png", size=(32, 32), method="emboss"))
    assert len(report.passes) == 4
    assert "accum" not in frame.buffers  # the fused passes accumulate in registers
    separate = clbump.Renderer(renderer.rt, fused=False)
    _, report = separate.render(make_scene("sphere.obj", "dimples.png", size=(32, 32), method="emboss"))
    assert [k for k in report.stage_ms if k.startswith("pass")] == ["pass1 height", "pass2 shifted", "pass3 diffuse"]
    (dm,) = separate._meshes.values()
    (frame,) = dm.extras["frame_buffers"].values()
    assert "accum" in frame.buffers
    names = {key for key in renderer.rt._programs}
    assert ("shade.cl", ()) in names or any(k[0] == "shade.cl" and "-DHAS_BUMP" not in k[1] for k in names)


def test_default_scene_is_emboss(renderer):
    scene = clbump.load_scene(clbump.default_scene_path())
    assert scene.method == "emboss" and scene.bump is not None
    img, report = renderer.render(scene.with_(width=128, height=128))
    assert report.passes[0].startswith("height") and report.frameless_vertices == 0
    assert np.all(np.isfinite(img)) and img.max() > 0.3


def test_switching_to_blinn_adds_derivatives_to_the_same_mesh(renderer):
    """P_u, P_v go up onto the mesh already on the device: its tangent frames and frame
    buffers stay, and each method's image is what a fresh renderer makes."""
    scene = make_scene("torus.obj", "bricks.png", size=(40, 32), method="emboss", camera={"eye": [0, 3, 3]})
    r = clbump.Renderer(renderer.rt)
    emboss, _ = r.render(scene)
    (dm,) = r._meshes.values()
    assert dm.tri_derivs is None and "frames" in dm.extras
    blinn, _ = r.render(scene.with_(method="blinn"))
    assert list(r._meshes.values()) == [dm] and dm.tri_derivs is not None and "frames" in dm.extras
    assert blinn.tobytes() == clbump.Renderer(renderer.rt).render(scene.with_(method="blinn"))[0].tobytes()
    assert emboss.tobytes() == r.render(scene)[0].tobytes()


@pytest.mark.parametrize("corners", [False, True], ids=["per-vertex pass", "light at the corners"])
def test_unbumped_emboss_builds_no_tangent_frames(monkeypatch, corners):
    """Emboss without a bump runs its Gouraud pass alone, which reads only L_z = N . L of each
    vertex: no tangent frames are built (neither of their kernels is asked for), the report
    counts no frameless vertices, and the image is the same bits as with the frames built."""
    if corners:  # the gathered build computing the light at the corners, as on a dense mesh
        monkeypatch.setattr(pipeline, "LIGHT_AT_CORNERS_MIN_VERTICES_PER_PIXEL", 0)
    lanes = "gather" if corners else None
    scene = make_scene("torus.obj", None, size=(48, 40), method="emboss")
    asked = []
    r = clbump.Renderer(lanes=lanes)
    kernel = r.rt.kernel
    monkeypatch.setattr(r.rt, "kernel", lambda name, entry, defines=None: (asked.append(entry),
                                                                           kernel(name, entry, defines))[1])
    image, report = r.render(scene)
    assert report.passes == ["Gouraud diffuse L_z [accum +] (fused)", "return (fused)"]
    assert report.frameless_vertices is None
    assert "triangle_tangents" not in asked and "vertex_frames" not in asked
    assert ("shift_coords" in asked) != corners
    monkeypatch.setattr(pipeline, "emboss_frames", lambda rt, scene, dm, tex: pipeline.tangent_frames(rt, dm))
    framed, framed_report = clbump.Renderer(lanes=lanes).render(scene)
    assert framed_report.frameless_vertices == 0
    assert np.array_equal(image, framed) and image.max() > 0.3
