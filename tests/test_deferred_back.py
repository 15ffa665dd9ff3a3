"""Small back faces drawn after the front faces (pipeline.defers_back_faces, raster.cl's
draw_deferred_back): setup draws the front faces, and a second kernel draws a group's back
faces only where a key of their boxes is not nearer than they can be; and whole clusters of back
faces left out of setup (pipeline.culls_back_clusters, raster.cl's cull_clusters), set up by the
second kernel only where a key of the cluster's box is not nearer than the cluster can be. A back
face left out would have lost every depth test it took, so the keys, and the images, must be the
same bits as when setup draws every triangle at once, and the counts the same, on any mesh: closed
(the back faces hidden), open and seen from behind (every back face shows), seen from inside,
with its triangles in scattered order (groups too spread out to defer), with degenerate
triangles, at widths that are not a multiple of 8."""

from __future__ import annotations

import numpy as np
import pytest

import clbump
from clbump import pipeline, shapes
from conftest import load_hard_cases, make_scene

hard_cases = load_hard_cases()


WAYS = {"clusters": (True, True), "deferred": (True, False), "at once": (False, False)}  # (defer, clusters)


def render_ways(renderer, monkeypatch, scene, mesh):
    """{way: (renderer, image, report)} for each of WAYS; each by a fresh renderer."""
    out = {}
    for way, (defer, clusters) in WAYS.items():
        monkeypatch.setattr(pipeline, "DEFER_BACK_FACES", defer)
        monkeypatch.setattr(pipeline, "CULL_BACK_CLUSTERS", clusters)
        r = clbump.Renderer(renderer.rt, reuse_visibility=False)
        image, rep = r.render(scene, mesh=mesh)
        out[way] = (r, image, rep)
    monkeypatch.setattr(pipeline, "DEFER_BACK_FACES", True)
    monkeypatch.setattr(pipeline, "CULL_BACK_CLUSTERS", True)
    return out


def frame_buffer(r, mesh, size, name, n_records):
    """The last frame's buffer ``name`` of int4 records: an (n_records, 4) int32 array."""
    frame = r.frame_for(r.device_mesh(mesh, False), *size)
    records = np.empty((n_records, 4), np.int32)
    r.rt.cl.enqueue_copy(r.rt.queue, records, frame.buffers[name]).wait()
    return records


def deferred_records(r, mesh, size):
    """The last frame's group records (raster.cl deferred_record): an (groups, 4) int32 array
    (written by groups that setup took, which without clusters is every group)."""
    return frame_buffer(r, mesh, size, "deferred", -(-mesh.n_faces // 8))


def cluster_records(r, mesh, size):
    """The last frame's cluster records (raster.cl cull_clusters): an (clusters, 4) int32 array."""
    return frame_buffer(r, mesh, size, "clusters", -(-mesh.n_faces // pipeline.CLUSTER_TRIANGLES))


def final_keys_high(r, mesh, size):
    """The high halves of the last frame's keys (raster.cl's depth_key), as (height, width) uint32."""
    vis = np.empty(size[0] * size[1], np.uint64)
    frame = r.frame_for(r.device_mesh(mesh, False), *size)
    r.rt.cl.enqueue_copy(r.rt.queue, vis, frame.vis).wait()
    return (vis >> np.uint64(32)).astype(np.uint32).reshape(size[1], size[0])


def drawn_again(records, high):
    """For each record with lanes (deferred_record's layout), whether a key of its box is not
    nearer than its bound in the final keys: (tested, of them drawn again)."""
    tested = drawn = 0
    for lanes_etc, c0, r0, bound in records:
        if not lanes_etc & 0xFF:
            continue
        cols, rows = lanes_etc >> 8 & 0xFF, lanes_etc >> 16
        keys = high[r0:r0 + rows, c0:c0 + cols]
        tested += 1
        drawn += bool((keys >= np.int32(bound).view(np.uint32)).any())
    return tested, drawn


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
    "plane from behind": (shapes.plane(divisions=96), (96, 96), {"eye": [0.3, 0.2, -2.0]}, "shown",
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
    # scattered groups: most unions too wide to defer, no cluster's cone narrow enough to leave out
    "scattered torus": (scattered(TORUS), (96, 80), {"eye": [0.0, 2.5, 3.0]}, None),
    # zero-area triangles at both poles, the far one's among back faces: culled and counted
    "collapsed poles": (hard_cases.collapsed_pole_sphere(segments=128, rings=64), (112, 112),
                        {"eye": [0.0, 2.2, 1.2]}, "hidden"),
    # the narrowest image that defers (its keys' rows of 8 from the image's left edge)
    "8 wide": (TORUS, (8, 256), {"eye": [0.0, 2.5, 3.0]}, None),
}


# the cases with clusters of back faces left out of setup: the others' clusters are too coarse
# (the cone of a strip of 32 triangles of a 48-ring sphere spans 60 degrees), too large on screen,
# scattered, cut by the near plane or at the image's edges
LEFT_OUT = {"closed torus", "closed torus, odd width", "plane from behind", "open cylinder", "collapsed poles"}


@pytest.mark.parametrize("method", ["blinn", "emboss"])
@pytest.mark.parametrize("case", list(CASES))
def test_deferred_back_faces_keep_every_bit(renderer, monkeypatch, case, method):
    mesh, size, camera, back, *light = CASES[case]
    scene = make_scene("torus.obj", "bricks.png", size=size, method=method, camera=camera,
                       **({"light": light[0]} if light else {}))
    ways = render_ways(renderer, monkeypatch, scene, mesh)
    _, at_once, rep_at_once = ways["at once"]
    for way, launches in (("deferred", 1), ("clusters", 2)):
        r, image, rep = ways[way]
        # draw_deferred_back ran, and cull_clusters with it where asked
        assert len(rep.events.by_stage["setup"]) == len(rep_at_once.events.by_stage["setup"]) + launches
        assert image.tobytes() == at_once.tobytes(), (case, way)
        assert (rep.drawn, rep.clipped, rep.culled) == (rep_at_once.drawn, rep_at_once.clipped, rep_at_once.culled)
    assert np.isfinite(at_once).all() and (at_once > scene.background).mean() > 0.05
    records = deferred_records(ways["deferred"][0], mesh, size)
    lanes = records[:, 0] & 0xFF
    groups = int((lanes != 0).sum())
    if back is not None:  # setup found back faces to defer, in a tenth of the groups or more
        assert groups > 0.1 * len(records), (case, groups)
    left_out = int((cluster_records(ways["clusters"][0], mesh, size)[:, 0] != 0).sum())
    if case == "floor from below, clipped":
        assert rep_at_once.clipped > 0 and groups > 0
    if case == "scattered torus":  # few groups' back faces close enough together to defer
        assert groups < 0.1 * len(records) and left_out == 0, (groups, left_out)
    if case == "collapsed poles":
        assert rep_at_once.culled > 0
    if case in LEFT_OUT:  # clusters of back faces left out of setup (and where they show, set up again)
        assert left_out > 0, case


@pytest.mark.parametrize("clusters", [False, True])
def test_hidden_back_faces_are_tested_not_drawn(renderer, monkeypatch, clusters):
    """On the closed torus from outside, most deferred groups' unions (or, with clusters, most
    left-out clusters' boxes) hold only keys nearer than their bound, in the frame's final keys:
    their back faces were not drawn. (The rest lie on a silhouette: over the background, or over a
    farther part of the torus.)"""
    monkeypatch.setattr(pipeline, "CULL_BACK_CLUSTERS", clusters)
    # a pixel a triangle, as the 1M torus at 1024 (with clusters, its strips of 32 triangles as long)
    size, torus = ((512, 512), shapes.torus(segments=512, rings=256)) if clusters else \
        ((256, 256), shapes.torus(segments=256, rings=128))
    scene = make_scene("torus.obj", "bricks.png", size=size, method="blinn", camera={"eye": [0.0, 2.5, 3.0]})
    r = clbump.Renderer(renderer.rt, reuse_visibility=False)
    r.render(scene, mesh=torus)
    high = final_keys_high(r, torus, size)
    if clusters:
        records = cluster_records(r, torus, size)
        assert 0.2 < (records[:, 0] != 0).mean() < 0.6  # (the 1M torus at 1024: 0.49)
        sides = 32  # raster.cl's CLUSTER_MAX_SIDE
    else:
        records, sides = deferred_records(r, torus, size), 16
    boxes = records[(records[:, 0] & 0xFF) != 0]
    assert ((boxes[:, 0] >> 8 & 0xFF) <= sides).all() and ((boxes[:, 0] >> 16) <= sides).all()
    tested, drawn = drawn_again(records, high)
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
    # counts, clearing, cull_clusters, setup_triangles, draw_deferred_back
    assert len(rep.events.by_stage["setup"]) == 5
    for i, (s, want) in enumerate(zip(frames, expected)):
        if i == 1:
            monkeypatch.setattr(pipeline, "setup", None)  # from here on replayed: calling it fails
        image, _ = r.render(s)
        assert image.tobytes() == want.tobytes(), i
    assert all(np.abs(a - b).max() > 0.05 for a, b in zip(expected, expected[1:]))


@pytest.mark.parametrize("clusters", [False, True])
def test_the_rule(renderer, monkeypatch, clusters):
    monkeypatch.setattr(pipeline, "CULL_BACK_CLUSTERS", clusters)
    n = 4096
    def frame(w, h):
        return pipeline.Frame(renderer.rt, n, w, h)
    assert pipeline.defers_back_faces(frame(64, 64), 1)  # 1 pixel a triangle
    assert pipeline.defers_back_faces(frame(64, 32), 1)  # 0.5
    # under 0.5: only with clusters, which pay at any size
    assert pipeline.defers_back_faces(frame(63, 32), 1) == clusters == pipeline.culls_back_clusters(frame(63, 32), 1)
    assert pipeline.culls_back_clusters(frame(64, 64), 1) == clusters
    for w, h, samples in ((64, 64, 2),  # samples: not drawn by setup
                          (7, 600, 1),  # under 8 wide
                          (256, 256, 1)):  # 16 a triangle: not setup's
        assert not pipeline.defers_back_faces(frame(w, h), samples)
        assert not pipeline.culls_back_clusters(frame(w, h), samples)
    monkeypatch.setattr(pipeline, "DEFER_BACK_FACES", False)  # no clusters without deferring
    assert not pipeline.culls_back_clusters(frame(64, 64), 1) and not pipeline.defers_back_faces(frame(64, 64), 1)


def test_cluster_bounds():
    """Each cluster's box holds its triangles' float32 corners, its cone their unit normals;
    clusters with a degenerate triangle or a sliver, or normals too spread, are never left out."""
    mesh = shapes.torus(segments=40, rings=20)  # 1,600 triangles: 50 clusters of 32
    per = pipeline.CLUSTER_TRIANGLES
    centre = mesh.positions.mean(axis=0)
    b = pipeline.cluster_bounds(mesh.positions, mesh.faces, centre, per)
    assert b.shape == (-(-mesh.n_faces // per), 3, 4) and b.dtype == np.float32
    corners = (mesh.positions - centre).astype(np.float32)[mesh.faces]
    c = corners.astype(np.float64)
    normals = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    for k in range(len(b)):
        tri = slice(k * per, (k + 1) * per)
        assert (corners[tri] >= b[k, 0, :3]).all() and (corners[tri] <= b[k, 1, :3]).all()
        lo, hi = corners[tri].reshape(-1, 3).min(0), corners[tri].reshape(-1, 3).max(0)
        assert np.array_equal(b[k, 0, :3], lo) and np.array_equal(b[k, 1, :3], hi)  # the box is exact
        if b[k, 2, 3] > 0:
            assert (normals[tri] @ b[k, 2, :3].astype(np.float64) >= b[k, 2, 3]).all()
    assert (b[:, 2, 3] > 0.4).all()  # narrow cones: a strip of 32 triangles turns through 72 degrees at most
    # a last cluster short of triangles: its box and cone from the ones it has
    part = pipeline.cluster_bounds(mesh.positions, mesh.faces[: per + 5], centre, per)
    assert len(part) == 2 and np.array_equal(part[1, 0, :3], corners[per:per + 5].reshape(-1, 3).min(0))
    # a zero-area triangle, a sliver, or normals facing every way: never left out
    faces = mesh.faces.copy()
    faces[3] = [faces[3][0], faces[3][0], faces[3][1]]
    p = mesh.positions.copy()
    p[faces[per + 2][2]] = 0.5 * (p[faces[per + 2][0]] + p[faces[per + 2][1]]) + 1e-4 * np.array([0.0, 0.0, 1.0])
    bad = pipeline.cluster_bounds(p, faces, centre, per)
    assert bad[0, 2, 3] == -1.0 and bad[1, 2, 3] == -1.0
    sphere = shapes.uv_sphere(segments=8, rings=4)
    assert (pipeline.cluster_bounds(sphere.positions, sphere.faces, np.zeros(3), len(sphere.faces))[:, 2, 3] == -1).all()


def test_clusters_from_random_eyes_keep_every_bit(renderer, monkeypatch):
    """Left-out clusters against drawing every triangle at once, from eyes all around a fine
    torus, far and close (its near plane cutting it), grazing and through its hole: the same bits
    and counts, with clusters left out in most views."""
    torus = shapes.torus(segments=256, rings=128)
    rng = np.random.default_rng(11)
    eyes = [d / np.linalg.norm(d) * r for d, r in zip(rng.normal(size=(8, 3)), rng.uniform(1.45, 5.0, 8))]
    eyes += [np.array([0.0, 0.02, 0.9]), np.array([0.0, 1.4, 0.05])]  # through the hole; grazing its rim
    left_out = []
    for eye in eyes:
        scene = make_scene("torus.obj", "bricks.png", size=(160, 128), method="blinn",
                           camera={"eye": [float(x) for x in eye], "target": [0.0, 0.0, 0.0]})
        ways = render_ways(renderer, monkeypatch, scene, torus)
        (r, image, rep), (_, at_once, rep_at_once) = ways["clusters"], ways["at once"]
        assert image.tobytes() == at_once.tobytes(), eye
        assert (rep.drawn, rep.clipped, rep.culled) == (rep_at_once.drawn, rep_at_once.clipped, rep_at_once.culled)
        left_out.append(int((cluster_records(r, torus, (160, 128))[:, 0] != 0).sum()))
    assert sum(n > 0 for n in left_out) >= 6, left_out


def test_large_back_faces_of_a_left_out_cluster_are_binned(renderer, monkeypatch):
    """A plane of eight triangles seen from behind, each of them large (a box of ~170 pixels),
    the whole a single cluster inside the image: setup leaves it out, and draw_deferred_back,
    finding the background under it, sets it up as setup would have, binning its large triangles
    for raster_tiles. The same bits and counts as drawing every triangle at once."""
    monkeypatch.setattr(pipeline, "SMALL_IN_SETUP_MAX_PIXELS_PER_TRIANGLE", 10 ** 9)  # setup draws the small ones
    plane = shapes.plane(divisions=2)
    scene = make_scene("plane.obj", "bricks.png", size=(64, 64), method="blinn",
                       camera={"eye": [0.05, 0.1, -7.0]}, light={"type": "directional", "to_light": [0.2, 0.3, -1.0]})
    ways = render_ways(renderer, monkeypatch, scene, plane)
    (r, image, rep), (_, at_once, rep_at_once) = ways["clusters"], ways["at once"]
    assert image.tobytes() == at_once.tobytes()
    assert (rep.drawn, rep.culled, rep.clipped) == (rep_at_once.drawn, rep_at_once.culled, rep_at_once.clipped) == (8, 0, 0)
    assert (cluster_records(r, plane, (64, 64))[:, 0] != 0).all()  # left out
    frame = r.frame_for(r.device_mesh(plane, False), 64, 64)
    masks = np.empty(1, np.uint8)
    r.rt.cl.enqueue_copy(r.rt.queue, masks, frame.large_masks).wait()
    assert masks[0] == 0xFF  # all eight large, marked by draw_deferred_back for binning
    assert 0.1 < (at_once > scene.background).mean() < 0.5
