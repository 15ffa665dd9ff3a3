"""Blinn end to end: the OpenCL pipeline against the float64 reference and closed forms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import clbump
from clbump import camera, shapes
from conftest import compare_with_reference, make_scene

# Scenes of the suite: (mesh, bump, extra tables). Small images; the reference is O(pixels x triangles).
SUITE = {
    "cylinder-bricks": ("cylinder.obj", "bricks.png", {}),
    "cylinder-from-above-point-light": ("cylinder.obj", "bricks.png",
                                        {"camera": {"eye": [0.5, 3.0, 2.5]},
                                         "light": {"type": "point", "position": [2.0, 3.0, 1.0]}}),
    "sphere-dimples": ("sphere.obj", "dimples.png", {"camera": {"eye": [1.0, 2.0, 3.0]}}),
    "torus-bricks-clamp": ("torus.obj", "bricks.png", {"camera": {"eye": [0.0, 3.0, 3.0]},
                                                       "bump": {"wrap": "clamp", "scale": 0.05}}),
    "plane16-ramp": ("plane16.obj", "ramp_u.png", {"camera": {"eye": [0.3, 0.2, 3.0]}}),
    "plane-back-face": ("plane16.obj", "dimples.png", {"camera": {"eye": [0.4, -0.3, -3.0]},
                                                      "light": {"to_light": [0.3, 0.2, -1.0]}}),
    "inside-cylinder": ("cylinder.obj", "bricks.png", {"camera": {"eye": [0.0, 0.2, 0.3], "target": [0.0, 0.0, -1.0],
                                                                  "fov_y": 90.0},
                                                       "light": {"type": "point", "position": [0.0, 0.5, 0.0]}}),
    "transformed-ambient": ("sphere.obj", "bricks.png", {"mesh": {"transform": [2, 0, 0, 0.3, 0, 1, 0, 0, 0, 0, 1.5, 0,
                                                                                 0, 0, 0, 1]},
                                                         "camera": {"eye": [0.0, 0.0, 6.0]},
                                                         "material": {"ambient": 0.2, "albedo": 0.7},
                                                         "render": {"background": 0.25}}),
}


@pytest.mark.parametrize("name", list(SUITE))
def test_opencl_matches_float64_reference(renderer, name):
    mesh, bump, tables = SUITE[name]
    scene = make_scene(mesh, bump, size=(48, 40), **tables)
    img, ref, report, max_diff, differ = compare_with_reference(renderer, scene)
    assert report.drawn + report.clipped > 0
    assert max_diff <= 1e-3, f"{name}: max |OpenCL - reference| {max_diff} on same-triangle pixels"
    assert differ <= 0.005, f"{name}: {differ:.2%} of covered pixels differ in coverage"
    assert img.min() >= 0.0 and img.max() <= 1.0


def test_supersampling_matches_reference(renderer):
    scene = make_scene("sphere.obj", "dimples.png", size=(32, 32), render={"samples": 3})
    img, ref, *_ = compare_with_reference(renderer, scene)
    # coverage may differ at a few silhouette samples, each worth 1/9 of a pixel
    assert np.mean(np.abs(img - ref)) < 2e-4
    assert np.mean(np.abs(img - ref) > 1e-3) <= 0.005
    # and it is a real average: silhouette pixels take intermediate values
    single, _ = renderer.render(scene.with_(samples=1))
    assert np.sum((img > 0.02) & (single == 0.0)) > 0


def test_ramp_gives_the_exact_constant_normal(renderer):
    """Plane facing the camera, h = u exactly linear: N' = 4 N^ + F_u (N^ x P_v) with
    P_u = (2, 0, 0), P_v = (0, 2, 0), so n = unit(-F_u / 2, 0, 1) everywhere inside."""
    W = 64
    h = np.tile((np.arange(W) + 0.5) / W, (W, 1)).astype(np.float32)
    scale = 0.6
    L = np.array([1.0, 0.5, 2.0])
    scene = make_scene("plane.obj", "ramp_u.png", size=(64, 64), bump={"scale": scale, "wrap": "clamp"},
                       light={"to_light": L.tolist()}, camera={"eye": [0.0, 0.0, 2.5]})
    img, report = renderer.render(scene, height_map=h)
    n = np.array([-scale / 2, 0.0, 1.0])
    expected = 0.8 * max(0.0, n @ L / np.linalg.norm(n) / np.linalg.norm(L))
    ids = renderer.triangle_ids(scene)
    # pixels whose u is at least 2 texels from the clamped border
    c = np.arange(64) + 0.5
    fp = camera.focal_pixels(40.0, 64)
    u = ((c - 32) / fp * 2.5 + 1.0) / 2.0
    inner_cols = (u > 2.0 / W) & (u < 1 - 2.0 / W)
    inner = (ids >= 0) & inner_cols[None, :]
    assert inner.sum() > 1000
    assert np.abs(img[inner] - expected).max() <= 1e-4


def test_height_array_changed_in_place_is_uploaded_again(renderer):
    """A height array is compared bit for bit with the ones given before: an equal one
    (even another object) reuses its texture, one changed in place gets a new one, and
    a texture never reads the caller's array after the upload (the clamp wrap's padding
    is built on first use, from the texture's own copy)."""
    from clbump import Renderer
    h = np.random.default_rng(3).random((48, 64)).astype(np.float32)
    scene = make_scene("cylinder.obj", "bricks.png", size=(64, 64))
    r = Renderer()
    first, _ = r.render(scene, height_map=h)
    tex = r.texture_from_array(h)
    assert r.texture_from_array(h.copy()) is tex and r.texture_from_array(h.astype(np.float64)) is tex
    before = h.copy()
    h *= 0.25  # in place
    changed, _ = r.render(scene, height_map=h)
    assert r.texture_from_array(h) is not tex
    fresh, _ = Renderer().render(scene, height_map=h)
    assert changed.tobytes() == fresh.tobytes() and np.abs(changed - first).max() > 0.01
    # the first texture kept its own heights: the clamp padding it builds now is of them
    clamp = scene.with_(bump=dataclasses.replace(scene.bump, wrap="clamp"))
    again, _ = r.render(clamp, height_map=before)
    assert r.texture_from_array(before) is tex
    assert again.tobytes() == Renderer().render(clamp, height_map=before)[0].tobytes()


def test_scale_zero_is_plain_lambert(renderer):
    bumped = make_scene("torus.obj", "bricks.png", size=(48, 48), bump={"scale": 0.0}, camera={"eye": [0, 3, 3]})
    plain = make_scene("torus.obj", None, size=(48, 48), camera={"eye": [0, 3, 3]})
    a, _ = renderer.render(bumped)
    b, _ = renderer.render(plain)
    assert np.abs(a - b).max() <= 1e-6
    assert np.abs(a - clbump.reference.render_blinn(plain, clbump.load_mesh(plain.mesh_path))).max() <= 1e-4
    # and the bump does change the picture when scale is not zero
    c, _ = renderer.render(bumped.with_(bump=bumped.bump.__class__(bumped.bump.path, 0.05, "repeat")))
    assert np.abs(c - a).max() > 0.05


@pytest.mark.parametrize("segments", [64, 128])
def test_unbumped_sphere_matches_lambert_closed_form(renderer, segments):
    """Per pixel against the analytic sphere. Interpolated normals on a tessellation with
    angular step d = pi / rings differ from the sphere's by O(d^2): we allow albedo d^2 / 2
    (measured: 0.29 albedo d^2 at both resolutions), where the surface faces the eye
    (n . view >= 0.5; toward the silhouette the facets' sagitta moves the hit)."""
    rings = segments // 2
    mesh = shapes.uv_sphere(1.0, segments, rings)
    scene = make_scene("sphere.obj", None, size=(96, 96), camera={"eye": [0.5, 1.0, 4.0]},
                       light={"to_light": [1.0, 2.0, 3.0]})
    img, _ = renderer.render(scene, mesh=mesh)
    R = camera.view_basis(scene.camera.eye, scene.camera.target, scene.camera.up)
    fp = camera.focal_pixels(40.0, 96)
    r, c = np.mgrid[0:96, 0:96] + 0.5
    d = np.stack([(c - 48) / fp, -(r - 48) / fp, np.ones_like(c)], -1) @ R
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    e = np.array(scene.camera.eye)
    b = d @ e
    disc = b * b - (e @ e - 1.0)
    P = e + (-b - np.sqrt(np.maximum(disc, 0)))[..., None] * d
    L = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    expected = 0.8 * np.maximum(0.0, P @ L)
    inner = (disc > 0) & (-(P * d).sum(-1) >= 0.5)
    step = np.pi / rings
    assert inner.sum() > 2000
    assert np.abs(img - expected)[inner].max() <= 0.8 * step**2 / 2
    assert np.all(img[disc < -0.05] == 0.0)  # background well outside the silhouette


def test_shared_edges_are_watertight(renderer):
    """A plane in 512 triangles covers exactly the pixels the same plane in 2 covers, and
    shades them the same, with the camera placed so every grid edge (and every diagonal)
    passes exactly through pixel centres: the fill rule decides every one of them."""
    # fp = 64, eye 4 away: x_pix = 32 + 16 x - 0.5; grid vertices at 15.5 + 2 i (pixel centres)
    fov = float(np.degrees(2 * np.arctan(0.5)))
    cam = {"eye": [0.5 / 16, 0.5 / 16, 4.0], "target": [0.5 / 16, 0.5 / 16, 0.0], "fov_y": fov}
    few = make_scene("plane.obj", "dimples.png", size=(64, 64), camera=cam)
    many = make_scene("plane16.obj", "dimples.png", size=(64, 64), camera=cam)
    ids_few, ids_many = renderer.triangle_ids(few), renderer.triangle_ids(many)
    assert np.array_equal(ids_few >= 0, ids_many >= 0)
    inside = ids_few >= 0
    assert inside.sum() == 32 * 32  # the plane spans pixels 16..47 exactly: edges at 15.5 and 47.5 ... half in
    a, _ = renderer.render(few)
    b, _ = renderer.render(many)
    assert np.abs(a - b).max() <= 1e-5
    # every triangle of the fine plane owns the pixels its interior holds: no pixel double-claimed or lost
    counts = np.bincount(ids_many[inside], minlength=512)
    assert counts.sum() == inside.sum() and counts.max() <= 4


@pytest.mark.parametrize("divisions, width_px, size, centre", [
    (64, 90, 512, (450, 450)),      # 32 image pixels per triangle: rasterize_small draws them
    (256, 300, 1024, (800, 800)),   # 4: setup draws them (SMALL_IN_SETUP)
])
def test_a_fine_grid_far_from_the_image_origin_has_no_holes(renderer, divisions, width_px, size, centre):
    """Pixel-sized triangles hundreds of pixels from the image's origin: every pixel centre
    inside the grid is covered, and by the triangle the tile rasterizer gives it too (each
    sample's owner must not depend on which rasterizer draws its triangle). Before the edges'
    products were rounded once (raster.cl, coverage_edge_lanes) and the boxes widened by
    COVERAGE_PAD, these grids had 111 and 2768 holes showing the background, and the 1M
    torus at 1024 x 1024 showed a farther surface at 492 pixels."""
    grid = shapes.plane(size=2.0, divisions=divisions)
    f = size / 2 / np.tan(np.radians(20.0))  # focal length in pixels at fov_y 40
    dist = 2.0 * f / width_px
    tx, ty = (centre[0] - size / 2) / f * dist, -(centre[1] - size / 2) / f * dist
    scene = make_scene("plane16.obj", None, size=(size, size), method="emboss").with_(
        eye=(-tx, -ty, dist), target=(-tx, -ty, 0.0), fov_y=40.0)
    ids = clbump.Renderer(renderer.rt).triangle_ids(scene, mesh=grid)
    ys, xs = np.nonzero(ids >= 0)
    assert abs((xs.max() - xs.min()) - width_px) <= 2 and abs((ys.mean() - centre[1])) <= 2
    inner = np.zeros_like(ids, dtype=bool)
    inner[ys.min() + 2:ys.max() - 1, xs.min() + 2:xs.max() - 1] = True  # the grid's square, less a rim
    assert np.count_nonzero(inner & (ids < 0)) == 0
    # every triangle binned for raster_tiles instead (boxes of more than 4 pixels are large)
    tiled = clbump.Renderer(renderer.rt)
    frame = tiled.frame_for(tiled.device_mesh(grid, False), size, size)
    frame.raster_defines = dict(frame.raster_defines, SMALL=4)
    assert np.array_equal(tiled.triangle_ids(scene, mesh=grid), ids)


def test_same_render_twice_is_bitwise_identical(renderer):
    for scene in (make_scene("sphere.obj", "bricks.png", size=(64, 64)),
                  make_scene("cylinder.obj", "bricks.png", size=(40, 40), render={"samples": 2})):
        a, _ = renderer.render(scene)
        b, _ = clbump.Renderer().render(scene)
        assert a.tobytes() == b.tobytes()


def test_near_plane_clips_and_nothing_wraps_behind_the_eye(renderer):
    """A floor that extends behind the eye, seen from just above it: triangles under the
    eye cross the near plane and are drawn in part, the ones behind are culled, and
    nothing from behind the eye wraps into the sky."""
    floor = shapes.plane(size=20.0, divisions=16)  # z = 0, R = 14.1
    scene = make_scene("plane.obj", None, size=(64, 64),
                       camera={"eye": [0.0, 0.0, 0.05], "target": [0.0, 1.0, 0.05], "up": [0.0, 0.0, 1.0]},
                       light={"to_light": [0.0, 0.0, 1.0]})
    img, rep = renderer.render(scene, mesh=floor)
    assert rep.drawn + rep.clipped + rep.culled == rep.triangles == 512
    assert rep.clipped > 0 and rep.culled > 0 and rep.drawn > 0
    assert rep.degenerate_uv == 0
    assert {"setup", "bin", "rasterize", "shade", "readback"} <= set(rep.stage_ms)
    assert all(v >= 0 for v in rep.stage_ms.values())
    assert rep.passes == ["blinn"]
    ids = renderer.triangle_ids(scene, mesh=floor)
    # the far edge (y = 10) is 0.3 degrees below the horizon: rows up to 31 are sky
    assert np.all(ids[:32] == -1)
    assert np.all(ids[33:] >= 0)
    assert np.allclose(img[33:], 0.8, atol=1e-5)  # light straight above the floor
    # the rows next to the bottom see the triangles that cross the near plane
    p = floor.positions
    near = camera.NEAR_FRACTION * floor.bounding_sphere()[1]
    crossing = np.flatnonzero((p[floor.faces][:, :, 1] < near).any(1) & (p[floor.faces][:, :, 1] >= near).any(1))
    assert np.isin(ids[-1], crossing).all()


def test_camera_close_to_a_huge_mesh_sees_it(renderer):
    """The near plane scales with the mesh (1e-5 of its radius): one unit above a plane
    1e4 across, looking down, the whole image is plane, lit as Lambert says."""
    plane = shapes.plane(size=1e4, divisions=2)
    scene = make_scene("plane.obj", None, size=(32, 32), camera={"eye": [0.3, 0.2, 1.0], "target": [0.3, 0.2, 0.0]},
                       light={"to_light": [0.0, 0.6, 0.8]})
    img, rep = renderer.render(scene, mesh=plane)
    assert np.all(renderer.triangle_ids(scene, mesh=plane) >= 0)
    assert np.allclose(img, 0.8 * 0.8, atol=1e-5)


@pytest.mark.parametrize("method", ["blinn", "emboss", "normalmap"])
def test_a_moving_light_reuses_visibility_and_gives_the_same_bits(renderer, method):
    scene = make_scene("torus.obj", "bricks.png", size=(48, 40), method=method, camera={"eye": [0, 3, 3]})
    r = clbump.Renderer(renderer.rt)
    _, first = r.render(scene)
    assert not first.reused_visibility and "rasterize" in first.stage_ms
    lit = scene.with_(to_light=(-1.0, 0.5, 0.2))
    img, rep = r.render(lit)
    assert rep.reused_visibility and "rasterize" not in rep.stage_ms
    assert (rep.drawn, rep.clipped, rep.culled) == (first.drawn, first.clipped, first.culled)
    fresh, _ = clbump.Renderer(renderer.rt, reuse_visibility=False).render(lit)
    assert img.tobytes() == fresh.tobytes()
    # a new camera, or supersampling, rasterizes again
    _, rep = r.render(lit.with_(eye=(0.0, 2.9, 3.1)))
    assert not rep.reused_visibility
    _, rep = r.render(lit.with_(eye=(0.0, 2.9, 3.1), samples=2))
    assert not rep.reused_visibility


@pytest.mark.parametrize("host_images", [False, True])
def test_a_frame_that_reuses_visibility_reads_back_only_the_image(renderer, monkeypatch, host_images):
    """Its counts are those of the frame that drew the visibility: a light-only frame
    copies nothing but the image off the device (and triangle_ids' visibility serves too),
    and nothing at all where the kernels write the host's array (runtime.host_images)."""
    if host_images and not renderer.rt.host_images:
        pytest.skip(f"this device's kernels do not write host arrays ({renderer.rt.describe()})")
    monkeypatch.setattr(renderer.rt, "host_images", host_images)
    scene = make_scene("torus.obj", "bricks.png", size=(40, 32), camera={"eye": [0, 3, 3]})
    r = clbump.Renderer(renderer.rt)
    copies = []
    enqueue_copy = renderer.rt.cl.enqueue_copy

    def counted(queue, dest, src, **kw):
        copies.append(dest.nbytes if isinstance(dest, np.ndarray) else None)
        return enqueue_copy(queue, dest, src, **kw)

    monkeypatch.setattr(renderer.rt.cl, "enqueue_copy", counted)
    image = [] if host_images else [40 * 32 * 4]
    _, first = r.render(scene)
    assert copies[-1 - len(image):] == [16] + image  # the counts, then the image unless written in place
    for scene_i in [scene.with_(to_light=(-1.0, 0.5, 0.2)), scene.with_(to_light=(0.3, 1.0, 0.4))]:
        n = len(copies)
        _, rep = r.render(scene_i)
        assert rep.reused_visibility and copies[n:] == image
        assert (rep.drawn, rep.clipped, rep.culled, rep.tile_pairs) == (
            first.drawn, first.clipped, first.culled, first.tile_pairs)
    moved = scene.with_(eye=(0.2, 3.0, 3.0))
    r.triangle_ids(moved)
    n = len(copies)
    _, rep = r.render(moved)
    assert rep.reused_visibility and copies[n:] == image
    _, full = clbump.Renderer(renderer.rt, reuse_visibility=False).render(moved)
    assert (rep.drawn, rep.clipped, rep.culled, rep.tile_pairs) == (full.drawn, full.clipped, full.culled,
                                                                   full.tile_pairs)


def test_returned_images_never_change_and_their_memory_is_reused_once_let_go(renderer):
    """Renderer.render's ImagePool: an image still referred to, or a view of it, keeps its
    pixels; one let go gives its memory to the next frame of that size."""
    from clbump.render import ImagePool

    scene = make_scene("torus.obj", "bricks.png", size=(48, 40), camera={"eye": [0, 3, 3]})
    lights = [(-1.0, 0.5, 0.2), (0.3, 1.0, 0.4), (0.8, -0.2, 1.0), (0.0, 0.3, 1.0)]
    r = clbump.Renderer(renderer.rt)
    r._images = ImagePool(min_bytes=0)
    fresh = clbump.Renderer(renderer.rt, reuse_visibility=False)
    expected = [fresh.render(scene.with_(to_light=L))[0] for L in lights]

    first, _ = r.render(scene.with_(to_light=lights[0]))
    second, _ = r.render(scene.with_(to_light=lights[1]))
    third, _ = r.render(scene.with_(to_light=lights[2]))  # both earlier images are held: a new array
    assert not np.shares_memory(first, second) and not np.shares_memory(third, first)
    assert not np.shares_memory(third, second)
    for img, want in zip((first, second, third), expected):
        assert img.tobytes() == want.tobytes()

    view = second[5:, 3:]  # the view keeps the second image's memory in use
    address = first.ctypes.data
    del first, second
    fourth, _ = r.render(scene.with_(to_light=lights[3]))
    # the first image's array, let go, is reused (the pool's own array: malloc alone might
    # also hand back the freed address)
    assert fourth.ctypes.data == address and any(fourth.base.memory is entry.memory for entry in r._images._kept[40, 48])
    assert fourth.tobytes() == expected[3].tobytes()
    assert view.tobytes() == expected[1][5:, 3:].tobytes() and third.tobytes() == expected[2].tobytes()
    # images under min_bytes are separate arrays
    small = clbump.Renderer(renderer.rt)
    small._images = ImagePool(min_bytes=1 << 30)
    a, _ = small.render(scene)
    b, _ = small.render(scene.with_(to_light=lights[1]))
    assert not np.shares_memory(a, b)


def test_kept_image_memory_keeps_its_device_buffer(renderer, monkeypatch):
    """Where the kernels write the returned array itself, the device buffer around a kept
    array is made once, not each frame (ImagePool.device_buffer); an array not kept gets a
    buffer of its own, released after its frame. The images are the same bits either way."""
    if not renderer.rt.host_images:
        pytest.skip(f"this device's kernels do not write host arrays ({renderer.rt.describe()})")
    scene = make_scene("torus.obj", "bricks.png", size=(48, 40), camera={"eye": [0, 3, 3]})
    lights = [(-1.0, 0.5, 0.2), (0.3, 1.0, 0.4), (0.8, -0.2, 1.0), (0.0, 0.3, 1.0)] * 2
    made = []
    make = renderer.rt.host_buffer

    def counting(array):
        made.append(array.ctypes.data)
        return make(array)

    fresh = clbump.Renderer(renderer.rt, reuse_visibility=False)
    expected = [fresh.render(scene.with_(to_light=L))[0].tobytes() for L in lights]
    r = clbump.Renderer(renderer.rt)
    monkeypatch.setattr(r.rt, "host_buffer", counting)
    image = None
    for L, want in zip(lights, expected):  # the loop holds the last image while the next is drawn:
        image, _ = r.render(scene.with_(to_light=L))  # two arrays alternate
        assert image.tobytes() == want
    assert len(made) == 2 and len(set(made)) == 2
    held = [image] + [r.render(scene.with_(to_light=L))[0] for L in lights[:2]]  # both kept arrays held
    assert len(made) == 3 and not np.shares_memory(held[1], held[2])
    assert held[1].tobytes() == expected[0] and held[2].tobytes() == expected[1]


def test_bins_that_overflow_are_grown_and_the_frame_redrawn(renderer):
    scene = make_scene("cylinder.obj", "bricks.png", size=(192, 192), method="emboss")  # large triangles
    r = clbump.Renderer(renderer.rt)
    reference_image, ref = r.render(scene)
    (dm,) = r._meshes.values()
    frame = r.frame_for(dm, 192, 192)
    frame.grow_bins(r.rt, 8)  # far fewer than the frame's (triangle, tile) pairs
    frame.visibility_of = None
    img, rep = r.render(scene.with_(to_light=(1.0, 1.0, 1.0)))
    assert frame.bin_capacity >= rep.tile_pairs > 8
    assert img.tobytes() == reference_image.tobytes()
