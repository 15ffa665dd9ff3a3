"""Procedural triangle meshes with texture coordinates, and an OBJ writer.

Every generator returns a :class:`clbump.mesh.Mesh` with float64 positions,
unit normals and (u, v) per vertex, and int32 triangles wound
counter-clockwise seen from outside (the front, as ``SCENE.md`` defines it).

Conventions shared by the parametric shapes:

- Angles around the y axis are measured from +z toward +x, so that u grows
  counter-clockwise seen from +y: a point at angle ``2 pi u`` on a circle of
  radius r is ``(r sin(2 pi u), ., r cos(2 pi u))``.
- Every periodic parameter has a seam: the column (or row) at parameter 0 is
  duplicated at parameter 1 with *bit-identical* positions and normals (copied,
  not recomputed, so welding by exact position, as
  :func:`clbump.mesh.vertex_normals` does, joins the two sides).
- For a vertex grid indexed (i along u, j along v), the quad
  ``(i, j), (i+1, j), (i+1, j+1), (i, j+1)`` is split along the same diagonal
  into ``(i,j) (i+1,j) (i+1,j+1)`` and ``(i,j) (i+1,j+1) (i,j+1)``; since
  ``dP/du x dP/dv`` points outward on every shape here, that winding is the
  front.
"""

from __future__ import annotations

import numpy as np

from .mesh import Mesh

__all__ = ["cylinder", "plane", "uv_sphere", "torus", "subdivide", "write_obj"]


def _grid_faces(nu: int, nv: int, row_stride: int | None = None, offset: int = 0) -> np.ndarray:
    """Triangles of an (nu x nv)-quad grid of (nu+1) x (nv+1) vertices.

    Vertex (i, j) has index ``offset + j * row_stride + i`` (row_stride
    defaults to nu + 1).

    Returns
    -------
    (2 * nu * nv, 3) int32
    """
    stride = nu + 1 if row_stride is None else row_stride
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="xy")  # (nv, nu)
    a = offset + j * stride + i
    b = a + 1
    c = a + stride + 1
    d = a + stride
    t0 = np.stack([a, b, c], axis=-1).reshape(-1, 3)
    t1 = np.stack([a, c, d], axis=-1).reshape(-1, 3)
    # Interleave the two triangles of each quad: quad q -> faces 2q, 2q+1.
    return np.stack([t0, t1], axis=1).reshape(-1, 3).astype(np.int32)


def _check_count(name: str, value: int, minimum: int) -> int:
    if int(value) != value or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value


def cylinder(radius: float = 1.0, height: float = 2.0, segments: int = 64, rings: int = 8) -> Mesh:
    """Open cylinder (no caps) around +y, centred at the origin.

    Parameters
    ----------
    radius : float
        Radius, > 0.
    height : float
        Extent along y, from ``-height/2`` to ``+height/2``; > 0.
    segments : int
        Quads around the axis, >= 3.
    rings : int
        Quads along the axis, >= 1.

    Returns
    -------
    Mesh
        ``(segments + 1) * (rings + 1)`` vertices, ``2 * segments * rings``
        triangles. Vertex ``j * (segments + 1) + i`` has
        ``u = i / segments``, ``v = j / rings``, position
        ``(r sin(2 pi u), v * height - height/2, r cos(2 pi u))`` and normal
        ``(sin(2 pi u), 0, cos(2 pi u))``. Column ``i = segments`` (u = 1)
        duplicates column 0 exactly.
    """
    radius = _check_positive("radius", radius)
    height = _check_positive("height", height)
    segments = _check_count("segments", segments, 3)
    rings = _check_count("rings", rings, 1)

    u = np.arange(segments + 1, dtype=np.float64) / segments
    v = np.arange(rings + 1, dtype=np.float64) / rings
    uu, vv = np.meshgrid(u, v, indexing="xy")  # (rings+1, segments+1)
    ang = 2.0 * np.pi * uu
    s, c = np.sin(ang), np.cos(ang)
    s[:, -1], c[:, -1] = s[:, 0], c[:, 0]  # exact seam
    normals = np.stack([s, np.zeros_like(s), c], axis=-1)
    positions = np.stack([radius * s, vv * height - 0.5 * height, radius * c], axis=-1)
    uvs = np.stack([uu, vv], axis=-1)
    return Mesh(positions.reshape(-1, 3), normals.reshape(-1, 3), uvs.reshape(-1, 2),
                _grid_faces(segments, rings), source="<cylinder>")


def plane(size: float = 2.0, divisions: int = 1, z: float = 0.0) -> Mesh:
    """Square in the plane ``z = z``, centred on the z axis, facing +z.

    Parameters
    ----------
    size : float
        Side length, > 0; x and y run from ``-size/2`` to ``+size/2``.
    divisions : int
        Quads per side, >= 1 (each quad is two triangles, split along the
        diagonal from its (u-, v-) corner to its (u+, v+) corner).
    z : float
        Height of the plane.

    Returns
    -------
    Mesh
        ``(divisions + 1)**2`` vertices, ``2 * divisions**2`` triangles,
        u along +x and v along +y covering [0, 1]^2, normals +z.
    """
    size = _check_positive("size", size)
    divisions = _check_count("divisions", divisions, 1)
    t = np.arange(divisions + 1, dtype=np.float64) / divisions
    uu, vv = np.meshgrid(t, t, indexing="xy")
    positions = np.stack([(uu - 0.5) * size, (vv - 0.5) * size, np.full_like(uu, float(z))], axis=-1)
    normals = np.zeros_like(positions)
    normals[..., 2] = 1.0
    uvs = np.stack([uu, vv], axis=-1)
    return Mesh(positions.reshape(-1, 3), normals.reshape(-1, 3), uvs.reshape(-1, 2),
                _grid_faces(divisions, divisions), source="<plane>")


def uv_sphere(radius: float = 1.0, segments: int = 64, rings: int = 32) -> Mesh:
    """Latitude/longitude sphere centred at the origin, poles on the y axis.

    Parameters
    ----------
    radius : float
        Radius, > 0.
    segments : int
        Divisions in longitude, >= 3.
    rings : int
        Divisions in latitude (bands from pole to pole), >= 2.

    Returns
    -------
    Mesh
        Vertex layout, in order: ``segments`` south-pole vertices at
        ``u = (i + 0.5) / segments, v = 0``; ``rings - 1`` latitude rows of
        ``segments + 1`` vertices each (``u = i / segments``,
        ``v = j / rings``, the u = 1 column an exact copy of u = 0); then
        ``segments`` north-pole vertices at ``v = 1``. A point at (u, v) is
        ``r (cos(lat) sin(lon), sin(lat), cos(lat) cos(lon))`` with
        ``lon = 2 pi u``, ``lat = pi (v - 1/2)``. Normals = position / radius.
        Triangles: one per segment in each pole band, two per quad elsewhere:
        ``2 * segments * (rings - 1)`` in all.
    """
    radius = _check_positive("radius", radius)
    segments = _check_count("segments", segments, 3)
    rings = _check_count("rings", rings, 2)

    # Interior latitude rows j = 1 .. rings-1.
    u = np.arange(segments + 1, dtype=np.float64) / segments
    v = np.arange(1, rings, dtype=np.float64) / rings
    uu, vv = np.meshgrid(u, v, indexing="xy")  # (rings-1, segments+1)
    lon = 2.0 * np.pi * uu
    lat = np.pi * (vv - 0.5)
    sl, cl = np.sin(lon), np.cos(lon)
    sl[:, -1], cl[:, -1] = sl[:, 0], cl[:, 0]  # exact seam
    ny, cr = np.sin(lat), np.cos(lat)
    n_mid = np.stack([cr * sl, ny, cr * cl], axis=-1).reshape(-1, 3)
    uv_mid = np.stack([uu, vv], axis=-1).reshape(-1, 2)

    up = (np.arange(segments, dtype=np.float64) + 0.5) / segments
    n_south = np.tile([0.0, -1.0, 0.0], (segments, 1))
    n_north = np.tile([0.0, 1.0, 0.0], (segments, 1))
    uv_south = np.stack([up, np.zeros(segments)], axis=-1)
    uv_north = np.stack([up, np.ones(segments)], axis=-1)

    normals = np.concatenate([n_south, n_mid, n_north])
    uvs = np.concatenate([uv_south, uv_mid, uv_north])
    positions = radius * normals

    stride = segments + 1
    mid0 = segments                       # first vertex of latitude row j = 1
    north0 = mid0 + (rings - 1) * stride  # first north-pole vertex
    i = np.arange(segments)
    south = np.stack([i, mid0 + i + 1, mid0 + i], axis=-1)
    last = mid0 + (rings - 2) * stride
    north = np.stack([last + i, last + i + 1, north0 + i], axis=-1)
    parts = [south]
    if rings > 2:
        parts.append(_grid_faces(segments, rings - 2, stride, offset=mid0))
    parts.append(north)
    faces = np.concatenate(parts).astype(np.int32)
    return Mesh(positions, normals, uvs, faces, source="<uv_sphere>")


def torus(major: float = 1.0, minor: float = 0.35, segments: int = 64, rings: int = 32) -> Mesh:
    """Ring torus around the y axis, centred at the origin.

    Parameters
    ----------
    major : float
        Distance from the y axis to the centre of the tube, > minor.
    minor : float
        Tube radius, > 0.
    segments : int
        Divisions around the major circle (along u), >= 3.
    rings : int
        Divisions around the tube (along v), >= 3.

    Returns
    -------
    Mesh
        ``(segments + 1) * (rings + 1)`` vertices, ``2 * segments * rings``
        triangles. With ``phi = 2 pi u``, ``theta = 2 pi v``:
        normal ``n = (cos(theta) sin(phi), sin(theta), cos(theta) cos(phi))``,
        position ``major * (sin(phi), 0, cos(phi)) + minor * n``. v = 0 is the
        outer equator, v grows upward over the outside. Both seams (u = 1,
        v = 1) duplicate u = 0 / v = 0 exactly.
    """
    major = _check_positive("major", major)
    minor = _check_positive("minor", minor)
    if minor >= major:
        raise ValueError(f"minor ({minor}) must be smaller than major ({major})")
    segments = _check_count("segments", segments, 3)
    rings = _check_count("rings", rings, 3)

    u = np.arange(segments + 1, dtype=np.float64) / segments
    v = np.arange(rings + 1, dtype=np.float64) / rings
    uu, vv = np.meshgrid(u, v, indexing="xy")  # (rings+1, segments+1)
    sp, cp = np.sin(2.0 * np.pi * uu), np.cos(2.0 * np.pi * uu)
    st, ct = np.sin(2.0 * np.pi * vv), np.cos(2.0 * np.pi * vv)
    for a in (sp, cp):
        a[:, -1] = a[:, 0]
    for a in (st, ct):
        a[-1, :] = a[0, :]
    normals = np.stack([ct * sp, st, ct * cp], axis=-1)
    centre = np.stack([sp, np.zeros_like(sp), cp], axis=-1) * major
    positions = centre + minor * normals
    uvs = np.stack([uu, vv], axis=-1)
    return Mesh(positions.reshape(-1, 3), normals.reshape(-1, 3), uvs.reshape(-1, 2),
                _grid_faces(segments, rings), source="<torus>")


def subdivide(mesh: Mesh, levels: int = 1) -> Mesh:
    """1-to-4 midpoint subdivision, repeated ``levels`` times.

    Each triangle ``(a, b, c)`` with edge midpoints ``ab, bc, ca`` becomes
    ``(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)`` (same winding).
    Midpoints are shared between the triangles that share an edge (by vertex
    index: edges on a UV seam, whose vertices are split, get one midpoint per
    side, at the same position). Positions and UVs are interpolated linearly,
    normals too and then renormalised. The surface does not move: no
    smoothing.

    Parameters
    ----------
    mesh : Mesh
    levels : int
        Number of subdivision steps, >= 0.

    Returns
    -------
    Mesh
        A new mesh with ``4**levels`` times the faces; the original vertices
        keep their indices, new vertices are appended.
    """
    levels = _check_count("levels", levels, 0)
    P = mesh.positions.copy()
    N = mesh.normals.copy()
    UV = mesh.uvs.copy()
    F = mesh.faces.astype(np.int64)
    for _ in range(levels):
        nv = len(P)
        # Edges in face order: (a,b), (b,c), (c,a) for every face -> (F, 3, 2).
        e = np.stack([F, np.roll(F, -1, axis=1)], axis=-1)
        lo = np.minimum(e[..., 0], e[..., 1]).reshape(-1)
        hi = np.maximum(e[..., 0], e[..., 1]).reshape(-1)
        key = lo * nv + hi
        _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        ea, eb = lo[first], hi[first]
        mid = (nv + inverse.reshape(-1, 3)).astype(np.int64)  # (F, 3): ab, bc, ca
        P = np.concatenate([P, 0.5 * (P[ea] + P[eb])])
        UV = np.concatenate([UV, 0.5 * (UV[ea] + UV[eb])])
        nm = 0.5 * (N[ea] + N[eb])
        length = np.linalg.norm(nm, axis=1, keepdims=True)
        # Opposite normals on an edge average to zero: keep the first endpoint's.
        nm = np.where(length > 1e-12, nm / np.where(length > 1e-12, length, 1.0), N[ea])
        N = np.concatenate([N, nm])
        a, b, c = F[:, 0], F[:, 1], F[:, 2]
        ab, bc, ca = mid[:, 0], mid[:, 1], mid[:, 2]
        F = np.stack([
            np.stack([a, ab, ca], axis=-1),
            np.stack([ab, b, bc], axis=-1),
            np.stack([ca, bc, c], axis=-1),
            np.stack([ab, bc, ca], axis=-1),
        ], axis=1).reshape(-1, 3)
    if len(P) > np.iinfo(np.int32).max:
        raise ValueError("subdivided mesh has too many vertices for int32 faces")
    source = mesh.source if levels == 0 else f"{mesh.source} subdivided x{levels}"
    return Mesh(P, N, UV, F.astype(np.int32), mesh.bump_path, source, list(mesh.notes))


def write_obj(path: str, mesh: Mesh) -> None:
    """Write a mesh as a Wavefront OBJ with per-vertex ``v``, ``vt``, ``vn``.

    Faces are written ``f a/a/a b/b/b c/c/c`` (1-based; one index for all
    three attributes). Numbers use ``%.9g``. The file loads back through
    :func:`clbump.mesh.load_mesh` with the same vertex order, UVs and faces.

    Parameters
    ----------
    path : str
        Output file (overwritten).
    mesh : Mesh
    """
    P = np.asarray(mesh.positions, dtype=np.float64)
    UV = np.asarray(mesh.uvs, dtype=np.float64)
    N = np.asarray(mesh.normals, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64) + 1
    lines = [f"# {mesh.source}: {len(P)} vertices, {len(F)} triangles\n"]
    lines.append("".join("v %.9g %.9g %.9g\n" % tuple(p) for p in P.tolist()))
    lines.append("".join("vt %.9g %.9g\n" % tuple(t) for t in UV.tolist()))
    lines.append("".join("vn %.9g %.9g %.9g\n" % tuple(n) for n in N.tolist()))
    lines.append("".join("f %d/%d/%d %d/%d/%d %d/%d/%d\n" % (a, a, a, b, b, b, c, c, c)
                         for a, b, c in F.tolist()))
    with open(path, "w", newline="\n") as f:
        f.write("".join(lines))
