"""Hard cases: degenerate and awkward geometry, cameras, lights and height maps.

Every picture must be finite and within [0, 1]; blinn must still match the float64
reference (``clbump.reference``: max |diff| <= 1e-3 on pixels where both see the same
triangle, coverage differing on <= 0.5 % of the covered pixels), and so must emboss and
normalmap against their own float64 references; the report must count degenerate-UV
triangles and frameless vertices exactly. The awkward meshes come from
``meshes/hard_cases.py`` (``clbump.meshes.hard_cases``), made in memory.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from PIL import Image

import clbump
from clbump import camera, pipeline, reference, shapes
from clbump.compare import compare_images
from clbump.scene import Bump
from conftest import compare_with_reference, load_hard_cases, make_scene, mesh_file




hc = load_hard_cases()

METHODS = ["blinn", "emboss", "normalmap"]
TOL = 1e-3          # the suite's same-triangle tolerance against the float64 reference
COVERAGE = 0.005    # the suite's coverage tolerance

@pytest.fixture(scope="module")
def dimples():
    return clbump.load_height_map(mesh_file("dimples.png"))


@pytest.fixture(scope="module")
def bricks():
    return clbump.load_height_map(mesh_file("bricks.png"))


def check_image(img, scene=None):
    assert img.dtype == np.float32
    assert np.all(np.isfinite(img)), "NaN or Inf in the image"
    assert img.min() >= 0.0 and img.max() <= 1.0, (img.min(), img.max())
    if scene is not None:
        assert img.shape == (scene.camera.height, scene.camera.width)


def check_counts(report):
    assert report.drawn + report.clipped + report.culled == report.triangles
    assert min(report.drawn, report.clipped, report.culled) >= 0


def against_reference(renderer, scene, mesh, h):
    """The method's OpenCL image against its float64 reference: (img, report, max |diff| on
    same-triangle pixels, fraction of covered pixels whose triangle differs)."""
    if scene.method == "blinn":
        img, _, report, max_diff, differ = compare_with_reference(renderer, scene, mesh=mesh, h=h)
    else:
        img, report = renderer.render(scene, mesh=mesh, height_map=h)
        ref = reference.render(scene, mesh, h)
        ids = renderer.triangle_ids(scene, mesh=mesh)
        tri, _ = reference.visibility(mesh, scene.camera,
                                      reference.sample_points(scene.camera.width, scene.camera.height, 1))
        tri = tri[0]
        same = (ids == tri) & (ids >= 0)
        covered = (ids >= 0) | (tri >= 0)
        differ = float((covered & (ids != tri)).sum()) / max(1, int(covered.sum()))
        max_diff = float(np.abs(img - ref)[same].max()) if same.any() else 0.0
    check_image(img, scene)
    check_counts(report)
    return img, report, max_diff, differ


def assert_matches_reference(renderer, scene, mesh, h, min_covered=100):
    img, report, max_diff, differ = against_reference(renderer, scene, mesh, h)
    assert (report.drawn + report.clipped) > 0
    assert max_diff <= TOL, f"{scene.method}: max |OpenCL - float64| {max_diff} on same-triangle pixels"
    assert differ <= COVERAGE, f"{scene.method}: {differ:.2%} of covered pixels differ in coverage"
    ids = renderer.triangle_ids(scene, mesh=mesh)
    assert (ids >= 0).sum() >= min_covered
    return img, report


def flat(scene):
    """The same scene with bump scale 0 (the height map still bound)."""
    return scene.with_(bump=Bump(scene.bump.path, 0.0, scene.bump.wrap))


def tri_mask(ids, faces_mask):
    return (ids >= 0) & faces_mask[np.maximum(ids, 0)]


# ---------------------------------------------------------------- mirrored UVs

MIRRORS = {
    # name: (unmirrored, mirrored, camera, light); both halves in view and lit
    "plane": (lambda: shapes.plane(divisions=8), lambda: hc.mirrored_plane(8),
              {"eye": [0.3, 0.2, 3.0]}, {"to_light": [1.0, 1.0, 1.0]}),
    "cylinder": (lambda: shapes.cylinder(segments=64, rings=4), lambda: hc.mirrored_cylinder(64, 4),
                 {"eye": [0.0, 0.5, -4.0]}, {"to_light": [0.0, -0.5, -1.0]}),
}


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", list(MIRRORS))
def test_mirrored_uvs_equal_a_mirrored_height_map(renderer, name, method):
    """u -> 1 - u on the upper half of the UVs equals, there, the unmirrored mesh with
    np.fliplr(h) (the bilinear of fliplr(h) at u is h at 1 - u, exactly), and on the lower half
    the unmirrored mesh with h itself. The geometry is the same, so the same triangle covers
    every pixel: on the lower half every input of the pixel is the same, and the pixel is
    bitwise equal; on the upper half UV interpolation and texel fractions round differently
    (1 - u vs u), so equal within float32 noise. With sigma = -1 (blinn), or the tangent
    frame's sign (emboss, normalmap), the bump goes the right way on both halves.
    Emboss and normalmap are compared away from the mirror line, whose vertices are
    frameless (their unit P_u from the two halves cancel) and counted."""
    make_plain, make_mirrored, cam, light = MIRRORS[name]
    plain, mirrored = make_plain(), make_mirrored()
    h = hc.asymmetric_heights()
    assert np.abs(h - np.fliplr(h)).max() > 0.5  # a map that shows a mirrored lookup
    scene = make_scene("plane.obj", "bricks.png", size=(64, 64), method=method, camera=cam, light=light,
                       bump={"scale": 0.05})
    a, rep = renderer.render(scene, mesh=mirrored, height_map=h)
    check_image(a, scene)
    b, _ = renderer.render(scene, mesh=plain, height_map=np.fliplr(h))
    c, _ = renderer.render(scene, mesh=plain, height_map=h)
    ids = renderer.triangle_ids(scene, mesh=plain)
    assert np.array_equal(ids, renderer.triangle_ids(scene, mesh=mirrored))
    upper = hc.upper_half_faces(plain)
    _, _, _, _, frameless = reference.tangent_frames(mirrored)
    if method == "blinn":
        assert rep.frameless_vertices is None
        near_line = np.zeros(len(upper), bool)
    else:
        # the interior of the mirror line: divisions - 1 (plane) or rings - 1 (cylinder) vertices
        assert rep.frameless_vertices == int(frameless.sum()) == {"plane": 7, "cylinder": 3}[name]
        near_line = frameless[plain.faces].any(axis=1)
    up, low = tri_mask(ids, upper & ~near_line), tri_mask(ids, ~upper & ~near_line)
    assert up.sum() > 500 and low.sum() > 500
    assert np.abs(a - b)[up].max() <= 1e-4
    assert np.array_equal(a[low], c[low])
    assert np.abs(a - c)[up].max() > 0.05  # the mirroring does change the upper half


@pytest.mark.parametrize("name", list(MIRRORS))
def test_mirrored_uvs_bump_direction_of_every_method(renderer, name):
    """The sign of (method - flat) agrees with (blinn - flat) on both halves of the mirrored mesh
    (a bump term of the wrong sign on a half would agree on far fewer than half its pixels)."""
    _, make_mirrored, cam, light = MIRRORS[name]
    mirrored, plain = make_mirrored(), MIRRORS[name][0]()
    h = hc.asymmetric_heights()
    scene = make_scene("plane.obj", "bricks.png", size=(64, 64), camera=cam, light=light, bump={"scale": 0.05})
    blinn, _ = renderer.render(scene, mesh=mirrored, height_map=h)
    blinn0, _ = renderer.render(flat(scene), mesh=mirrored, height_map=h)
    ids = renderer.triangle_ids(scene, mesh=mirrored)
    upper = hc.upper_half_faces(plain)
    strong = np.abs(blinn - blinn0) > 0.02
    for method in ("emboss", "normalmap"):
        s = scene.with_(method=method)
        e, _ = renderer.render(s, mesh=mirrored, height_map=h)
        e0, _ = renderer.render(flat(s), mesh=mirrored, height_map=h)
        for half, faces in (("upper", upper), ("lower", ~upper)):
            sel = tri_mask(ids, faces) & strong
            assert sel.sum() > 50, (method, half)
            agree = float(np.mean(np.sign(e - e0)[sel] == np.sign(blinn - blinn0)[sel]))
            assert agree >= 0.85, (name, method, half, agree)


@pytest.mark.parametrize("name", list(MIRRORS))
def test_mirrored_uvs_match_the_reference(renderer, name, dimples):
    _, make_mirrored, cam, light = MIRRORS[name]
    for method in METHODS:
        scene = make_scene("plane.obj", "dimples.png", size=(48, 48), method=method, camera=cam, light=light,
                           bump={"scale": 0.05})
        assert_matches_reference(renderer, scene, make_mirrored(), dimples)


# ---------------------------------------------------------------- degenerate triangles

@pytest.mark.parametrize("method", METHODS)
def test_degenerate_triangles_are_counted_and_shaded_unbumped(renderer, method, dimples):
    """Zero UV area, zero 3D area, a repeated vertex (a, a, b), a point triangle
    (hard_cases.degenerate_plane documents each): counted exactly, finite, and the visible
    zero-UV-area triangles shaded as without bump."""
    mesh = hc.degenerate_plane()
    counts = hc.DEGENERATE_PLANE_COUNTS
    scene = make_scene("plane.obj", "dimples.png", size=(48, 48), method=method,
                       camera={"eye": [0.3, 0.2, 3.0]}, bump={"scale": 0.05})
    img, report = assert_matches_reference(renderer, scene, mesh, dimples)
    assert report.triangles == counts["triangles"]
    assert report.degenerate_uv == counts["degenerate_uv"]
    assert report.frameless_vertices == (None if method == "blinn" else counts["frameless_vertices"])
    assert report.culled >= 3  # (0, 0, 1), (a, a, b) and the point have no area on screen
    ids = renderer.triangle_ids(scene, mesh=mesh)
    zero_uv = np.isin(ids, [34, 35])
    assert zero_uv.sum() > 20  # the visible zero-UV-area triangles
    plain, _ = renderer.render(flat(scene), mesh=mesh, height_map=dimples)
    assert np.abs(img - plain)[zero_uv].max() <= 1e-6
    bumped = tri_mask(ids, np.arange(mesh.n_faces) < 32)
    assert np.abs(img - plain)[bumped].max() > 0.02  # the regular triangles are bumped


POLES = {
    # name: (mesh, degenerate-UV triangles, frameless vertices)
    "uv_sphere (a vertex per pole triangle)": (lambda: shapes.uv_sphere(segments=32, rings=16), 0, 0),
    "shared pole vertex": (lambda: hc.shared_pole_sphere(32, 16), 64, 2),
    "collapsed pole rows": (lambda: hc.collapsed_pole_sphere(32, 16), 0, 2),
}


@pytest.mark.parametrize("pole", ["north", "south"])
@pytest.mark.parametrize("name", list(POLES))
def test_poles(renderer, name, pole, dimples):
    """Where the tangent frame collapses. The light avoids being exactly tangent at a vertex
    (emboss's rule "no shift where L_z <= 0" is a step there, which float32 and float64 may
    take on either side)."""
    make, degenerate, frameless = POLES[name]
    mesh = make()
    y = 3.0 if pole == "north" else -3.0
    for method in METHODS:
        scene = make_scene("sphere.obj", "dimples.png", size=(48, 48), method=method,
                           camera={"eye": [0.5, y, 1.0]}, light={"to_light": [0.8, 1.3 * np.sign(y), 0.9]},
                           bump={"scale": 0.03})
        _, report = assert_matches_reference(renderer, scene, mesh, dimples)
        assert report.degenerate_uv == degenerate
        assert report.frameless_vertices == (None if method == "blinn" else frameless)


@pytest.mark.parametrize("method", METHODS)
def test_uv_seam_in_view_equals_seam_at_the_back(renderer, method, bricks):
    """The cylinder's seam (u = 0 | 1, split vertices) faces the camera; the same surface and
    texture placement with its seam at the back must give the same picture (so no seam shows:
    frames, shifts and lookups agree across it)."""
    front, back = shapes.cylinder(), hc.rotated_seam_cylinder()
    scene = make_scene("cylinder.obj", "bricks.png", size=(64, 64), method=method, camera={"eye": [0.0, 0.3, 4.0]})
    a, ra = renderer.render(scene, mesh=front, height_map=bricks)
    b, rb = renderer.render(scene, mesh=back, height_map=bricks)
    check_image(a, scene)
    ia, ib = renderer.triangle_ids(scene, mesh=front), renderer.triangle_ids(scene, mesh=back)
    assert np.array_equal(ia >= 0, ib >= 0)
    assert np.abs(a - b).max() <= 1e-4
    assert ra.frameless_vertices == rb.frameless_vertices == (None if method == "blinn" else 0)
    seam = front.uvs[front.faces][:, :, 0]
    at_seam = tri_mask(ia, (seam == 0).any(1) | (seam == 1).any(1))
    assert at_seam.sum() > 50  # the seam is in view


@pytest.mark.parametrize("method", METHODS)
def test_uv_seam_matches_the_reference(renderer, method, bricks):
    scene = make_scene("cylinder.obj", "bricks.png", size=(48, 48), method=method, camera={"eye": [0.0, 0.3, 4.0]})
    assert_matches_reference(renderer, scene, shapes.cylinder(), bricks)


# ---------------------------------------------------------------- UVs far outside [0, 1]

def rolled(h, du, dv):
    """h such that its lookup at (u, v) is h's at (u + du, v + dv) under repeat
    (du W and dv H must be whole texels)."""
    H, W = h.shape
    sx, sy = du * W, dv * H
    assert sx == int(sx) and sy == int(sy)
    return np.roll(np.roll(h, -int(sx), axis=1), int(sy), axis=0)


@pytest.mark.parametrize("method", METHODS)
def test_far_negative_uvs_repeat_like_the_original(renderer, method):
    """uv - 37.25 with repeat is uv + 0.75: the picture of the original UVs with the map rolled
    by (0.75 W, 0.75 H), within 1e-3, on a smooth map."""
    h = hc.asymmetric_heights(1024, 320)
    cyl = shapes.cylinder()
    scene = make_scene("cylinder.obj", "bricks.png", size=(64, 64), method=method, camera={"eye": [0.0, 0.3, 4.0]})
    far, _ = renderer.render(scene, mesh=hc.offset_uvs(cyl, -37.25), height_map=h)
    near, _ = renderer.render(scene, mesh=cyl, height_map=rolled(h, 0.75, 0.75))
    check_image(far, scene)
    assert np.abs(far - near).max() <= TOL


@pytest.mark.parametrize("offset", [1000.0, -37.25, 2.0**40 + 0.5, -1e12])
@pytest.mark.parametrize("method", METHODS)
def test_far_uvs_repeat_like_the_original_on_a_detailed_map(renderer, method, offset):
    """The same with a map of independent texels (the hardest to look up): within 1e-3 of the
    original. Uploaded as float32 at full size, UVs far from [0, 1] missed by 5e-3 (uv - 37.25)
    to 0.3 (uv + 1000); pipeline.upload_mesh now shifts them by an integer in float64 first.
    (The cylinder's UVs are multiples of 1/64: the offsets keep them exact in float64.)"""
    h = np.random.default_rng(1).random((256, 1024)).astype(np.float32)
    cyl = shapes.cylinder()
    scene = make_scene("cylinder.obj", "bricks.png", size=(64, 64), method=method, camera={"eye": [0.0, 0.3, 4.0]})
    far, _ = renderer.render(scene, mesh=hc.offset_uvs(cyl, offset), height_map=h)
    frac = offset - np.floor(offset)
    near, _ = renderer.render(scene, mesh=cyl, height_map=rolled(h, frac, frac))
    check_image(far, scene)
    assert np.abs(far - near).max() <= TOL


def with_u_at_1e300(mesh, vertex: int):
    """The mesh with ``vertex``'s u at 1e300 (a corrupted file), the rest as it was."""
    uvs = mesh.uvs.copy()
    uvs[vertex, 0] = 1e300
    return clbump.Mesh(mesh.positions, mesh.normals, uvs, mesh.faces, source="one vertex at u = 1e300")


@pytest.mark.parametrize("wrap", ["repeat", "clamp"])
@pytest.mark.parametrize("method", METHODS)
def test_a_vertex_with_uvs_past_float32_leaves_the_rest_as_it_was(renderer, method, wrap):
    """One vertex of the cylinder at u = 1e300 (a corrupted file): the image is finite, the
    triangles at it whose P_u, P_v float64 cannot solve count as UV-degenerate (where both of
    a triangle's u edges are 1e300), and away from them (no vertex shared with them)
    blinn has the bits of the mesh without it, emboss and normalmap within 1e-3 (their mean
    texel and mean |P_u|, |P_v| lose those triangles). The UV had reached the device as
    infinity, a repeat fetch's index from it had read far outside the map and crashed the
    process, and the repeat shift, the centre of the UVs' box, had moved every other UV to
    5e299, where float64 keeps no fraction (pipeline.device_uvs, geometry.repeat_uv_shift)."""
    cyl = shapes.cylinder()
    far_vertex = int(np.argmax(cyl.positions[:, 2] - np.abs(cyl.positions[:, 1])))  # facing the eye
    broken = with_u_at_1e300(cyl, far_vertex)
    scene = make_scene("cylinder.obj", "bricks.png", size=(64, 64), method=method, bump={"wrap": wrap},
                       camera={"eye": [0.0, 0.3, 4.0]})
    img, report = renderer.render(scene, mesh=broken)
    check_image(img, scene)
    touching = np.any(cyl.faces == far_vertex, axis=1)
    assert 0 < report.degenerate_uv < touching.sum()
    near, _ = renderer.render(scene, mesh=cyl)
    ids = renderer.triangle_ids(scene, mesh=cyl)
    ring = np.any(np.isin(cyl.faces, cyl.faces[touching]), axis=1)  # sharing a vertex with them
    away = (ids >= 0) & ~ring[np.maximum(ids, 0)]
    assert away.sum() > 1000 and (ring[ids[ids >= 0]]).any()  # (the vertex in view)
    if method == "blinn":
        np.testing.assert_array_equal(img[away], near[away])
    else:
        assert np.abs(img - near)[away].max() <= TOL


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("shift", [1e6, 1e300])
def test_an_emboss_shift_far_past_the_map_is_the_recipes_limit(renderer, shift):
    """Emboss shifts of 1e6 and 1e300 texels: the bump term (F(s, t) - F(s + ds, t + dt)) / eps
    is 0 to float32, and the image is the float64 recipe's (reference.render_emboss) within 1e-3
    on the pixels where both see one triangle. At 1e300 eps had been infinite in float32, the
    shifts with it, and a fetch's index from them had crashed the process (the shifts are held
    to pipeline.UV_LIMIT, eps to float32's largest)."""
    scene = make_scene("cylinder.obj", "bricks.png", size=(64, 64), method="emboss", render={"shift": shift},
                       camera={"eye": [0.0, 0.3, 4.0]})
    img, _ = renderer.render(scene)
    check_image(img, scene)
    mesh, h = clbump.load_mesh(scene.mesh_path), clbump.load_height_map(scene.bump.path)
    ref = reference.render_emboss(scene, mesh, h)
    ids = renderer.triangle_ids(scene)
    same = (ids >= 0) & (ids == reference.visibility(mesh, scene.camera, reference.sample_points(64, 64, 1)[0])[0])
    assert same.sum() > 1000
    assert np.abs(img - ref)[same].max() <= TOL


def test_shifts_computed_at_the_corners_stay_finite(renderer):
    """The same far vertex and shift where the gathered shading computes emboss's shifts at its
    corners (a torus of 2,145 vertices at 16 x 16: pipeline.light_at_corners): the image is
    finite, and a shift of 1e300 texels gives the picture of 1e6 (the bump term 0 in both)."""
    torus = shapes.torus()  # (64 x 32 segments: 2,145 vertices)
    broken = with_u_at_1e300(torus, int(np.argmax(torus.positions[:, 2])))
    images = []
    for shift in (1e300, 1e6):
        scene = make_scene("torus.obj", "bricks.png", size=(16, 16), method="emboss", render={"shift": shift})
        img, _ = renderer.render(scene, mesh=broken)
        check_image(img, scene)
        images.append(img)
    dm = renderer.device_mesh(broken, False)
    assert pipeline.light_at_corners(renderer.frame_for(dm, 16, 16), dm, 1, "emboss", renderer.fused)
    assert np.abs(images[0] - images[1]).max() <= TOL


@pytest.mark.parametrize("offset", [2.0**40 + 0.5, -1e12])
def test_the_reference_repeats_far_uvs_like_the_original(offset):
    """The float64 reference's blinn picture of the cylinder with its UVs moved by ``offset`` is
    that of the original UVs with the map rolled, within 1e-9. Interpolated as they were, the
    UVs near 2^40 had kept only 2^-12 of their fraction, and its picture had been 0.04-0.06 off
    clbump's (reference.texture_coords)."""
    h = np.random.default_rng(1).random((256, 1024)).astype(np.float32)
    cyl = shapes.cylinder()
    scene = make_scene("cylinder.obj", "bricks.png", size=(48, 48), camera={"eye": [0.0, 0.3, 4.0]})
    far = reference.render_blinn(scene, hc.offset_uvs(cyl, offset), h)
    frac = offset - np.floor(offset)
    near = reference.render_blinn(scene, cyl, rolled(h, frac, frac))
    assert np.isfinite(far).all() and far.max() > 0.1
    assert np.abs(far - near).max() <= 1e-9


@pytest.mark.parametrize("offset", [1000.0, -37.25])
@pytest.mark.parametrize("method", METHODS)
def test_far_uvs_clamp_to_the_edge(renderer, method, offset, bricks):
    """With clamp, UVs all beyond one corner of the map read that corner's texel everywhere:
    blinn's and emboss's height derivatives are exactly 0 there, so the picture is the flat one.
    Normalmap's derived normal at the corner texel is a one-sided difference (the contract's
    central difference at that texel centre), not 0: it must match its float64 reference."""
    cyl = hc.offset_uvs(shapes.cylinder(), offset)
    scene = make_scene("cylinder.obj", "bricks.png", size=(48, 48), method=method, camera={"eye": [0.0, 0.3, 4.0]},
                       bump={"wrap": "clamp"})
    if method == "normalmap":
        assert_matches_reference(renderer, scene, cyl, bricks)
        return
    img, _ = renderer.render(scene, mesh=cyl, height_map=bricks)
    plain, _ = renderer.render(flat(scene), mesh=cyl, height_map=bricks)
    check_image(img, scene)
    assert np.abs(img - plain).max() <= 1e-6


def test_a_mesh_is_a_snapshot_of_its_arrays(renderer, bricks):
    """A renderer keeps a Mesh's upload while the Mesh lives, so a Mesh cannot change: its
    arrays are read-only copies of the caller's, and its fields cannot be set. Changing the
    caller's array afterwards changes neither the Mesh nor its picture, and a new Mesh of the
    changed array gets its own picture. (An in-place change had been drawn as the old mesh.)"""
    scene = make_scene("cylinder.obj", "bricks.png", size=(40, 40), method="emboss")
    cyl = shapes.cylinder()
    positions = np.array(cyl.positions)
    mesh = clbump.Mesh(positions, cyl.normals, cyl.uvs, cyl.faces)
    a, _ = renderer.render(scene, mesh=mesh, height_map=bricks)
    with pytest.raises(ValueError, match="read-only"):
        mesh.positions[:, 0] *= 0.5
    with pytest.raises(dataclasses.FrozenInstanceError):
        mesh.positions = positions * 0.5
    positions[:, 0] *= 0.5  # the caller's own array
    b, _ = renderer.render(scene, mesh=mesh, height_map=bricks)
    assert np.array_equal(a, b) and np.array_equal(mesh.positions, cyl.positions)
    squashed = clbump.Mesh(positions, cyl.normals, cyl.uvs, cyl.faces)
    c, _ = renderer.render(scene, mesh=squashed, height_map=bricks)
    fresh, _ = clbump.Renderer().render(scene, mesh=squashed, height_map=bricks)
    assert np.array_equal(c, fresh) and not np.array_equal(a, c)


def with_uvs_times(mesh, k: float):
    """The mesh with its UVs k times as dense: the height map repeated k times as often."""
    return clbump.Mesh(mesh.positions, mesh.normals, mesh.uvs * k, mesh.faces, source=f"<uvs x {k:g}>")


@pytest.mark.parametrize("e", [40, 80, 110])
@pytest.mark.parametrize("method", METHODS)
def test_dense_uvs_keep_their_picture(renderer, method, e, bricks):
    """UVs 2^40 to 2^110 times as dense as the cylinder's (clamped: the map's edge nearly
    everywhere, so the picture is nearly the flat one): every method matches its float64
    reference. Before, |P_u x P_v| below 1e-24 had underflowed blinn's N' . N' and normalmap's
    slopes past 1e19 had overflowed its |n|^2 (black images from about 1e11 and 1e21 times)."""
    scene = make_scene("cylinder.obj", "bricks.png", size=(48, 48), method=method, camera={"eye": [0.0, 0.3, 4.0]},
                       bump={"wrap": "clamp"})
    img, _ = assert_matches_reference(renderer, scene, with_uvs_times(shapes.cylinder(), 2.0**e), bricks)
    assert img.max() > 0.3


def test_emboss_refuses_uvs_too_dense_for_its_shift(renderer, bricks):
    """UVs 2^130 times as dense: emboss's shift (the mean texel, 2^-130 of the cylinder's) is
    below float32's normal range and its bump term 1/eps would overflow: refused, naming the mesh,
    where the image had been black. A shift a million texels long is in range there and renders,
    and the mesh's shorter shift is refused after it (the check is kept per texture and shift)."""
    scene = make_scene("cylinder.obj", "bricks.png", size=(48, 48), method="emboss", bump={"wrap": "clamp"})
    dense = with_uvs_times(shapes.cylinder(), 2.0**130)
    long_shift, _ = renderer.render(scene.with_(shift=1e6), mesh=dense, height_map=bricks)
    assert np.isfinite(long_shift).all() and long_shift.max() > 0.3
    with pytest.raises(clbump.InputError) as info:
        renderer.render(scene, mesh=dense, height_map=bricks)
    assert info.value.path == "<uvs x 1.36113e+39>" and "too short for float32" in info.value.problem


# ---------------------------------------------------------------- scale and position extremes

def scaled(s=1.0, offset=0.0):
    return [s, 0, 0, offset, 0, s, 0, offset, 0, 0, s, offset, 0, 0, 0, 1]


def scaled_scene(method, s=1.0, off=0.0, light_type="point"):
    """The cylinder scene with its mesh scaled by ``s`` and moved by ``off`` (its transform),
    and the camera, the point light and the bump scale with it."""
    eye, light = np.array([0.5, 0.8, 4.0]), np.array([2.0, 3.0, 3.0])
    where = {"type": "point", "position": (light * s + off).tolist()} if light_type == "point" else \
        {"type": "directional", "to_light": light.tolist()}
    return make_scene("cylinder.obj", "bricks.png", size=(64, 64), method=method,
                      mesh={"transform": scaled(s, off)}, bump={"scale": 0.02 * s},
                      camera={"eye": (eye * s + off).tolist(), "target": [off] * 3}, light=where)


@pytest.mark.parametrize("case", ["scale 1e-6", "scale 1e6", "offset 1e5", "scale 1e-15", "scale 1e12",
                                  "scale 1e30"])
@pytest.mark.parametrize("method", METHODS)
def test_scale_and_offset_extremes(renderer, method, case):
    """The same scene scaled by 1e-15 to 1e30 (mesh transform, camera, point light and bump
    scale together), or moved 1e5 away from the origin (camera and light with it), renders the
    same picture within 1e-3. (In world units float32 had overflowed from about 1e11 and
    underflowed below about 1e-14: every triangle culled, or drawn black.)"""
    s, off = {"scale 1e-6": (1e-6, 0.0), "scale 1e6": (1e6, 0.0), "offset 1e5": (1.0, 1e5),
              "scale 1e-15": (1e-15, 0.0), "scale 1e12": (1e12, 0.0), "scale 1e30": (1e30, 0.0)}[case]
    base, moved = scaled_scene(method), scaled_scene(method, s, off)
    a, ra = renderer.render(base)
    b, rb = renderer.render(moved)
    check_image(b, moved)
    ia, ib = renderer.triangle_ids(base), renderer.triangle_ids(moved)
    same = (ia == ib) & (ia >= 0)
    assert same.sum() > 1000
    assert float(((ia >= 0) | (ib >= 0))[ia != ib].sum()) <= COVERAGE * ((ia >= 0) | (ib >= 0)).sum()
    assert np.abs(a - b)[same].max() <= TOL
    assert (ra.drawn, ra.clipped, ra.culled, ra.degenerate_uv) == (rb.drawn, rb.clipped, rb.culled, rb.degenerate_uv)


@pytest.mark.parametrize("k", [-100, -40, 40, 100])
@pytest.mark.parametrize("light_type", ["point", "directional"])
@pytest.mark.parametrize("method", METHODS)
def test_a_scene_scaled_by_a_power_of_two_is_the_same_bits(renderer, method, light_type, k):
    """Scaling a scene by 2^k (mesh, camera, point light and bump scale together) changes no bit
    of its image nor any count, in a full frame and in a frame that moves only the light: the
    kernels measure lengths in the mesh's own unit (pipeline.length_unit), in which both scenes'
    device data are the same floats. At 2^40 (a mesh 1e12 across) and 2^-40 world units had
    overflowed or underflowed float32."""
    base, moved = scaled_scene(method, light_type=light_type), scaled_scene(method, 2.0 ** k, light_type=light_type)
    r = clbump.Renderer(renderer.rt)
    for scene in (base, moved):
        again = scene.with_(light=dataclasses.replace(
            scene.light, position=tuple(0.5 * np.array(scene.light.position)),
            to_light=(-0.3, 1.0, 0.6)))  # a second frame on the first one's visibility
        frames = [r.render(scene), r.render(again)]
        assert frames[1][1].reused_visibility
        if scene is base:
            first = frames
            continue
        for (a, ra), (b, rb) in zip(first, frames):
            check_image(b, scene)
            assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
            assert (ra.drawn, ra.clipped, ra.culled, ra.degenerate_uv, ra.frameless_vertices) == \
                (rb.drawn, rb.clipped, rb.culled, rb.degenerate_uv, rb.frameless_vertices)
    assert first[0][1].drawn > 0 and (first[0][0] > 0).sum() > 1000


@pytest.mark.parametrize("method", METHODS)
def test_a_mesh_file_at_any_float64_scale_renders_its_picture(tmp_path, method):
    """A mesh file whose coordinates are 1e-300 to 1e300 (no normals: the loader computes them),
    rendered as the command renders a mesh (framed, the bump scale 1 % of its radius), is the
    picture of the same mesh at scale 1: the same triangles, values within 1e-3 (their
    coordinates are the decimal ones times s, rounded: at 1e5 too the values move by 4e-5). (Its squares
    leave float64's range from 1e154: the bounding radius, the vertex normals and the view
    basis divide by a power of two first.)"""
    grid = shapes.plane(divisions=6)
    bumps = clbump.load_height_map(mesh_file("bricks.png"))

    def picture(s):
        path = tmp_path / f"m{s:g}.obj"
        lines = [f"v {x * s!r} {y * s!r} {(0.2 * x * y) * s!r}" for x, y, _ in grid.positions.tolist()]
        lines += [f"vt {u!r} {v!r}" for u, v in grid.uvs.tolist()]
        lines += ["f " + " ".join(f"{i + 1}/{i + 1}" for i in f) for f in grid.faces]
        path.write_text("\n".join(lines) + "\n")
        mesh = clbump.load_mesh(str(path))
        assert np.all(np.isfinite(mesh.normals)) and np.allclose(np.linalg.norm(mesh.normals, axis=1), 1.0)
        centre, radius = mesh.bounding_sphere()
        eye, target = clbump.camera.frame_sphere(centre, radius, 40.0, 48, 48, direction=(0.3, -0.4, 1.0))
        scene = clbump.scene_from_dict({
            "mesh": {"path": str(path)}, "bump": {"path": mesh_file("bricks.png"), "scale": 0.01 * radius},
            "camera": {"eye": list(eye), "target": list(target), "width": 48, "height": 48},
            "light": {"to_light": [0.4, 0.5, 1.0]}, "render": {"method": method}}, path=str(path), base_dir="/")
        r = clbump.Renderer()
        img, report = r.render(scene, mesh=mesh, height_map=bumps)
        check_image(img, scene)
        return img, report, r.triangle_ids(scene, mesh=mesh)

    a, ra, ia = picture(1.0)
    assert (ia >= 0).sum() > 500
    for s in (1e-300, 1e-150, 1e150, 1e300):
        b, rb, ib = picture(s)
        assert np.array_equal(ia, ib), s
        assert np.abs(a - b).max() <= TOL, s
        assert (ra.drawn, ra.culled, ra.frameless_vertices) == (rb.drawn, rb.culled, rb.frameless_vertices)


@pytest.mark.parametrize("method", METHODS)
def test_light_vectors_at_any_float64_size(renderer, method):
    """A direction toward the light is one whatever its length (1e-200 is not the zero vector;
    1e200's squares overflowed, and the light went out); a point light 1e20 or 1e200 away lights
    the mesh as a directional light from there (the kernels square its distance in float32:
    it is moved nearer along its direction)."""
    base = make_scene("sphere.obj", "bricks.png", size=(48, 48), method=method, light={"to_light": [0.3, 0.5, 0.8]})
    a, _ = renderer.render(base)
    for to_light in ([3e199, 5e199, 8e199], [3e-201, 5e-201, 8e-201]):
        b, _ = renderer.render(base.with_(light=dataclasses.replace(base.light, to_light=tuple(to_light))))
        assert np.abs(a - b).max() <= 1e-6, to_light
    one_axis = make_scene("sphere.obj", "bricks.png", size=(48, 48), method=method, light={"to_light": [1e-200, 0, 0]})
    c, _ = renderer.render(one_axis)
    d, _ = renderer.render(one_axis.with_(light=dataclasses.replace(one_axis.light, to_light=(1.0, 0.0, 0.0))))
    assert np.array_equal(c, d)
    for far in (1e20, 1e200):
        point = base.with_(light=dataclasses.replace(base.light, type="point",
                                                     position=(0.3 * far, 0.5 * far, 0.8 * far)))
        e, _ = renderer.render(point)
        check_image(e, point)
        assert np.abs(a - e).max() <= 1e-4, far


@pytest.mark.parametrize("method", METHODS)
def test_normals_at_any_length_are_the_unit_normals(renderer, method, bricks):
    """A Mesh made from arrays whose normals are not of unit length (each row scaled by its own
    factor, 1e-300 to 1e300) renders the picture of its unit normals, and so does the
    reference; the caller's array is left as it was, and a zero normal stays zero (the
    renderer's fallback). Before, normals of length 2 put emboss 0.65 off its picture."""
    scene = make_scene("sphere.obj", "bricks.png", size=(48, 48), method=method)
    unit = clbump.load_mesh(scene.mesh_path)
    a, _ = renderer.render(scene, mesh=unit, height_map=bricks)
    factors = np.array([2.0, 0.5, 3.0, 1e-300, 1e300, 1e-30, 7e20])[np.arange(unit.n_vertices) % 7]
    given = unit.normals * factors[:, None]
    kept = given.copy()
    scaled = clbump.Mesh(unit.positions, given, unit.uvs, unit.faces)
    assert np.array_equal(given, kept)
    assert np.allclose(np.linalg.norm(scaled.normals, axis=1), 1.0, rtol=0, atol=1e-15)
    assert np.allclose(scaled.normals, unit.normals, rtol=0, atol=1e-15)
    b, _ = renderer.render(scene, mesh=scaled, height_map=bricks)
    assert np.abs(a - b).max() <= 1e-6
    render_ref = {"blinn": reference.render_blinn, "emboss": reference.render_emboss,
                  "normalmap": reference.render_normalmap}[method]
    assert np.abs(render_ref(scene, unit, bricks) - render_ref(scene, scaled, bricks)).max() <= 1e-12
    zeroed = unit.normals.copy()
    zeroed[0] = 0.0
    assert np.array_equal(clbump.Mesh(unit.positions, zeroed, unit.uvs, unit.faces).normals[0], [0.0, 0.0, 0.0])


def test_length_unit():
    """A power of two 2^e with radius / 2^e in [0.5, 1); 1 for a mesh of one point or a radius
    that is not finite."""
    for radius in (1.0, 0.75, 3.0, 1e-300, 1e12, 2.0 ** -40, 6.5e4):
        unit = pipeline.length_unit(radius)
        assert unit == 2.0 ** round(np.log2(unit)) and 0.5 <= radius / unit < 1.0, radius
    assert pipeline.length_unit(0.0) == 1.0 and pipeline.length_unit(float("inf")) == 1.0
    assert pipeline.length_unit(float("nan")) == 1.0


# ---------------------------------------------------------------- camera

def telephoto(scene, far: float):
    """``scene`` seen from ``far`` times as far from its target, through a field of view ``far``
    times narrower: nearly the same picture, which tends to the orthographic view as ``far`` grows."""
    cam = scene.camera
    target = np.array(cam.target)
    eye = target + (np.array(cam.eye) - target) * far
    return scene.with_(camera=dataclasses.replace(cam, eye=tuple(eye), fov_y=cam.fov_y / far))


# the sphere seen from an oblique direction, its target off the centre: no product of the view
# basis is exact then
OBLIQUE = {"eye": [4.0 / 14**0.5, 8.0 / 14**0.5, 12.0 / 14**0.5], "target": [0.05, -0.1, 0.02]}


@pytest.mark.parametrize("far", [1.0, 1e8, 1e12, 1e14, 1e16, 1e30])
def test_the_target_projects_to_the_image_centre(far):
    """camera.pixel_projection takes the target to the image's centre however far the eye:
    R (eye - target), whose product in float64 had moved every ray by f's rounding times the
    eye's distance, is taken as exactly (0, 0, -|target - eye|) (camera.eye_in_view). The target
    had been 0.002 pixels off at far = 1e12, 0.4 at 1e14, 15 at 1e16."""
    cam = telephoto(make_scene("sphere.obj", None, size=(64, 48), camera=OBLIQUE), far).camera
    for origin in [(0.0, 0.0, 0.0), cam.target, (0.3, 0.2, -0.1)]:
        M = camera.pixel_projection(cam, origin, 0.25)
        v = M @ np.append((np.array(cam.target) - origin) / 0.25, 1.0)
        np.testing.assert_allclose(v[:2] / v[2], [32.0, 24.0], rtol=0, atol=1e-9)


@pytest.mark.parametrize("far", [1e5, 1e6, 1e8, 1e12, 1e16, 1e30])
@pytest.mark.parametrize("method", METHODS)
def test_a_telephoto_view_keeps_the_depth_order(renderer, method, far):
    """A telephoto view of the sphere: no triangle is culled, the pixels show the triangles the
    float64 reference finds (but for edges between two, on 0.5 % of them at most), and blinn's
    picture is the reference's within 0.05 everywhere. The mesh's depths then lie within 1/far
    of the eye's distance from it: raster.cl compares depth as u = d / w - 1, from each corner's
    depth offset; as float32 1/w, blinn's image had been 0.13 off at one pixel at 1e5, and 31 of
    1,281 pixels had shown the far side at 1e6, 778 at 1e8. From about 2e12 setup's determinants
    had left float32's range, and it had culled the mesh, until pipeline.projection divided the
    homogeneous coordinates by a power of two near the centre's depth."""
    scene = telephoto(make_scene("sphere.obj", "bricks.png", size=(64, 64), method=method), far)
    img, report = renderer.render(scene)
    check_image(img, scene)
    assert report.culled == 0 and report.drawn == report.triangles
    ids = renderer.triangle_ids(scene)
    mesh, h = clbump.load_mesh(scene.mesh_path), clbump.load_height_map(scene.bump.path)
    ref, tri, _ = reference.render_blinn(scene, mesh, h, return_hits=True)
    centre = tri[len(tri) // 2]
    covered = (ids >= 0) | (centre >= 0)
    assert covered.sum() > 1000
    assert (covered & (ids != centre)).sum() <= COVERAGE * covered.sum()
    if method == "blinn":
        assert np.abs(img - ref).max() <= 0.05


@pytest.mark.parametrize("view", [{}, OBLIQUE], ids=["along z", "oblique"])
def test_the_reference_sees_a_far_telephoto_view_as_a_near_one(view):
    """The float64 reference's triangle at every pixel centre of the sphere's telephoto views is
    the same from 1e8 to 1e30 times as far (the views differ by under 1e-8 of a pixel). Its
    depths had come from sums of cross products of the far corners, which cancel, and from
    positions - eye rounded at the eye's distance: 11 pixels had shown the far side at 1e12
    (each checked in 200-bit arithmetic), 822 at 1e16 and 1e30. Seen obliquely, the view had moved
    with the eye's distance (test_the_target_projects_to_the_image_centre)."""
    scene = make_scene("sphere.obj", None, size=(64, 64), camera=view)
    mesh = clbump.load_mesh(scene.mesh_path)
    points = reference.sample_points(64, 64, 1)[0]
    ids = [reference.visibility(mesh, telephoto(scene, far).camera, points)[0]
           for far in (1e8, 1e12, 1e14, 1e16, 1e30)]
    assert (ids[0] >= 0).sum() > 1000
    for other in ids[1:]:
        np.testing.assert_array_equal(other, ids[0])


@pytest.mark.parametrize("far", [1e14, 1e30])
def test_an_oblique_telephoto_view_matches_the_reference(renderer, far):
    """The oblique telephoto view, blinn: every triangle drawn, the reference's triangles (but
    for edges, on 0.5 % of the pixels at most) and its picture within 0.05."""
    scene = telephoto(make_scene("sphere.obj", "bricks.png", size=(64, 64), camera=OBLIQUE), far)
    img, ref, report, _, differ = compare_with_reference(renderer, scene)
    assert report.culled == 0 and report.drawn == report.triangles
    assert differ <= COVERAGE
    assert np.abs(img - ref).max() <= 0.05


@pytest.mark.parametrize("fov", [1e-6, 1e-13])
def test_a_narrow_field_of_view_magnifies_the_centre(renderer, fov):
    """The sphere's centre through fields of view of 1e-6 and 1e-13 degrees, 4 units away (a
    pixel 1e-9 and 1e-16 units wide): every triangle in view drawn, the reference's triangles,
    its picture within 0.05. Narrower, setup's determinants leave float32's range: 1e-15 degrees
    had culled 4 of the 16 triangles in view, and pipeline.MAX_ZOOM refuses it (test_bad_input)."""
    scene = make_scene("sphere.obj", "bricks.png", size=(64, 64), camera={"fov_y": fov})
    img, ref, report, _, differ = compare_with_reference(renderer, scene)
    assert report.drawn == 16 and differ <= COVERAGE
    assert np.abs(img - ref).max() <= 0.05


@pytest.mark.parametrize("method", METHODS)
def test_triangles_crossing_the_near_plane_and_behind_the_eye(renderer, method, dimples):
    """A floor that runs under and behind the eye: triangles crossing the near plane are drawn
    in part, the ones behind are culled, nothing wraps, and every method matches its reference."""
    floor = shapes.plane(size=20.0, divisions=16)
    scene = make_scene("plane.obj", "dimples.png", size=(48, 48), method=method, bump={"scale": 0.05},
                       camera={"eye": [0.0, 0.0, 0.05], "target": [0.0, 1.0, 0.05], "up": [0.0, 0.0, 1.0]},
                       light={"to_light": [0.2, -0.5, 1.0]})
    _, report = assert_matches_reference(renderer, scene, floor, dimples)
    assert report.clipped > 0 and report.culled > 0 and report.drawn > 0


def reference_at(scene, mesh, h, rows, cols):
    """The float64 blinn value at the given pixel centres (the reference's visibility takes
    any sample points: no need for the whole 4096 x 4096 image)."""
    pts = np.stack([cols + 0.5, rows + 0.5], axis=-1).astype(np.float64)
    tri, bary = reference.visibility(mesh, scene.camera, pts)
    t = np.maximum(tri, 0)
    n = reference.blinn_normals(mesh, t, bary, h, scene.bump.scale if h is not None else 0.0,
                                scene.bump.wrap if scene.bump is not None else "repeat")
    P = reference.interpolate(mesh.positions, mesh.faces, t, bary)
    side = np.where(reference.front_facing(mesh, scene.camera.eye)[t], 1.0, -1.0)
    ndotl = np.einsum("...i,...i->...", n, reference.light_vectors(scene, P)) * side
    return np.where(tri >= 0, reference.shade(scene, ndotl), scene.background), tri


@pytest.fixture(scope="module")
def huge_planes():
    big = hc.big_plane(1e4, 1)
    fine = hc.big_plane(1e4, 64)
    # 400 repeats of the map across the plane (dimples ~3 units apart), u = v = 0 at its centre:
    # A mesh whose UVs span hundreds of periods keeps float32's fraction only near its centre
    # (the upload shifts the whole mesh by one integer), which is not what this test is about;
    # the huge span still does (the barycentrics' own rounding).
    return tuple(clbump.Mesh(m.positions, m.normals, (m.uvs - 0.5) * 400.0, m.faces, source=m.source)
                 for m in (big, fine))


@pytest.mark.parametrize("method", METHODS)
def test_triangles_far_larger_than_a_4096_image(renderer, method, huge_planes, dimples):
    """Two triangles 1e4 across, seen from 20 units at 4096 x 4096 (their corners project
    ~1e7 pixels away): edge functions, barycentrics and depth must keep their precision.
    Compared with the same plane in 8192 triangles, and (blinn, with a point light near the
    plane, so that per-pixel positions matter) with the float64 reference at 1/37 of the
    pixels. Emboss and normalmap light per vertex, so they are compared with a directional
    light (a point light's per-vertex direction differs by tessellation, by design)."""
    big, fine = huge_planes
    N = 4096
    light = {"type": "point", "position": [3.5, 2.4, 6.0]} if method == "blinn" else {"to_light": [1.0, 0.7, 1.5]}
    scene = make_scene("plane.obj", "dimples.png", size=(N, N), method=method, light=light, bump={"scale": 0.3},
                       camera={"eye": [0.3, 0.2, 20.0], "target": [0.3, 0.2, 0.0]})
    a, ra = renderer.render(scene, mesh=big, height_map=dimples)
    check_image(a)
    assert (ra.drawn, ra.clipped, ra.culled) == (2, 0, 0)
    b, _ = renderer.render(scene, mesh=fine, height_map=dimples)
    # the plane covers the whole image: not a pixel lost or doubled by the huge edge functions
    assert a.min() > 0.0 and b.min() > 0.0
    assert np.abs(a - b).max() <= TOL
    assert a.std() > 0.02  # the bumps are in the picture
    if method == "blinn":
        rows, cols = np.mgrid[0:N:37, 0:N:37]
        ref, tri = reference_at(scene, big, dimples, rows, cols)
        assert np.all(tri >= 0)
        assert np.abs(a[rows, cols] - ref).max() <= TOL


@pytest.fixture(scope="module")
def million_triangle_torus():
    coarse = shapes.torus(segments=256, rings=128)
    return coarse, shapes.subdivide(coarse, 2)


@pytest.mark.parametrize("method", METHODS)
def test_a_million_sub_pixel_triangles(renderer, method, million_triangle_torus):
    """1,048,576 triangles at 256 x 256 (16 per pixel) against the same surface in 65,536:
    midpoint subdivision does not move the surface, so the pictures agree but for the
    interpolated normals' tessellation and a few silhouette pixels."""
    coarse, fine = million_triangle_torus
    assert fine.n_faces == 2**20
    scene = make_scene("torus.obj", "bricks.png", size=(256, 256), method=method, camera={"eye": [0.0, 3.0, 3.0]})
    a, report = renderer.render(scene, mesh=fine)
    b, _ = renderer.render(scene, mesh=coarse)
    check_image(a, scene)
    check_counts(report)
    assert report.triangles == 2**20 and report.degenerate_uv == 0
    assert report.frameless_vertices == (None if method == "blinn" else 0)
    m = compare_images(a, b)
    assert m["ssim"] >= 0.98 and m["mean_abs"] <= 1e-3, m


@pytest.mark.parametrize("bumped", [False, True])
def test_eye_inside_a_sphere(renderer, bumped, dimples):
    """The eye and a point light at the centre of the sphere: every visible sample is a back face,
    whose n (negated) points at the light. Unbumped, n . L = 1 to float32 precision: the value is
    the albedo everywhere (every method); bumped, each method matches its reference."""
    sphere = shapes.uv_sphere(32, 16)
    for method in METHODS:
        scene = make_scene("sphere.obj", "dimples.png", size=(48, 48), method=method, bump={"scale": 0.03},
                           camera={"eye": [0.0, 0.0, 0.0], "target": [0.3, 0.0, -1.0], "fov_y": 90.0},
                           light={"type": "point", "position": [0.0, 0.0, 0.0]})
        if not bumped:
            scene = flat(scene)
        img, report = assert_matches_reference(renderer, scene, sphere, dimples, min_covered=48 * 48)
        assert report.culled == 0 or report.drawn > 0
        if not bumped:
            assert np.abs(img - 0.8).max() <= 1e-5, method
    scene = make_scene("sphere.obj", "dimples.png", size=(48, 48), bump={"scale": 0.03},
                       camera={"eye": [0.1, 0.2, 0.3], "target": [0.3, 0.0, -1.0], "fov_y": 90.0},
                       light={"type": "point", "position": [-0.2, 0.3, 0.1]})
    for method in METHODS:
        assert_matches_reference(renderer, scene.with_(method=method), sphere, dimples, min_covered=48 * 48)


# ---------------------------------------------------------------- light

LIGHTS = {
    "grazing": [1.0, 0.0, 1e-4],
    "exactly tangent": [1.0, 0.0, 0.0],
    "tangent, diagonal": [1.0, 1.0, 0.0],
    "behind the surface": [0.3, 0.2, -1.0],
}


@pytest.mark.parametrize("light", list(LIGHTS))
@pytest.mark.parametrize("method", METHODS)
def test_grazing_tangent_and_behind_lights(renderer, method, light, dimples):
    scene = make_scene("plane.obj", "dimples.png", size=(48, 48), method=method, camera={"eye": [0.3, 0.2, 3.0]},
                       bump={"scale": 0.05}, light={"to_light": LIGHTS[light]}, material={"ambient": 0.1})
    plane = shapes.plane(divisions=8)
    img, _ = assert_matches_reference(renderer, scene, plane, dimples)
    ids = renderer.triangle_ids(scene, mesh=plane)
    covered = ids >= 0
    ambient_only = 0.8 * 0.1
    plain, _ = renderer.render(flat(scene), mesh=plane, height_map=dimples)
    if light != "grazing":
        # unbumped, n . L = 0 (tangent) or < 0 (behind) exactly: the ambient term alone
        assert np.abs(plain[covered] - ambient_only).max() <= 1e-6
    if light == "behind the surface" or (method == "emboss" and light != "grazing"):
        # emboss adds no bump term where the light is below the surface (SCENE.md step 4)
        assert np.abs(img[covered] - ambient_only).max() <= 1e-6
    elif light != "behind the surface":
        assert img[covered].max() > ambient_only + 0.05  # the bumps facing the light catch it


@pytest.mark.parametrize("where", ["plane", "sphere vertex"])
@pytest.mark.parametrize("method", METHODS)
def test_point_light_on_the_surface(renderer, method, where, dimples):
    """A point light lying on the surface: no direction where it touches (n . L = 0 there, never
    NaN); a flat surface sees it edge-on everywhere, bumps facing it catch it."""
    if where == "plane":
        mesh, pos, eye = shapes.plane(divisions=8), [0.1, 0.2, 0.0], [0.3, 0.2, 3.0]
    else:
        mesh = shapes.uv_sphere()
        pos = mesh.positions[1000].tolist()
        eye = (mesh.positions[1000] * 3 + [0.3, 0.2, 0.0]).tolist()
    scene = make_scene("plane.obj", "dimples.png", size=(48, 48), method=method, camera={"eye": eye},
                       bump={"scale": 0.05}, light={"type": "point", "position": pos})
    img, _ = assert_matches_reference(renderer, scene, mesh, dimples)
    if where == "plane":
        plain, _ = renderer.render(flat(scene), mesh=mesh, height_map=dimples)
        assert np.abs(plain).max() <= 1e-6
        if method != "emboss":  # emboss: L_z = 0 at every vertex, no shift, no bump term
            assert img.max() > 0.05


@pytest.mark.parametrize("scene_name", ["inside sphere", "tangent light"])
def test_normalmap_without_a_height_map_is_lambert_of_L_z(renderer, scene_name):
    """Without a [bump] table normalmap is Lambert of the interpolated tangent-space L_z, the
    same as with a height map of scale 0. (Found by Oclgrind as an out-of-bounds read of the
    one-texel flat normal once textures were padded; fixed since.)"""
    if scene_name == "inside sphere":
        mesh = shapes.uv_sphere()
        scene = make_scene("sphere.obj", None, size=(32, 32), method="normalmap",
                           camera={"eye": [0.0, 0.0, 0.0], "target": [0.3, 0.0, -1.0], "fov_y": 90.0},
                           light={"type": "point", "position": [0.0, 0.0, 0.0]})
    else:
        mesh = shapes.plane(divisions=8)
        scene = make_scene("plane.obj", None, size=(32, 32), method="normalmap", camera={"eye": [0.3, 0.2, 3.0]},
                           light={"to_light": [1.0, 0.0, 0.0]}, material={"ambient": 0.1})
    img, _ = renderer.render(scene, mesh=mesh)
    ref = reference.render(scene, mesh, None)
    with_zero_bump, _ = renderer.render(scene.with_(bump=Bump(mesh_file("dimples.png"), 0.0)), mesh=mesh)
    assert np.abs(img - with_zero_bump).max() <= 1e-6
    assert np.abs(img - ref).max() <= TOL


# ---------------------------------------------------------------- height maps (files)

def save_png(path, array, mode=None):
    Image.fromarray(array, mode=mode).save(path)
    return str(path)


def grey(shape, seed=0):
    """Smooth 8-bit heights of the given (H, W)."""
    H, W = shape
    y, x = np.mgrid[0:H, 0:W] + 0.5
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 2 * np.pi, 2)
    h = 0.5 + 0.25 * np.sin(2 * np.pi * x / W + p[0]) + 0.2 * np.cos(2 * np.pi * 2 * y / H + p[1])
    return np.round(255 * np.clip(h, 0, 1)).astype(np.uint8)


HEIGHT_FILES = {
    "1x1": lambda d: save_png(d / "one.png", np.array([[200]], np.uint8)),
    "1xN (one row)": lambda d: save_png(d / "row.png", grey((1, 64))),
    "Nx1 (one column)": lambda d: save_png(d / "col.png", grey((64, 1))),
    "non-square 37x13": lambda d: save_png(d / "odd.png", grey((13, 37))),
    "8-bit": lambda d: save_png(d / "g8.png", grey((32, 48))),
    "16-bit": lambda d: save_png(d / "g16.png", grey((32, 48)).astype(np.uint16) * 257),
    "RGBA": lambda d: save_png(d / "rgba.png", np.dstack([grey((32, 48))] * 3 + [grey((32, 48), 9)]), "RGBA"),
}


@pytest.mark.parametrize("wrap", ["repeat", "clamp"])
@pytest.mark.parametrize("name", list(HEIGHT_FILES))
def test_height_map_files(renderer, tmp_path, name, wrap):
    """Height maps of awkward shapes and encodings, written as PNG files and loaded through the
    scene (clbump.textures): every method renders finitely and matches its reference."""
    path = HEIGHT_FILES[name](tmp_path)
    h = clbump.load_height_map(path)
    assert h.dtype == np.float32 and np.all((h >= 0) & (h <= 1))
    sphere = shapes.uv_sphere(32, 16)
    for method in METHODS:
        scene = make_scene("sphere.obj", path, size=(40, 40), method=method, bump={"scale": 0.05, "wrap": wrap},
                           camera={"eye": [1.0, 2.0, 3.0]})
        assert_matches_reference(renderer, scene, sphere, h)
    if name in ("16-bit", "RGBA"):  # the same heights as the 8-bit file, so the same picture
        g8 = HEIGHT_FILES["8-bit"](tmp_path)
        np.testing.assert_allclose(h, clbump.load_height_map(g8), atol=1e-6)
        for method in METHODS:
            s = make_scene("sphere.obj", path, size=(40, 40), method=method, bump={"scale": 0.05, "wrap": wrap})
            a, _ = renderer.render(s, mesh=sphere)
            b, _ = renderer.render(s.with_(bump=Bump(g8, 0.05, wrap)), mesh=sphere)
            assert np.abs(a - b).max() <= 1e-6
    if name == "1x1":  # a single texel has no slope: the picture is the flat one
        for method in METHODS:
            s = make_scene("sphere.obj", path, size=(40, 40), method=method, bump={"scale": 0.05, "wrap": wrap})
            a, _ = renderer.render(s, mesh=sphere)
            b, _ = renderer.render(flat(s), mesh=sphere)
            assert np.abs(a - b).max() <= 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_constant_height_map_is_scale_zero(renderer, tmp_path, method):
    path = save_png(tmp_path / "const.png", np.full((16, 24), 179, np.uint8))
    scene = make_scene("torus.obj", path, size=(48, 48), method=method, bump={"scale": 0.5},
                       camera={"eye": [0.0, 3.0, 3.0]})
    a, _ = renderer.render(scene)
    b, _ = renderer.render(flat(scene))
    check_image(a, scene)
    assert np.abs(a - b).max() <= 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_steep_height_map(renderer, method, dimples):
    """scale 2 on a 2 x 2 plane: slopes up to ~12, |N'| dominated by the perturbation. Still
    finite, and every method matches its float64 reference."""
    scene = make_scene("plane.obj", "dimples.png", size=(48, 48), method=method, bump={"scale": 2.0},
                       camera={"eye": [0.3, 0.2, 3.0]}, light={"to_light": [0.4, 0.3, 1.0]})
    plane = shapes.plane(divisions=4)
    img, _ = assert_matches_reference(renderer, scene, plane, dimples)
    _, _, deg = clbump.geometry.triangle_derivatives(plane.positions, plane.uvs, plane.faces)
    assert not deg.any()
    assert img.std() > 0.1
