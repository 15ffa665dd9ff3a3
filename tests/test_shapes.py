"""Tests for clbump.shapes (procedural meshes, subdivision, OBJ writer) and clbump.heightmaps."""

from __future__ import annotations

import time

import numpy as np
import pytest
from PIL import Image

from clbump import heightmaps as hm
from clbump import shapes
from clbump.mesh import Mesh, load_mesh


# ---------------------------------------------------------------- helpers

def face_normals(mesh: Mesh) -> np.ndarray:
    p, f = mesh.positions, mesh.faces
    return np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])


def check_arrays(mesh: Mesh):
    assert mesh.positions.dtype == np.float64 and mesh.positions.shape[1] == 3
    assert mesh.normals.dtype == np.float64 and mesh.normals.shape == mesh.positions.shape
    assert mesh.uvs.dtype == np.float64 and mesh.uvs.shape == (mesh.n_vertices, 2)
    assert mesh.faces.dtype == np.int32 and mesh.faces.shape[1] == 3
    assert mesh.faces.min() >= 0 and mesh.faces.max() < mesh.n_vertices
    # Every vertex is used (nothing dangling that an OBJ loader might drop).
    assert len(np.unique(mesh.faces)) == mesh.n_vertices
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-12)
    assert np.all(np.isfinite(mesh.positions)) and np.all(np.isfinite(mesh.uvs))


def weld(mesh: Mesh) -> np.ndarray:
    """Faces re-indexed so that vertices at bit-identical positions are one vertex."""
    _, inv = np.unique(mesh.positions, axis=0, return_inverse=True)
    return inv.reshape(-1)[mesh.faces]


def euler(faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Euler characteristic V - E + F and the use count of every undirected edge."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    edges, counts = np.unique(e, axis=0, return_counts=True)
    return len(np.unique(faces)) - len(edges) + len(faces), counts


ALL_SHAPES = {
    "cylinder": shapes.cylinder,
    "plane": lambda: shapes.plane(divisions=5),
    "sphere": shapes.uv_sphere,
    "torus": shapes.torus,
    "sphere_coarse": lambda: shapes.uv_sphere(segments=5, rings=3),
    "sphere_min": lambda: shapes.uv_sphere(segments=3, rings=2),
}


# ---------------------------------------------------------------- counts and arrays

@pytest.mark.parametrize("name, make, n_faces, n_vertices", [
    ("cylinder", shapes.cylinder, 1024, 65 * 9),
    ("cylinder_small", lambda: shapes.cylinder(segments=7, rings=3), 42, 8 * 4),
    ("plane", shapes.plane, 2, 4),
    ("plane16", lambda: shapes.plane(divisions=16), 512, 17 * 17),
    ("sphere", shapes.uv_sphere, 2 * 64 * 31, 2 * 64 + 31 * 65),
    ("sphere_min", lambda: shapes.uv_sphere(segments=3, rings=2), 6, 3 + 4 + 3),
    ("torus", shapes.torus, 2 * 64 * 32, 65 * 33),
])
def test_counts(name, make, n_faces, n_vertices):
    m = make()
    check_arrays(m)
    assert m.n_faces == n_faces
    assert m.n_vertices == n_vertices
    assert isinstance(m.source, str) and m.source.startswith("<")


@pytest.mark.parametrize("name", sorted(ALL_SHAPES))
def test_winding_agrees_with_vertex_normals(name):
    m = ALL_SHAPES[name]()
    fn = face_normals(m)
    area2 = np.linalg.norm(fn, axis=1)
    assert np.all(area2 > 1e-12), "degenerate triangle"
    for k in range(3):
        d = np.einsum("ij,ij->i", fn, m.normals[m.faces[:, k]])
        assert np.all(d > 0), f"{np.sum(d <= 0)} faces wound against vertex {k}'s normal"


def test_winding_points_outward():
    # Independent of the stored normals: compare with the analytic outward direction.
    c = shapes.cylinder()
    cen = c.positions[c.faces].mean(axis=1)
    radial = cen * [1, 0, 1]
    assert np.all(np.einsum("ij,ij->i", face_normals(c), radial) > 0)

    s = shapes.uv_sphere()
    cen = s.positions[s.faces].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", face_normals(s), cen) > 0)

    t = shapes.torus(major=1.0, minor=0.35)
    cen = t.positions[t.faces].mean(axis=1)
    ring = cen * [1, 0, 1]
    ring = ring / np.linalg.norm(ring, axis=1, keepdims=True)  # nearest tube centre direction
    assert np.all(np.einsum("ij,ij->i", face_normals(t), cen - ring) > 0)

    p = shapes.plane(divisions=3)
    assert np.all(face_normals(p)[:, 2] > 0)
    assert np.all(face_normals(p)[:, :2] == 0)


def test_analytic_normals():
    s = shapes.uv_sphere(radius=2.5)
    np.testing.assert_allclose(s.normals, s.positions / 2.5, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(s.positions, axis=1), 2.5, atol=1e-12)

    t = shapes.torus(major=1.2, minor=0.3)
    ring = t.positions * [1, 0, 1]
    ring = 1.2 * ring / np.linalg.norm(ring, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(t.positions - ring, axis=1), 0.3, atol=1e-12)
    np.testing.assert_allclose(t.normals, (t.positions - ring) / 0.3, atol=1e-12)

    p = shapes.plane(size=3.0, divisions=2, z=0.7)
    assert np.all(p.normals == [0.0, 0.0, 1.0])
    assert np.all(p.positions[:, 2] == 0.7)


# ---------------------------------------------------------------- texture coordinates

def test_cylinder_uv_definition():
    radius, height = 1.5, 3.0
    c = shapes.cylinder(radius=radius, height=height, segments=64, rings=8)
    x, y, z = c.positions.T
    u, v = c.uvs.T
    np.testing.assert_allclose(np.hypot(x, z), radius, atol=1e-12)
    assert y.min() == pytest.approx(-height / 2) and y.max() == pytest.approx(height / 2)
    np.testing.assert_allclose(v, (y + height / 2) / height, atol=1e-12)
    # x = r sin(2 pi u), z = r cos(2 pi u): u = 0 at +z, increasing toward +x.
    np.testing.assert_allclose(x, radius * np.sin(2 * np.pi * u), atol=1e-12)
    np.testing.assert_allclose(z, radius * np.cos(2 * np.pi * u), atol=1e-12)
    np.testing.assert_allclose(c.normals, np.stack([x / radius, 0 * y, z / radius], 1), atol=1e-12)
    # Sampled vertices: quarter turns land where the definition says.
    for uq, expect in [(0.0, (0, 0, radius)), (0.25, (radius, 0, 0)),
                       (0.5, (0, 0, -radius)), (0.75, (-radius, 0, 0))]:
        k = np.flatnonzero((u == uq) & (v == 0.5))
        assert len(k) == 1
        np.testing.assert_allclose(c.positions[k[0]], expect, atol=1e-12)
    # u increases counter-clockwise seen from +y: right-handed about +y.
    k0 = np.flatnonzero((u == 0.0) & (v == 0))[0]
    k1 = np.flatnonzero((u == 1 / 64) & (v == 0))[0]
    turn = np.cross(c.positions[k0] * [1, 0, 1], c.positions[k1] * [1, 0, 1])
    assert turn[1] > 0
    assert set(np.round(u * 64, 9)) == set(range(65))
    assert set(np.round(v * 8, 9)) == set(range(9))


@pytest.mark.parametrize("make", [shapes.cylinder, shapes.torus, shapes.uv_sphere])
def test_u_seam_duplicates_positions(make):
    m = make()
    u = m.uvs[:, 0]
    pole = (m.uvs[:, 1] == 0) | (m.uvs[:, 1] == 1)
    at0 = np.flatnonzero((u == 0) & ~pole)
    at1 = np.flatnonzero((u == 1) & ~pole)
    assert len(at0) == len(at1) > 0
    # Pair them by v: same v, bit-identical position and normal.
    a = at0[np.argsort(m.uvs[at0, 1], kind="stable")]
    b = at1[np.argsort(m.uvs[at1, 1], kind="stable")]
    assert np.array_equal(m.uvs[a, 1], m.uvs[b, 1])
    assert np.array_equal(m.positions[a], m.positions[b])
    assert np.array_equal(m.normals[a], m.normals[b])


def test_torus_v_seam_and_uv_ranges():
    t = shapes.torus(segments=16, rings=8)
    v = t.uvs[:, 1]
    a = np.flatnonzero(v == 0)
    b = np.flatnonzero(v == 1)
    a = a[np.argsort(t.uvs[a, 0])]
    b = b[np.argsort(t.uvs[b, 0])]
    assert np.array_equal(t.positions[a], t.positions[b])
    assert t.uvs.min() == 0 and t.uvs.max() == 1
    # v = 0 is the outer equator.
    np.testing.assert_allclose(np.hypot(t.positions[a, 0], t.positions[a, 2]), 1.35, atol=1e-12)


def test_sphere_uv_and_poles():
    segs, rings = 12, 6
    s = shapes.uv_sphere(segments=segs, rings=rings)
    u, v = s.uvs.T
    lat = np.arcsin(np.clip(s.positions[:, 1], -1, 1))
    np.testing.assert_allclose(v, lat / np.pi + 0.5, atol=1e-12)
    south = np.flatnonzero(v == 0)
    north = np.flatnonzero(v == 1)
    assert len(south) == len(north) == segs
    np.testing.assert_allclose(np.sort(u[south]), (np.arange(segs) + 0.5) / segs)
    np.testing.assert_allclose(np.sort(u[north]), (np.arange(segs) + 0.5) / segs)
    assert np.all(s.positions[south] == [0, -1, 0]) and np.all(s.positions[north] == [0, 1, 0])
    # Each pole vertex is used by exactly one triangle, whose other two corners bracket its u.
    for pole in (south, north):
        for k in pole:
            rows = np.flatnonzero((s.faces == k).any(axis=1))
            assert len(rows) == 1
            others = [i for i in s.faces[rows[0]] if i != k]
            lo, hi = sorted(u[others])
            assert hi - lo == pytest.approx(1 / segs) and lo < u[k] < hi
    # Non-pole: longitude = 2 pi u, as on the cylinder.
    mid = (v > 0) & (v < 1)
    np.testing.assert_allclose(s.positions[mid, 0], np.cos(lat[mid]) * np.sin(2 * np.pi * u[mid]), atol=1e-12)
    np.testing.assert_allclose(s.positions[mid, 2], np.cos(lat[mid]) * np.cos(2 * np.pi * u[mid]), atol=1e-12)


def test_plane_uv_layout():
    p = shapes.plane(size=4.0, divisions=4, z=-1.0)
    x, y, _ = p.positions.T
    np.testing.assert_allclose(p.uvs[:, 0], x / 4.0 + 0.5, atol=1e-15)
    np.testing.assert_allclose(p.uvs[:, 1], y / 4.0 + 0.5, atol=1e-15)
    assert p.uvs.min() == 0 and p.uvs.max() == 1
    # Same diagonal everywhere: each quad's two triangles share the (u-, v-) - (u+, v+) edge.
    for q in range(0, p.n_faces, 2):
        shared = set(p.faces[q]) & set(p.faces[q + 1])
        assert len(shared) == 2
        a, b = sorted(shared, key=lambda i: p.uvs[i, 0])
        assert p.uvs[b, 0] > p.uvs[a, 0] and p.uvs[b, 1] > p.uvs[a, 1]


def test_uv_orientation_positive():
    # Every shape maps UV triangles with positive orientation (no mirrored UVs).
    for name, make in ALL_SHAPES.items():
        m = make()
        t = m.uvs[m.faces]
        e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        assert np.all(det > 0), name


# ---------------------------------------------------------------- subdivision

def test_subdivide_plane_stays_in_plane_and_uvs_exact():
    base = shapes.plane(size=2.0, divisions=3, z=0.25)
    for levels in range(4):
        m = shapes.subdivide(base, levels)
        check_arrays(m)
        assert m.n_faces == base.n_faces * 4 ** levels
        assert np.all(m.positions[:, 2] == 0.25)
        np.testing.assert_allclose(m.uvs, m.positions[:, :2] / 2.0 + 0.5, atol=1e-15)
        assert np.all(m.normals == [0, 0, 1])
        assert np.all(face_normals(m)[:, 2] > 0)
        # Shared midpoints: an open disc keeps Euler characteristic 1 without any welding,
        # interior edges are used twice and boundary edges once.
        chi, counts = euler(m.faces)
        assert chi == 1
        assert set(counts) <= {1, 2}
        assert np.sum(counts == 1) == 4 * 3 * 2 ** levels


def test_subdivide_vertex_count_is_v_plus_e():
    t = shapes.torus(segments=8, rings=6)
    e = np.sort(np.concatenate([t.faces[:, [0, 1]], t.faces[:, [1, 2]], t.faces[:, [2, 0]]]), 1)
    n_edges = len(np.unique(e, axis=0))
    s = shapes.subdivide(t, 1)
    assert s.n_vertices == t.n_vertices + n_edges
    assert np.array_equal(s.positions[: t.n_vertices], t.positions)  # originals keep their index
    # Midpoints lie halfway along their edge: every new vertex is the mean of two old ones.
    first = s.faces[0::4]  # (a, ab, ca) children
    a = first[:, 0]
    assert np.all(first[:, 1] >= t.n_vertices) and np.all(first[:, 2] >= t.n_vertices)
    np.testing.assert_allclose(s.positions[first[:, 1]], 0.5 * (t.positions[t.faces[:, 0]] + t.positions[t.faces[:, 1]]))
    np.testing.assert_allclose(s.uvs[first[:, 2]], 0.5 * (t.uvs[t.faces[:, 2]] + t.uvs[t.faces[:, 0]]))
    assert np.array_equal(a, t.faces[:, 0])


@pytest.mark.parametrize("levels", [0, 1, 2])
def test_subdivide_torus_stays_closed_torus(levels):
    t = shapes.torus(segments=12, rings=8)
    s = shapes.subdivide(t, levels)
    check_arrays(s)
    assert s.n_faces == t.n_faces * 4 ** levels
    chi, counts = euler(weld(s))
    assert chi == 0
    assert np.all(counts == 2)  # closed 2-manifold once seams are welded
    fn = face_normals(s)
    for k in range(3):
        assert np.all(np.einsum("ij,ij->i", fn, s.normals[s.faces[:, k]]) > 0)


def test_subdivide_sphere_closed_and_normals_unit():
    s = shapes.subdivide(shapes.uv_sphere(segments=8, rings=4), 2)
    chi, counts = euler(weld(s))
    assert chi == 2 and np.all(counts == 2)
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-12)
    # Linear (not projected) midpoints: positions move inside the sphere.
    assert np.linalg.norm(s.positions, axis=1).max() <= 1 + 1e-12
    assert np.linalg.norm(s.positions, axis=1).min() < 0.99


def test_subdivide_million_triangles_fast():
    base = shapes.torus(segments=256, rings=128)
    assert base.n_faces == 65536
    t0 = time.perf_counter()
    big = shapes.subdivide(base, 2)
    elapsed = time.perf_counter() - t0
    assert big.n_faces == 1_048_576
    assert big.faces.dtype == np.int32
    assert elapsed < 15.0, f"subdivide took {elapsed:.1f} s"


def test_subdivide_does_not_modify_input():
    p = shapes.plane(divisions=2)
    before = [a.copy() for a in (p.positions, p.normals, p.uvs, p.faces)]
    shapes.subdivide(p, 2)
    for a, b in zip(before, (p.positions, p.normals, p.uvs, p.faces)):
        assert np.array_equal(a, b)


# ---------------------------------------------------------------- OBJ

@pytest.mark.parametrize("name", sorted(ALL_SHAPES))
def test_obj_round_trip(tmp_path, name):
    m = ALL_SHAPES[name]()
    path = tmp_path / f"{name}.obj"
    shapes.write_obj(str(path), m)
    back = load_mesh(str(path))
    assert back.n_vertices == m.n_vertices
    assert np.array_equal(back.faces, m.faces)
    np.testing.assert_allclose(back.positions, m.positions, atol=1e-8)
    np.testing.assert_allclose(back.uvs, m.uvs, atol=1e-9)
    np.testing.assert_allclose(back.normals, m.normals, atol=1e-6)


def test_obj_format(tmp_path):
    m = shapes.plane()
    path = tmp_path / "p.obj"
    shapes.write_obj(str(path), m)
    lines = path.read_text().splitlines()
    kinds = [ln.split()[0] for ln in lines if ln and not ln.startswith("#")]
    assert kinds.count("v") == kinds.count("vt") == kinds.count("vn") == 4
    faces = [ln for ln in lines if ln.startswith("f ")]
    assert len(faces) == 2
    a, b, c = m.faces[0] + 1
    assert faces[0] == f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}"


# ---------------------------------------------------------------- height maps

@pytest.mark.parametrize("make, shape", [
    (lambda: hm.bricks(), (512, 512)),
    (lambda: hm.bricks(width=300, height=200, rows=4, columns=3), (200, 300)),
    (lambda: hm.dimples(), (512, 512)),
    (lambda: hm.dimples(width=128, height=64, count=4, depth=1.0), (64, 128)),
    (lambda: hm.ramp(), (64, 64)),
    (lambda: hm.ramp(32, 16, axis="v"), (16, 32)),
])
def test_heightmap_shape_dtype_range(make, shape):
    h = make()
    assert h.shape == shape
    assert h.dtype == np.float64
    assert h.min() >= 0.0 and h.max() <= 1.0
    assert np.all(np.isfinite(h))


def _wrap_vs_interior(h, axis):
    d = np.abs(np.diff(h, axis=axis))
    wrap = np.abs(np.take(h, 0, axis=axis) - np.take(h, -1, axis=axis))
    return wrap.max(), d.max()


def test_bricks_pattern():
    h = hm.bricks(512, 512, rows=8, columns=4, mortar=0.06, bevel=0.25)
    assert h.min() == 0.0 and h.max() == 1.0
    # Bevel is a linear ramp over 0.25 * 64 = 16 texels: slope 1/16 per texel, no cliffs.
    assert np.abs(np.diff(h, axis=0)).max() <= 1 / 16 + 1e-12
    assert np.abs(np.diff(h, axis=1)).max() <= 1 / 16 + 1e-12
    # Bottom course (rows 448..511 from the top) is unshifted: vertical joints at x = 0, 128, ...
    assert h[480, 0] == 0 and h[480, 127] == 0 and h[480, 128] == 0 and h[480, 64] == 1
    # The course above is offset by half a brick.
    assert h[416, 64] == 0 and h[416, 0] == 1
    # Mortar: about 0.06 * 64 = 3.84 texels wide (4 texel centres fall inside).
    column = h[:, 64]
    assert np.sum(column[:64] == 0) + np.sum(column[448:] == 0) >= 3


def test_bricks_tileable():
    h = hm.bricks(512, 512, rows=8, columns=4)
    for axis in (0, 1):
        wrap, interior = _wrap_vs_interior(h, axis)
        assert wrap <= interior + 1e-12
        assert wrap <= 1 / 16 + 1e-12
    # Stronger: a 2 x 2 tiling is the same wall at twice the size.
    big = hm.bricks(1024, 1024, rows=16, columns=8)
    np.testing.assert_allclose(np.tile(h, (2, 2)), big, atol=1e-12)
    # ... which an odd number of courses is not (the half-brick offset breaks at the wrap).
    odd = hm.bricks(512, 448, rows=7, columns=4)
    assert not np.allclose(np.tile(odd, (2, 1)), hm.bricks(512, 896, rows=14, columns=4))


def test_dimples_smooth_tileable():
    h = hm.dimples(256, 256, count=4, depth=0.5)
    assert h.max() <= 0.75 + 1e-12 and h.min() >= 0.25 - 1e-12
    for axis in (0, 1):
        wrap, interior = _wrap_vs_interior(h, axis)
        assert wrap <= interior + 1e-12
    big = hm.dimples(512, 512, count=8, depth=0.5)
    np.testing.assert_allclose(np.tile(h, (2, 2)), big, atol=1e-12)
    # Small slopes: at most depth/2 * 2 pi count / W per texel.
    assert np.abs(np.diff(h, axis=1)).max() <= 0.25 * 2 * np.pi * 4 / 256 + 1e-12
    # Smooth: second differences are far smaller than first differences.
    assert np.abs(np.diff(h, 2, axis=1)).max() < 0.1 * np.abs(np.diff(h, axis=1)).max()


def _bilinear(h, u, v):
    H, W = h.shape
    x = u * W - 0.5
    y = (1 - v) * H - 0.5
    x0 = np.clip(np.floor(x).astype(int), 0, W - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, H - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fy) * ((1 - fx) * h[y0, x0] + fx * h[y0, x0 + 1])
            + fy * ((1 - fx) * h[y0 + 1, x0] + fx * h[y0 + 1, x0 + 1]))


def test_ramp_exactly_linear():
    W, H = 64, 32
    hu = hm.ramp(W, H, axis="u")
    np.testing.assert_array_equal(hu, np.tile((np.arange(W) + 0.5) / W, (H, 1)))
    hv = hm.ramp(W, H, axis="v")
    np.testing.assert_array_equal(hv, np.tile(1 - (np.arange(H)[:, None] + 0.5) / H, (1, W)))
    assert hv[0, 0] > hv[-1, 0]  # row 0 is the top (v = 1)
    rng = np.random.default_rng(0)
    u = rng.uniform(0.5 / W, 1 - 0.5 / W, 1000)
    v = rng.uniform(0.5 / H, 1 - 0.5 / H, 1000)
    np.testing.assert_allclose(_bilinear(hu, u, v), u, atol=1e-12)
    np.testing.assert_allclose(_bilinear(hv, u, v), v, atol=1e-12)
    with pytest.raises(ValueError):
        hm.ramp(axis="w")


def test_png16_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    h = rng.uniform(0, 1, (37, 53))
    h[0, 0], h[0, 1] = 0.0, 1.0
    path = tmp_path / "h16.png"
    hm.write_png16(str(path), h)
    with Image.open(path) as img:
        assert img.mode in ("I;16", "I")
        assert img.size == (53, 37)
        got = np.asarray(img).astype(np.int64)
    np.testing.assert_array_equal(got, np.round(65535 * h).astype(np.int64))
    assert got.max() == 65535 and got.min() == 0


def test_png16_bricks_round_trip(tmp_path):
    h = hm.bricks(128, 128, rows=4, columns=2)
    path = tmp_path / "b.png"
    hm.write_png16(str(path), h)
    with Image.open(path) as img:
        got = np.asarray(img).astype(np.float64) / 65535
    assert np.abs(got - h).max() <= 0.5 / 65535 + 1e-12


def test_png8(tmp_path):
    h = np.linspace(0, 1, 256 * 3).reshape(3, 256)
    path = tmp_path / "h8.png"
    hm.write_png8(str(path), h)
    with Image.open(path) as img:
        assert img.mode == "L"
        got = np.asarray(img).astype(np.int64)
    np.testing.assert_array_equal(got, np.round(255 * h).astype(np.int64))


def test_png_rejects_nan(tmp_path):
    with pytest.raises(ValueError):
        hm.write_png16(str(tmp_path / "x.png"), np.array([[np.nan, 0.0]]))
