"""The kernels' builds give the same bits.

The shading kernels' three builds: runs of 4 x 2 pixels in float8 lanes visiting one
triangle at a time (-DLANES=8) or all their lanes at once, each gathering its own triangle
(-DLANES=8 -DGATHER), and one pixel per work-item (-DLANES=1) compute the same floats in
the same order, so they must give the same bits, whatever the runs hold (one triangle,
several, background, the short runs at the right and bottom edges of an image whose
width is not a multiple of 4 or height not even). So must the builds of large meshes
(prefetching, streaming stores) and raster.cl's with and without the small triangles
drawn by setup (-DSMALL_IN_SETUP), and the fetches with their texel index in float
(-DTAP_INDEX_IN_FLOAT) or their taps loaded by gathers (-DTAP_GATHER)."""

from __future__ import annotations

import numpy as np
import pytest

import clbump
from clbump import pipeline, runtime, shapes
from conftest import make_scene

@pytest.fixture
def built_kernels(renderer, monkeypatch):
    """(entry, defines) of every kernel the runtime hands out while the test runs, in order."""
    built = []
    kernel = renderer.rt.kernel
    monkeypatch.setattr(renderer.rt, "kernel", lambda name, entry, defines=None: (
        built.append((entry, dict(defines or {}))), kernel(name, entry, defines))[1])
    return built


CASES = [
    # (mesh, texture, size, tables)
    ("cylinder.obj", "bricks.png", (67, 45), {}),
    ("sphere.obj", "dimples.png", (40, 33), {"bump": {"wrap": "clamp"}}),
    ("torus.obj", "bricks.png", (64, 64), {"camera": {"eye": [0.0, 3.0, 3.0]},
                                          "light": {"type": "point", "position": [1.0, 2.0, 2.0]}}),
    ("plane.obj", "bricks.png", (29, 64), {"render": {"samples": 2}}),
    ("sphere.obj", None, (24, 17), {}),
]


FETCH_CASES = CASES[:2] + CASES[3:4]  # repeat and clamp wraps, and supersampled


def fetch_scene(method, mesh, texture, size, tables):
    """A CASES scene whose method runs every pass it has: emboss with a texture with
    --normalize, so that its fetch of 1/|N'| runs too."""
    tables = {k: dict(v) for k, v in tables.items()}
    if method == "emboss" and texture is not None:
        tables.setdefault("render", {})["normalize"] = True
    return make_scene(mesh, texture, size=size, method=method, **tables)


@pytest.mark.parametrize("method", ["blinn", "emboss", "normalmap"])
@pytest.mark.parametrize("mesh,texture,size,tables", CASES, ids=lambda c: c if isinstance(c, str) else None)
def test_lanes_give_the_same_bits_as_one_pixel_per_work_item(renderer, method, mesh, texture, size, tables):
    scene = fetch_scene(method, mesh, texture, size, tables)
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
    runs = ids.reshape(20, 2, 12, 4).swapaxes(1, 2)  # the 4 x 2 runs
    mixed = np.array([len(set(r[r >= 0])) for r in runs.reshape(-1, 8)])
    assert (mixed >= 3).sum() > 20  # the case this test is about
    for method in ("blinn", "emboss", "normalmap"):
        s = scene.with_(method=method)
        wide, _ = clbump.Renderer(renderer.rt, lanes=8).render(s, mesh=mesh)
        narrow, _ = clbump.Renderer(renderer.rt, lanes=1).render(s, mesh=mesh)
        gathered, _ = clbump.Renderer(renderer.rt, lanes="gather").render(s, mesh=mesh)
        assert wide.tobytes() == narrow.tobytes() == gathered.tobytes(), method


@pytest.mark.parametrize("light", [{}, {"type": "point", "position": [1.0, 2.0, 2.0]}], ids=["directional", "point"])
def test_corners_of_records_give_the_same_bits(renderer, light):
    """Blinn's gathered build reads each triangle's corners from its record (shade.cl, corner
    records), the others from the vertices: the same bits where the record's bump flag is off
    (UV-degenerate triangles) and where the corners' normals cancel, whose fallback to the
    geometric normal then loads the face the records left out (a directional light)."""
    torus = shapes.torus(segments=48, rings=24)
    corners = torus.faces.reshape(-1)  # each triangle its own three vertices
    uvs, normals = torus.uvs[corners].reshape(-1, 3, 2), torus.normals[corners].reshape(-1, 3, 3)
    uvs[0::5, 1] = uvs[0::5, 0]  # zero UV area: no P_u, P_v
    normals[1::5] = 0.0  # nothing to interpolate
    mesh = clbump.Mesh(torus.positions[corners], normals.reshape(-1, 3), uvs.reshape(-1, 2),
                       np.arange(len(corners)).reshape(-1, 3), source="<unwelded torus>")
    scene = make_scene("torus.obj", "bricks.png", size=(64, 48), camera={"eye": [0.0, 3.0, 3.0]}, light=light)
    images = {}
    for lanes in (1, 8, "gather"):
        images[lanes], report = clbump.Renderer(renderer.rt, lanes=lanes).render(scene, mesh=mesh)
        assert report.degenerate_uv == len(uvs[0::5])
    ids = renderer.triangle_ids(scene, mesh=mesh)
    assert (ids % 5 == 0).sum() > 50 and (ids % 5 == 1).sum() > 50  # both kinds are seen
    assert np.isfinite(images[1]).all() and np.ptp(images[1][ids % 5 == 1]) > 0.1
    assert images["gather"].tobytes() == images[1].tobytes() == images[8].tobytes()


def test_prefetching_gives_the_same_bits(renderer, monkeypatch, built_kernels):
    """The gathered build of a large mesh prefetches the next run's triangle data
    (-DPREFETCH_NEXT): here forced on a small one, whose runs' next runs hold background,
    several triangles, or lie past the image's right edge (95 is not a multiple of 4)."""
    mesh = shapes.subdivide(shapes.torus(segments=64, rings=32), 1)
    scene = make_scene("torus.obj", "bricks.png", size=(95, 64), camera={"eye": [0.0, 3.0, 3.0]})
    least = pipeline.PREFETCH_MIN_TRIANGLES
    assert mesh.n_faces < least  # so it takes the forcing
    ids = renderer.triangle_ids(scene, mesh=mesh)
    assert 0.15 < (ids >= 0).mean() < 0.9 and len(np.unique(ids)) > 1000
    built = built_kernels
    for method in ("blinn", "emboss", "normalmap"):
        s = scene.with_(method=method)
        plain, _ = clbump.Renderer(renderer.rt, lanes="gather").render(s, mesh=mesh)
        assert not any(d.get("PREFETCH_NEXT") for _, d in built)
        monkeypatch.setattr(pipeline, "PREFETCH_MIN_TRIANGLES", mesh.n_faces)
        prefetching, _ = clbump.Renderer(renderer.rt, lanes="gather").render(s, mesh=mesh)
        assert any(d.get("PREFETCH_NEXT") and d.get("GATHER") for _, d in built), method
        monkeypatch.setattr(pipeline, "PREFETCH_MIN_TRIANGLES", least)
        built.clear()
        assert np.isfinite(plain).all() and plain.max() > 0.5
        assert prefetching.tobytes() == plain.tobytes(), method


@pytest.mark.parametrize("lanes", [8, "gather", 1])
@pytest.mark.parametrize("method", ["blinn", "emboss", "normalmap"])
@pytest.mark.parametrize("mesh,texture,size,tables", FETCH_CASES, ids=lambda c: c if isinstance(c, str) else None)
def test_the_texel_index_in_float_gives_the_same_bits(renderer, monkeypatch, built_kernels, lanes, method, mesh,
                                                      texture, size, tables):
    """-DTAP_INDEX_IN_FLOAT computes a fetch's texel index in float32 (clbump.h,
    TAP_INDEX_LANES): exact below 2**24, so the same bits as the integer index, with
    either wrap mode and supersampled."""
    scene = fetch_scene(method, mesh, texture, size, tables)
    in_float, _ = clbump.Renderer(renderer.rt, lanes=lanes).render(scene)
    assert any(d.get("TAP_INDEX_IN_FLOAT") for _, d in built_kernels)
    built_kernels.clear()
    monkeypatch.setattr(pipeline, "tap_index_in_float", lambda tex: False)
    in_int, _ = clbump.Renderer(renderer.rt, lanes=lanes).render(scene)
    assert built_kernels and not any(d.get("TAP_INDEX_IN_FLOAT") for _, d in built_kernels)
    assert np.isfinite(in_int).all() and np.ptp(in_int) > 0.3  # bumps shaded, not a flat image
    assert in_float.tobytes() == in_int.tobytes()


@pytest.mark.parametrize("lanes", [8, "gather"])
@pytest.mark.parametrize("method", ["blinn", "emboss", "normalmap"])
@pytest.mark.parametrize("mesh,texture,size,tables", FETCH_CASES, ids=lambda c: c if isinstance(c, str) else None)
def test_taps_loaded_by_gathers_give_the_same_bits(renderer, monkeypatch, built_kernels, lanes, method, mesh,
                                                   texture, size, tables):
    """-DTAP_GATHER loads a fetch's taps by AVX2 gathers (clbump.h) in the 8-lane builds:
    the same values, so the same bits as the loads, with either wrap mode and
    supersampled. (Where the device compiler has no AVX2 the kernels keep the loads,
    and this compares the loads with themselves.)"""
    scene = fetch_scene(method, mesh, texture, size, tables)
    images = {}
    for gathers in (True, False):
        monkeypatch.setattr(renderer.rt, "fast_gathers", gathers)
        monkeypatch.setattr(renderer.rt, "float_tap_gathers", gathers)
        built_kernels.clear()
        images[gathers], _ = clbump.Renderer(renderer.rt, lanes=lanes).render(scene)
        shading = [d for _, d in built_kernels if d.get("LANES") == 8]
        assert shading and all(bool(d.get("TAP_GATHER")) == gathers for d in shading)
    assert np.isfinite(images[True]).all() and np.ptp(images[True]) > 0.3
    assert images[True].tobytes() == images[False].tobytes()


@pytest.mark.parametrize("lanes", [8, "gather"])
@pytest.mark.parametrize("method", ["blinn", "emboss", "normalmap"])
@pytest.mark.parametrize("mesh,texture,size,tables", FETCH_CASES, ids=lambda c: c if isinstance(c, str) else None)
def test_taps_gathered_8_lanes_at_once_give_the_same_bits(renderer, monkeypatch, built_kernels, lanes, method, mesh,
                                                          texture, size, tables):
    """-DTAP_GATHER_512 gathers a row's taps for all 8 lanes in one AVX-512 gather (clbump.h), each
    method forced to it and away from it: the same bits as 4 lanes a gather. (Where the device
    compiler has no AVX-512 both builds take the 4-lane gathers.)"""
    scene = fetch_scene(method, mesh, texture, size, tables)
    monkeypatch.setattr(renderer.rt, "fast_gathers", True)
    monkeypatch.setattr(renderer.rt, "float_tap_gathers", True)
    launch = pipeline.launch_shading
    images = {}
    for wide in (True, False):
        monkeypatch.setattr(pipeline, "launch_shading",
                            lambda *a, wide_taps=True, _w=wide, **k: launch(*a, wide_taps=_w, **k))
        built_kernels.clear()
        images[wide], _ = clbump.Renderer(renderer.rt, lanes=lanes).render(scene)
        # (the passes' builds; blinn's corner records come from the build its pass has unforced)
        shading = [d for entry, d in built_kernels if d.get("LANES") == 8 and entry != "corner_records"]
        assert shading and all(d.get("TAP_GATHER") and bool(d.get("TAP_GATHER_512")) == wide for d in shading)
    assert np.isfinite(images[True]).all() and np.ptp(images[True]) > 0.3
    assert images[True].tobytes() == images[False].tobytes()


def test_blinn_gathers_8_lanes_at_once_only_where_it_prefetches(renderer, monkeypatch, built_kernels):
    """Emboss's and normalmap's passes gather 8 lanes' taps at once; blinn's, bound by its
    arithmetic, only in the prefetching build of a large mesh, which waits on memory."""
    monkeypatch.setattr(renderer.rt, "fast_gathers", True)
    monkeypatch.setattr(renderer.rt, "float_tap_gathers", True)
    mesh = shapes.torus(segments=48, rings=24)
    wide = {}
    for least in (10 ** 9, 1):
        monkeypatch.setattr(pipeline, "PREFETCH_MIN_TRIANGLES", least)
        for method in ("blinn", "emboss", "normalmap"):
            built_kernels.clear()
            clbump.Renderer(renderer.rt, lanes="gather").render(fetch_scene(method, "torus.obj", "bricks.png", (64, 64), {}),
                                                                mesh=mesh)
            (d,) = {tuple(sorted(d.items())): d for _, d in built_kernels if d.get("GATHER")}.values()
            wide[method, bool(d.get("PREFETCH_NEXT"))] = bool(d.get("TAP_GATHER_512"))
    assert wide == {("blinn", False): False, ("blinn", True): True, ("emboss", False): True, ("emboss", True): True,
                    ("normalmap", False): True, ("normalmap", True): True}


def test_gathers_are_asked_for_only_where_they_are_fast():
    fast = runtime.fast_gathers
    assert fast(True, "GenuineIntel", "Not affected")
    assert fast(True, "GenuineIntel", "Vulnerable: No microcode")
    assert not fast(True, "GenuineIntel", "Mitigation: Microcode")  # Downfall's fix slows gathers
    assert not fast(True, "GenuineIntel", None)  # no word from the kernel: keep the loads
    assert not fast(True, "AuthenticAMD", "Not affected")  # Zen microcodes its gathers
    assert not fast(False, "Intel(R) Corporation", "Not affected")  # not the CPU device
    assert fast(True, "AuthenticAMD", None, env="1") and not fast(True, "GenuineIntel", "Not affected", env="0")


def test_emboss_gathers_its_float_taps_on_more_cpus():
    """Emboss's taps are single floats: gathered on AMD's family 26 (Zen 5) and later, not on
    Zen 3 (family 25) or where the family is not known; the variable overrides either way."""
    rule = runtime.float_tap_gathers
    zen = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: {}\nmodel\t\t: 2\n"
    assert rule(True, "AuthenticAMD", zen.format(26))
    assert rule(True, "AuthenticAMD", zen.format(27))
    assert not rule(True, "AuthenticAMD", zen.format(25))
    assert not rule(True, "AuthenticAMD", None)  # no word of the family: keep the loads
    assert not rule(False, "AuthenticAMD", zen.format(26))  # not the CPU device
    assert not rule(True, "GenuineIntel", zen.format(26))
    assert not rule(True, "AuthenticAMD", zen.format(26), env="0")
    assert rule(True, "GenuineIntel", None, env="1")


@pytest.mark.parametrize("lanes", [8, "gather"])
def test_only_emboss_gathers_where_only_float_taps_are_fast(renderer, monkeypatch, built_kernels, lanes):
    """With gathers fast for single floats only (Zen 5), emboss's pass is built with them in the
    8-lane build and without in the build where each lane shades its own triangle, blinn's and
    normalmap's passes without in both; emboss's image is the same bits as loaded."""
    images = {}
    for float_gathers in (True, False):
        monkeypatch.setattr(renderer.rt, "fast_gathers", False)
        monkeypatch.setattr(renderer.rt, "float_tap_gathers", float_gathers)
        for method in ("blinn", "emboss", "normalmap"):
            built_kernels.clear()
            img, _ = clbump.Renderer(renderer.rt, lanes=lanes).render(
                fetch_scene(method, "sphere.obj", "bricks.png", (64, 64), {}))
            passes = [d for entry, d in built_kernels if d.get("LANES") == 8 and entry != "corner_records"]
            gathered = float_gathers and method == "emboss" and lanes == 8
            assert passes and all(bool(d.get("TAP_GATHER")) == gathered for d in passes)
            if method == "emboss":
                images[float_gathers] = img
    assert np.ptp(images[True]) > 0.3 and images[True].tobytes() == images[False].tobytes()


def test_the_texel_index_is_in_float_only_where_float32_holds_every_index():
    class Tex:  # the padded texture has (width + 6) x (height + 6) texels
        def __init__(self, width, height):
            self.width, self.height = width, height
    assert pipeline.tap_index_in_float(Tex(320, 1024))
    assert pipeline.tap_index_in_float(Tex(4090, 4090))  # 4096 x 4096 padded: indices up to 2**24 - 1
    assert not pipeline.tap_index_in_float(Tex(4091, 4090))
    assert not pipeline.tap_index_in_float(Tex(1 << 24, 1))
    assert not pipeline.tap_index_in_float(None)  # no texture: no fetch to build for


def test_only_the_gathered_build_of_a_large_mesh_prefetches():
    n = pipeline.PREFETCH_MIN_TRIANGLES
    assert pipeline.shading_defines("gather", n) == {"LANES": 8, "GATHER": True, "PREFETCH_NEXT": True}
    assert pipeline.shading_defines("gather", n - 1) == {"LANES": 8, "GATHER": True}
    assert pipeline.shading_defines(8, 1 << 20) == {"LANES": 8}
    assert pipeline.shading_defines(1, 1 << 20) == {"LANES": 1}


def test_lanes_are_chosen_by_pixels_per_triangle(renderer, monkeypatch, built_kernels):
    for taps_gathered, g in ((False, 48), (True, 16)):
        assert g == (pipeline.GATHER_MAX_PIXELS_TAPS_GATHERED if taps_gathered
                     else pipeline.GATHER_MAX_PIXELS_PER_TRIANGLE)
        assert pipeline.shading_build(1024, 1024, 1024, taps_gathered) == 8
        assert pipeline.shading_build(1024, 1024, 1 << 20, taps_gathered) == "gather"
        assert pipeline.shading_build(g * 100, 1, 100, taps_gathered) == "gather"
        assert pipeline.shading_build(g * 100 + 1, 1, 100, taps_gathered) == 8
    # what a frame builds and launches: the cylinder's 1024 triangles at g and at g + 1/128
    # pixels per triangle (g as this device loads its taps), each method's shading kernel
    g = pipeline.gather_max_pixels(renderer.rt.fast_gathers)
    built, launched = built_kernels, []
    launch_runs = pipeline.Events.launch_runs
    monkeypatch.setattr(pipeline.Events, "launch_runs", lambda ev, stage, k, cols, rows, *a: (
        launched.append((k.function_name, cols, rows)), launch_runs(ev, stage, k, cols, rows, *a))[1])
    shading = {"blinn": "shade_blinn", "emboss": "emboss_fused", "normalmap": "shade_normalmap"}
    for size, build in (((8 * g, 128), "gather"), ((8 * g + 1, 128), 8)):
        for method, entry in shading.items():
            built.clear(), launched.clear()
            scene = make_scene("cylinder.obj", "bricks.png", size=size, method=method)
            clbump.Renderer(renderer.rt).render(scene)
            (defines,) = [d for e, d in built if e == entry]
            assert defines["LANES"] == 8 and bool(defines.get("GATHER")) == (build == "gather"), (size, method)
            assert launched == [(entry, 4, 2)], (size, method)
    for method, entry in shading.items():  # forced: one pixel per work-item
        built.clear(), launched.clear()
        clbump.Renderer(renderer.rt, lanes=1).render(make_scene("cylinder.obj", "bricks.png", size=(64, 64), method=method))
        assert [d["LANES"] for e, d in built if e == entry] == [1] and launched == [(entry, 1, 1)], method
    with pytest.raises(ValueError, match="lanes"):
        clbump.Renderer(renderer.rt, lanes=4)
    with pytest.raises(ValueError, match="lanes"):
        clbump.Renderer(renderer.rt, lanes="8")


def _torus_893():
    """893 triangles, a subdivided torus less 3: 111 whole groups of 8 and a partial one."""
    mesh = shapes.subdivide(shapes.torus(segments=16, rings=7), 1)  # 896 triangles
    return clbump.Mesh(mesh.positions, mesh.normals, mesh.uvs, mesh.faces[:-3])


def test_streaming_setup_stores_give_the_same_bits(renderer, monkeypatch, built_kernels):
    """Setup's non-temporal stores for large meshes (-DSTREAM_STORES), forced on a small
    one whose triangle count is not a multiple of setup's 8 per work-item: the same
    visibility and images, built only from STREAM_STORES_MIN_TRIANGLES triangles."""
    mesh = _torus_893()
    assert mesh.n_faces % 8 == 5 and mesh.n_faces < pipeline.STREAM_STORES_MIN_TRIANGLES
    # 128 x 96: 14 image pixels per triangle, where setup does not draw (it would not stream)
    scene = make_scene("torus.obj", "bricks.png", size=(128, 96), method="blinn", camera={"eye": [0.0, 3.0, 3.0]})
    assert not pipeline.raster_defines(mesh.n_faces, 128, 96)["SMALL_IN_SETUP"]
    built = built_kernels
    plain_ids = clbump.Renderer(renderer.rt).triangle_ids(scene, mesh=mesh)
    plain, _ = clbump.Renderer(renderer.rt, reuse_visibility=False).render(scene, mesh=mesh)
    assert [d.get("STREAM_STORES") for e, d in built if e == "setup_triangles"] == [False, False]
    monkeypatch.setattr(pipeline, "STREAM_STORES_MIN_TRIANGLES", mesh.n_faces)
    built.clear()
    ids = clbump.Renderer(renderer.rt).triangle_ids(scene, mesh=mesh)
    streamed, _ = clbump.Renderer(renderer.rt, reuse_visibility=False).render(scene, mesh=mesh)
    assert [d.get("STREAM_STORES") for e, d in built if e == "setup_triangles"] == [True, True]
    assert 0.2 < (ids >= 0).mean() and len(np.unique(ids)) > 200
    assert np.array_equal(ids, plain_ids)
    assert streamed.tobytes() == plain.tobytes()


RASTER_ENTRIES = {"setup_triangles", "bin_offsets", "bin_fill", "raster_tiles", "rasterize_small"}
SMALL_IN_SETUP_ENTRIES = RASTER_ENTRIES - {"rasterize_small"} | {"clear_visibility"}


def _small_in_setup(monkeypatch, on: bool):
    """Force -DSMALL_IN_SETUP on (every size) or off."""
    monkeypatch.setattr(pipeline, "SMALL_IN_SETUP_MAX_PIXELS_PER_TRIANGLE", 10 ** 9 if on else 0)


@pytest.mark.parametrize("large", [False, True])
@pytest.mark.parametrize("small", [False, True])
def test_raster_kernels_of_a_mesh_share_one_build(renderer, monkeypatch, built_kernels, large, small):
    """raster.cl's kernels take the same -D options for a frame (its mesh's STREAM_STORES,
    which only setup uses, and SMALL_IN_SETUP), so a frame builds the source once; with
    SMALL_IN_SETUP and one sample, the small triangles' kernel gives way to a clearing."""
    if large:
        monkeypatch.setattr(pipeline, "STREAM_STORES_MIN_TRIANGLES", 0)
    _small_in_setup(monkeypatch, small)
    scene = make_scene("cylinder.obj", "bricks.png", size=(64, 48), method="blinn")
    clbump.Renderer(renderer.rt, reuse_visibility=False).render(scene)
    raster = [(e, d) for e, d in built_kernels if e in RASTER_ENTRIES | {"clear_visibility"}]
    assert {e for e, _ in raster} == (SMALL_IN_SETUP_ENTRIES if small else RASTER_ENTRIES)
    defines = {"STREAM_STORES": large and not small, "SMALL_IN_SETUP": small}
    if small:  # and the size of the back faces' clusters (pipeline.CLUSTER_TRIANGLES)
        defines["CLUSTER_GROUPS"] = pipeline.CLUSTER_TRIANGLES // 8
    assert [d for _, d in raster] == [defines] * len(raster)


@pytest.mark.parametrize("build", ["small in setup", "plain", "streaming"])
def test_local_edges_hold_the_face_of_every_visible_triangle(renderer, monkeypatch, build):
    """Shading reads a visited triangle's face from the fourth float4 of its local edges
    (clbump.h, LOCAL_EDGE_FLOAT4S), not from the faces: in each of setup's builds (drawing the
    small triangles; storing everything; storing it non-temporally) every triangle that holds a
    pixel has it there, bit for bit."""
    _small_in_setup(monkeypatch, build == "small in setup")
    if build == "streaming":
        monkeypatch.setattr(pipeline, "STREAM_STORES_MIN_TRIANGLES", 0)
    mesh = shapes.subdivide(shapes.torus(segments=24, rings=12), 1)
    scene = make_scene("torus.obj", "bricks.png", size=(80, 64), method="blinn", camera={"eye": [0.0, 1.5, 3.0]})
    ids = renderer.triangle_ids(scene, mesh=mesh)
    dm = renderer.device_mesh(mesh, False)
    frame = renderer.frame_for(dm, 80, 64)
    faces = np.empty((dm.n_faces, 4), np.int32)
    local_edges = np.empty((dm.n_faces, pipeline.LOCAL_EDGE_FLOAT4S, 4), np.float32)
    renderer.rt.cl.enqueue_copy(renderer.rt.queue, faces, dm.faces, is_blocking=True)
    renderer.rt.cl.enqueue_copy(renderer.rt.queue, local_edges, frame.local_edges, is_blocking=True)
    visible = np.unique(ids[ids >= 0])
    assert visible.size > 300
    assert np.array_equal(local_edges[visible, 3].view(np.int32), faces[visible])


def test_small_triangles_are_drawn_by_setup_where_pixels_per_triangle_are_few():
    n = 1000
    limit = pipeline.SMALL_IN_SETUP_MAX_PIXELS_PER_TRIANGLE
    assert pipeline.raster_defines(n, limit * n, 1)["SMALL_IN_SETUP"]
    assert not pipeline.raster_defines(n, limit * n + 1, 1)["SMALL_IN_SETUP"]
    assert pipeline.raster_defines(1048576, 1024, 1024)["SMALL_IN_SETUP"]  # the 1M torus at 1024
    assert not pipeline.raster_defines(1024, 256, 256)["SMALL_IN_SETUP"]  # the default cylinder at 256
    assert not pipeline.raster_defines(0, 1, 1)["SMALL_IN_SETUP"]


def test_setup_streams_its_stores_where_a_large_mesh_writes_them_all():
    """Setup's stores bypass the caches for large meshes (STREAM_STORES), but not where it
    draws the small triangles itself (SMALL_IN_SETUP): its atomics would wait for them."""
    n = pipeline.STREAM_STORES_MIN_TRIANGLES
    assert pipeline.raster_defines(n, 1024, 1024) == {"STREAM_STORES": True, "SMALL_IN_SETUP": False}
    assert pipeline.raster_defines(n - 1, 1024, 1024) == {"STREAM_STORES": False, "SMALL_IN_SETUP": False}
    assert pipeline.raster_defines(1048576, 1024, 1024) == {"STREAM_STORES": False, "SMALL_IN_SETUP": True,
                                                            "CLUSTER_GROUPS": pipeline.CLUSTER_TRIANGLES // 8}
    assert pipeline.raster_defines(1048576, 4096, 4096) == {"STREAM_STORES": True, "SMALL_IN_SETUP": False}


def _floor():
    return shapes.plane(size=20.0, divisions=32)


SMALL_IN_SETUP_CASES = [
    # (name, mesh maker, mesh file for the scene, size, tables): a partial group of 8 at the
    # mesh's end; the default cylinder close up, whose tall slivers are large and small in
    # the same groups; a floor seen from just above it, with triangles that cross the near
    # plane, lie behind the eye or off-screen
    ("torus of 893", _torus_893, "torus.obj", (64, 48), {"camera": {"eye": [0.0, 3.0, 3.0]}}),
    ("cylinder", lambda: None, "cylinder.obj", (80, 60), {"camera": {"eye": [0.0, 0.3, 2.2]}}),
    ("floor", _floor, "plane.obj", (64, 48), {"camera": {"eye": [0.0, 0.0, 0.05], "target": [0.0, 1.0, 0.05],
                                                        "up": [0.0, 0.0, 1.0]}}),
]


@pytest.mark.parametrize("name,make_mesh,mesh_file,size,tables", SMALL_IN_SETUP_CASES,
                         ids=[c[0] for c in SMALL_IN_SETUP_CASES])
def test_small_triangles_drawn_by_setup_give_the_same_bits(renderer, monkeypatch, built_kernels, name, make_mesh,
                                                           mesh_file, size, tables):
    """Setup drawing the small triangles (-DSMALL_IN_SETUP: a cleared visibility buffer,
    raster_tiles keeping the nearer key, no rasterize_small) against the plain build: the
    same triangle per pixel, the same counts and the same images, with one sample per
    pixel and with four (where setup draws nothing and each offset clears)."""
    mesh = make_mesh()
    scene = make_scene(mesh_file, "bricks.png", size=size, method="blinn", **tables)
    built = built_kernels
    out = {}
    for on in (False, True):
        _small_in_setup(monkeypatch, on)
        r = clbump.Renderer(renderer.rt, reuse_visibility=False)
        ids = r.triangle_ids(scene, mesh=mesh)
        images = []
        for method, samples in (("blinn", 1), ("emboss", 1), ("blinn", 2)):
            built.clear()
            img, rep = r.render(scene.with_(method=method, samples=samples), mesh=mesh)
            entries = {e for e, _ in built}
            assert ("clear_visibility" in entries) == on, (method, samples)
            assert ("rasterize_small" in entries) == (not on or samples > 1), (method, samples)
            images.append((img, (rep.drawn, rep.clipped, rep.culled, rep.tile_pairs)))
        out[on] = ids, images
    ids, images = out[False]
    assert 0.2 < (ids >= 0).mean() and len(np.unique(ids)) > (20 if name == "floor" else 100)
    assert images[0][1][3] > 0 or name == "torus of 893"  # large triangles binned too
    if name == "floor":
        assert images[0][1][1] > 0 and images[0][1][2] > 0  # clipped and culled triangles
    assert np.array_equal(out[True][0], ids)
    for (a, ca), (b, cb) in zip(images, out[True][1]):
        assert np.isfinite(a).all() and a.max() > 0.3
        assert a.tobytes() == b.tobytes() and ca == cb


@pytest.mark.parametrize("size", [(61, 43), (64, 48), (3, 5)])
def test_the_visibility_is_cleared_to_its_last_key(renderer, monkeypatch, size):
    """clear_visibility writes CLEAR_KEYS keys a work-item, and the image's last keys one by
    one: after a frame that covered the whole image, a frame that covers its middle only must
    find no key of the first anywhere (here at the bottom right, the last keys, too)."""
    _small_in_setup(monkeypatch, True)
    near = make_scene("plane.obj", "bricks.png", size=size, method="blinn", camera={"eye": [0.0, 0.0, 0.4]})
    far = near.with_(eye=(0.0, 0.0, 12.0))
    r = clbump.Renderer(renderer.rt, reuse_visibility=False)
    ids_near = r.triangle_ids(near)
    assert (ids_near >= 0).all()
    ids_far = r.triangle_ids(far)
    assert ids_far[-1, -1] == -1 and (ids_far >= 0).any()
    assert np.array_equal(ids_far, clbump.Renderer(renderer.rt).triangle_ids(far))


def _covered_bins(r: clbump.Renderer, size) -> tuple[int, int]:
    """(bin entries, those flagged BIN_COVERED in bin_rows) of the renderer's last frame at ``size``."""
    import pyopencl as cl
    (dm,) = r._meshes.values()
    frame = r.frame_for(dm, *size)
    offsets = np.empty(frame.n_tiles + 1, np.int32)
    cl.enqueue_copy(r.rt.queue, offsets, frame.tile_offsets)
    rows = np.empty(frame.bin_capacity, np.uint8)
    cl.enqueue_copy(r.rt.queue, rows, frame.bin_rows)
    used = rows[:min(int(offsets[-1]), frame.bin_capacity)]
    return len(used), int((used & 0x40 != 0).sum())


COVERED_CASES = [
    # a plane of two triangles seen at a slant, most tiles inside one; the floor from just
    # above it, whose large triangles cross the near plane (off the image); the cylinder close up, with two
    # samples a pixel (the covered tiles' samples off the pixel centres)
    ("plane", lambda: shapes.plane(size=2.0, divisions=1), "plane.obj", (96, 80),
     {"camera": {"eye": [0.4, -1.2, 1.6]}}, 1),
    ("floor", _floor, "plane.obj", (64, 48), {"camera": {"eye": [0.0, 0.0, 0.05], "target": [0.0, 1.0, 0.05],
                                                        "up": [0.0, 0.0, 1.0]}}, 1),
    # the same two triangles seen from 1e-5 above (the near plane is 1.4e-5 away): the image's
    # lower half is nearer than the near plane, inside tiles that the triangle covers
    ("plane at the near plane", lambda: shapes.plane(size=2.0, divisions=1), "plane.obj", (96, 80),
     {"camera": {"eye": [0.0, 0.0, 1e-5], "target": [0.0, 1.0, -1.0]}}, 1),
    ("cylinder", lambda: None, "cylinder.obj", (320, 240), {"camera": {"eye": [0.0, 0.3, 2.2]}}, 2),
]


@pytest.mark.parametrize("name,make_mesh,mesh_file,size,tables,samples", COVERED_CASES,
                         ids=[c[0] for c in COVERED_CASES])
def test_tiles_inside_a_triangle_skip_its_edge_tests_with_the_same_bits(renderer, monkeypatch, name, make_mesh,
                                                                        mesh_file, size, tables, samples):
    """bin_fill flags the tiles that lie inside a large triangle's three edges (BIN_COVERED),
    and raster_tiles tests only the near plane there: against a build that flags none
    (-DNO_COVERED_TILES), the same triangle per pixel and the same image."""
    mesh = make_mesh()
    scene = make_scene(mesh_file, "bricks.png", size=size, method="blinn", render={"samples": samples}, **tables)
    out = {}
    for flagged in (True, False):
        if not flagged:
            plain = pipeline.raster_defines
            monkeypatch.setattr(pipeline, "raster_defines", lambda *a: dict(plain(*a), NO_COVERED_TILES=True))
        r = clbump.Renderer(renderer.rt, reuse_visibility=False)
        img, _ = r.render(scene, mesh=mesh)
        out[flagged] = r.triangle_ids(scene.with_(samples=1), mesh=mesh), img, _covered_bins(r, size)
    ids, img, (entries, covered) = out[True]
    assert 0 < covered <= entries
    # both kinds of tile (at the near plane the diagonal is off the image)
    assert covered < entries or name == "plane at the near plane"
    assert out[False][2] == (entries, 0)
    assert 0.2 < (ids >= 0).mean() < (0.6 if name == "plane at the near plane" else 1.01)
    assert np.isfinite(img).all() and img.max() > 0.3
    assert np.array_equal(out[False][0], ids)
    assert img.tobytes() == out[False][1].tobytes()
