"""Generators of awkward meshes for the hard-case tests (``tests/test_hard_cases.py``).

Every function returns a :class:`clbump.mesh.Mesh` made in memory (nothing is written to
disk) and documents exactly what is degenerate about it, so that a test can assert the
renderer's counts: ``report.degenerate_uv`` (triangles whose UV edge matrix has
``|det| <= 1e-12``, ``clbump.geometry.UV_DET_EPS``) and ``report.frameless_vertices``
(vertices whose unit ``P_u`` sum, made orthogonal to N, is below ``1e-4`` of their
triangle count, or that have no UV-regular triangle of non-zero 3D area at all;
``clbump.reference.tangent_frames`` is the float64 definition).

Importable both as ``clbump.meshes.hard_cases`` (installed) and from a source checkout.
"""

from __future__ import annotations

import numpy as np

from clbump import shapes
from clbump.mesh import Mesh

__all__ = [
    "mirrored", "mirrored_plane", "mirrored_cylinder", "upper_half_faces", "unwelded",
    "degenerate_plane", "DEGENERATE_PLANE_COUNTS", "shared_pole_sphere", "collapsed_pole_sphere",
    "offset_uvs", "rotated_seam_cylinder", "big_plane", "random_soup", "asymmetric_heights",
]


def mirrored(mesh: Mesh, axis: int = 0) -> Mesh:
    """The mesh with the upper half of its u (axis 0) or v (axis 1) range mirrored.

    Vertices with ``uv[axis] > 0.5`` get ``uv[axis] -> 1 - uv[axis]`` (exact in float64
    for the dyadic grid values of the shapes here); positions, normals and faces are
    unchanged. Where a grid has a vertex column at exactly 0.5, no triangle straddles
    the mirror line: each triangle is wholly in the lower (kept) or upper (mirrored)
    half, and the upper half's triangles have ``sigma = -1``.
    """
    uv = mesh.uvs.copy()
    upper = uv[:, axis] > 0.5
    uv[upper, axis] = 1.0 - uv[upper, axis]
    return Mesh(mesh.positions, mesh.normals, uv, mesh.faces, mesh.bump_path,
                f"{mesh.source} mirrored", list(mesh.notes))


def upper_half_faces(mesh: Mesh, axis: int = 0) -> np.ndarray:
    """(F,) bool: the triangles that :func:`mirrored` mirrors (all corners >= 0.5, one > 0.5)."""
    t = mesh.uvs[mesh.faces][:, :, axis]
    return (t >= 0.5).all(axis=1) & (t > 0.5).any(axis=1)


def mirrored_plane(divisions: int = 8) -> Mesh:
    """``shapes.plane(divisions)`` (2 x 2, facing +z) mirrored in u at x = 0.

    ``divisions`` must be even, so that the vertex column x = 0 is u = 0.5 exactly.
    """
    if divisions % 2:
        raise ValueError("divisions must be even (a vertex column on the mirror line)")
    return mirrored(shapes.plane(divisions=divisions))


def mirrored_cylinder(segments: int = 64, rings: int = 4) -> Mesh:
    """``shapes.cylinder`` mirrored in u: the half x < 0 (u > 0.5) runs its u backwards.

    ``segments`` must be even (a vertex column at u = 0.5, the back, -z).
    """
    if segments % 2:
        raise ValueError("segments must be even (a vertex column on the mirror line)")
    return mirrored(shapes.cylinder(segments=segments, rings=rings))


def unwelded(mesh: Mesh) -> Mesh:
    """Every triangle with its own three vertices (a triangle soup): vertex ``3 t + k``
    is corner k of triangle t. Changing one triangle's UVs then touches no other."""
    idx = mesh.faces.reshape(-1)
    faces = np.arange(3 * mesh.n_faces, dtype=np.int32).reshape(-1, 3)
    return Mesh(mesh.positions[idx], mesh.normals[idx], mesh.uvs[idx], faces, mesh.bump_path,
                f"{mesh.source} unwelded", list(mesh.notes))


#: What :func:`degenerate_plane` holds, by construction (see its docstring).
DEGENERATE_PLANE_COUNTS = {"triangles": 32 + 6, "degenerate_uv": 4, "frameless_vertices": 11}


def degenerate_plane() -> Mesh:
    """A 4 x 4-quad plane (32 regular triangles, z = 0, facing +z) plus six bad ones.

    Appended, in this order (faces 32..37):

    - 32: ``(0, 0, 1)`` on the plane's own vertices: a repeated vertex, zero 3D and UV
      area. UV-degenerate. Vertices 0 and 1 keep their frames from the plane.
    - 33: ``(a, a, b)`` on two new vertices: repeated vertex. UV-degenerate; a and b
      frameless (2).
    - 34: a visible triangle (z = 0.25, in front of the plane) whose three UVs are one
      point: zero UV area, non-zero 3D area. UV-degenerate (shaded unbumped); 3 frameless.
    - 35: a visible triangle (z = 0.3) with collinear UVs: zero UV area. UV-degenerate; 3
      frameless.
    - 36: three collinear positions (zero 3D area) with regular UVs: not UV-degenerate; its
      P_u = (2, 0, 0) and P_v = (0.5, 0, 0) lie along the line, so a frame exists (T = +x,
      N = +z): 0 frameless.
    - 37: three equal positions with regular UVs: P_u = P_v = 0, so no frame: 3 frameless.

    Totals: 38 triangles, 4 UV-degenerate (32..35), 11 frameless vertices.
    """
    base = shapes.plane(size=2.0, divisions=4)
    P, N, UV = [base.positions], [base.normals], [base.uvs]
    faces = [base.faces.astype(np.int64)]
    nv = base.n_vertices
    z = np.array([0.0, 0.0, 1.0])

    def add(positions, uvs):
        nonlocal nv
        positions = np.asarray(positions, dtype=np.float64)
        P.append(positions)
        N.append(np.tile(z, (len(positions), 1)))
        UV.append(np.asarray(uvs, dtype=np.float64))
        first = nv
        nv += len(positions)
        return first

    faces.append(np.array([[0, 0, 1]]))                                           # 32
    a = add([[0.5, -0.5, 0.1], [0.7, -0.4, 0.1]], [[0.2, 0.2], [0.6, 0.3]])
    faces.append(np.array([[a, a, a + 1]]))                                       # 33
    a = add([[-0.6, -0.6, 0.25], [-0.1, -0.6, 0.25], [-0.35, -0.1, 0.25]], [[0.3, 0.3]] * 3)
    faces.append(np.array([[a, a + 1, a + 2]]))                                   # 34
    a = add([[0.1, 0.1, 0.3], [0.6, 0.1, 0.3], [0.35, 0.6, 0.3]], [[0.1, 0.1], [0.2, 0.2], [0.4, 0.4]])
    faces.append(np.array([[a, a + 1, a + 2]]))                                   # 35
    a = add([[-0.8, 0.5, 0.05], [-0.4, 0.5, 0.05], [-0.5, 0.5, 0.05]], [[0.1, 0.7], [0.3, 0.7], [0.2, 0.9]])
    faces.append(np.array([[a, a + 1, a + 2]]))                                   # 36
    a = add([[0.4, 0.8, 0.05]] * 3, [[0.5, 0.5], [0.7, 0.5], [0.5, 0.7]])
    faces.append(np.array([[a, a + 1, a + 2]]))                                   # 37
    return Mesh(np.concatenate(P), np.concatenate(N), np.concatenate(UV),
                np.concatenate(faces).astype(np.int32), source="<degenerate plane>")


def _pole_sphere(segments: int, rings: int, shared: bool) -> Mesh:
    """Latitude/longitude grid sphere whose pole rows are collapsed onto the poles."""
    u = np.arange(segments + 1, dtype=np.float64) / segments
    v = np.arange(rings + 1, dtype=np.float64) / rings
    uu, vv = np.meshgrid(u, v, indexing="xy")  # (rings+1, segments+1)
    lon, lat = 2.0 * np.pi * uu, np.pi * (vv - 0.5)
    sl, cl = np.sin(lon), np.cos(lon)
    sl[:, -1], cl[:, -1] = sl[:, 0], cl[:, 0]
    cr, sr = np.cos(lat), np.sin(lat)
    cr[0], cr[-1], sr[0], sr[-1] = 0.0, 0.0, -1.0, 1.0  # poles exactly on the axis
    n = np.stack([cr * sl, sr, cr * cl], axis=-1).reshape(-1, 3)
    uv = np.stack([uu, vv], axis=-1).reshape(-1, 2)
    stride = segments + 1
    i, j = np.meshgrid(np.arange(segments), np.arange(rings), indexing="xy")
    a = j * stride + i
    b, c, d = a + 1, a + stride + 1, a + stride
    t0 = np.stack([a, b, c], -1).reshape(-1, 3)
    t1 = np.stack([a, c, d], -1).reshape(-1, 3)
    faces = np.stack([t0, t1], axis=1).reshape(-1, 3)
    if not shared:
        return Mesh(n, n, uv, faces.astype(np.int32), source="<collapsed-pole sphere>")
    # one vertex per pole: the first of its row; the other row vertices are dropped
    south, north = 0, rings * stride
    remap = np.arange(len(n))
    remap[1:stride] = south
    remap[north + 1:] = north
    faces = remap[faces]
    keep = np.ones(len(n), bool)
    keep[1:stride] = False
    keep[north + 1:] = False
    new_index = np.cumsum(keep) - 1
    faces = new_index[faces]
    uv = uv[keep].copy()
    uv[0] = (0.5, 0.0)
    uv[new_index[north]] = (0.5, 1.0)
    return Mesh(n[keep], n[keep], uv, faces.astype(np.int32), source="<shared-pole sphere>")


def shared_pole_sphere(segments: int = 32, rings: int = 16) -> Mesh:
    """A grid sphere whose poles are single vertices shared by all their triangles.

    The quad grid of ``segments x rings`` quads is kept, so each pole band has
    ``segments`` triangles ``(p, p, x)`` (a repeated vertex: zero 3D and UV area,
    UV-degenerate) and ``segments`` regular triangles around the pole whose unit P_u
    (along their chords, ``segments`` directions evenly around the axis) cancel at the
    pole: its tangent frame collapses.

    Counts: ``2 segments rings`` triangles, ``2 segments`` UV-degenerate, 2 frameless
    vertices (the poles). Pole UVs are (0.5, 0) and (0.5, 1).
    """
    return _pole_sphere(segments, rings, shared=True)


def collapsed_pole_sphere(segments: int = 32, rings: int = 16) -> Mesh:
    """A grid sphere whose pole rows keep ``segments + 1`` vertices, all at the pole.

    Each pole band's triangles with two corners on the pole row have zero 3D area but
    regular UVs (what many exporters write): their two pole corners differ only in u,
    so the UV solve gives P_u = 0 and they add nothing to their vertices' frames. Every
    pole-row vertex but one per pole also belongs to a regular triangle and gets a
    frame from it; the south row's last vertex (u = 1) and the north row's first
    (u = 0) belong only to a zero-area triangle and are frameless.

    Counts: ``2 segments rings`` triangles, 0 UV-degenerate, 2 frameless vertices.
    """
    return _pole_sphere(segments, rings, shared=False)


def offset_uvs(mesh: Mesh, du: float, dv: float | None = None) -> Mesh:
    """The mesh with ``(du, dv)`` added to every UV (``dv`` defaults to ``du``)."""
    dv = du if dv is None else dv
    return Mesh(mesh.positions, mesh.normals, mesh.uvs + np.array([du, dv]), mesh.faces, mesh.bump_path,
                f"{mesh.source} uv+({du:g}, {dv:g})", list(mesh.notes))


def rotated_seam_cylinder(segments: int = 64, rings: int = 8) -> Mesh:
    """``shapes.cylinder`` turned 180 degrees about y with u -> u + 0.5: the same surface
    and the same texture placement (with repeat) as the plain cylinder, but its seam is
    at the back (-z) instead of the front (+z). UVs run over [0.5, 1.5].

    ``segments`` must be even so that both meshes have vertices at the same angles.
    """
    if segments % 2:
        raise ValueError("segments must be even")
    m = shapes.cylinder(segments=segments, rings=rings)
    flip = np.array([-1.0, 1.0, -1.0])
    return Mesh(m.positions * flip, m.normals * flip, m.uvs + np.array([0.5, 0.0]), m.faces,
                source="<cylinder, seam at the back>")


def big_plane(size: float = 1e4, divisions: int = 1) -> Mesh:
    """``shapes.plane(size, divisions)``: with the default, two triangles 1e4 across."""
    return shapes.plane(size=size, divisions=divisions)


def random_soup(rng: np.random.Generator, n_triangles: int = 4) -> Mesh:
    """A few random triangles in [-1, 1]^3 with random UVs and normals near their own."""
    P = rng.uniform(-1.0, 1.0, (3 * n_triangles, 3))
    faces = np.arange(3 * n_triangles, dtype=np.int32).reshape(-1, 3)
    g = np.cross(P[faces[:, 1]] - P[faces[:, 0]], P[faces[:, 2]] - P[faces[:, 0]])
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    N = np.repeat(g, 3, axis=0) + 0.3 * rng.standard_normal((3 * n_triangles, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    UV = rng.uniform(-0.5, 1.5, (3 * n_triangles, 2))
    return Mesh(P, N, UV, faces, source="<random soup>")


def asymmetric_heights(width: int = 256, height: int = 128, seed: int = 5) -> np.ndarray:
    """A smooth, tileable height map with no mirror symmetry, (height, width) float32 in [0, 1].

    (The bundled bricks are symmetric under ``np.fliplr`` up to a shift, so they cannot show
    a mirrored lookup.) A sum of a few random Fourier modes with random phases.
    """
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width] + 0.5
    h = np.zeros((height, width))
    for _ in range(6):
        kx, ky = rng.integers(1, 6), rng.integers(0, 4)
        h += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * (kx * x / width + ky * y / height) + rng.uniform(0, 2 * np.pi))
    h += 0.8 * np.sin(2 * np.pi * x / width) ** 3  # odd in x about every mirror line
    h = (h - h.min()) / (h.max() - h.min())
    return h.astype(np.float32)
