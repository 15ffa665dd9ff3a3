"""Triangle meshes with texture coordinates: the arrays every stage reads.

A :class:`Mesh` is four arrays (numpy, explicit dtypes) and nothing else:
positions, normals, texture coordinates per vertex, and triangles as vertex
indices. Loading follows ``SCENE.md`` ("Mesh"): OBJ files keep their own
``vn`` normals, polygons are fanned from their first vertex (trimesh does
this), and a mesh without normals gets area-weighted vertex normals averaged
over every face that shares the vertex's *position*, so vertices split along
UV seams get the same normal.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .objfast import read_simple_obj


@dataclass
class Mesh:
    """A triangle mesh with one (u, v) per vertex.

    Attributes
    ----------
    positions : (V, 3) float64
        Vertex positions in model (world) space.
    normals : (V, 3) float64
        Unit vertex normals (the shading normals N of the contract).
    uvs : (V, 2) float64
        Texture coordinates, OBJ ``vt`` convention: (0, 0) is the bottom-left
        of the height image.
    faces : (F, 3) int32
        Vertex indices, counter-clockwise (seen from the front).
    bump_path : str or None
        Height map named by the mesh's MTL (``bump`` / ``map_Bump``), if any.
    source : str
        Where the mesh came from (a file path or a generator's name), for messages.
    """

    positions: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    faces: np.ndarray
    bump_path: str | None = None
    source: str = "<array>"
    notes: list[str] = field(default_factory=list)

    def __post_init__(self):
        self.positions = np.ascontiguousarray(self.positions, dtype=np.float64).reshape(-1, 3)
        self.normals = np.ascontiguousarray(self.normals, dtype=np.float64).reshape(-1, 3)
        self.uvs = np.ascontiguousarray(self.uvs, dtype=np.float64).reshape(-1, 2)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32).reshape(-1, 3)

    @property
    def n_vertices(self) -> int:
        return len(self.positions)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """Centre and radius of the axis-aligned bounding box's sphere.

        Returns
        -------
        centre : (3,) float64
        radius : float
            Half the box diagonal (0 for a single point).
        """
        lo = self.positions.min(axis=0)
        hi = self.positions.max(axis=0)
        return (lo + hi) * 0.5, float(np.linalg.norm(hi - lo) * 0.5)

    def transformed(self, matrix: np.ndarray) -> "Mesh":
        """The mesh under a 4x4 model matrix (normals by the inverse transpose)."""
        m = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
        p = self.positions @ m[:3, :3].T + m[:3, 3]
        n = self.normals @ np.linalg.inv(m[:3, :3])
        n = _normalize_rows(n)
        faces = self.faces
        if np.linalg.det(m[:3, :3]) < 0:  # a mirroring matrix flips the winding
            faces = faces[:, [0, 2, 1]]
        return Mesh(p, n, self.uvs.copy(), faces, self.bump_path, self.source, list(self.notes))


def _normalize_rows(v: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(v, axis=1, keepdims=True)
    return np.where(length > 0, v / np.where(length > 0, length, 1.0), 0.0)


def vertex_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals, shared by all vertices at one position.

    Parameters
    ----------
    positions : (V, 3) float64
    faces : (F, 3) int

    Returns
    -------
    (V, 3) float64
        Unit normals; a vertex touched only by zero-area faces gets (0, 0, 0)
        here and is given a valid normal by the renderer's fallback.
    """
    positions = np.asarray(positions, dtype=np.float64)
    # Weld by exact position so that seam-split vertices share one normal.
    _, weld = np.unique(positions, axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    p0, p1, p2 = (positions[faces[:, i]] for i in range(3))
    face_n = np.cross(p1 - p0, p2 - p0)  # |cross| = 2 * area: area weighting for free
    acc = np.zeros((weld.max() + 1 if len(weld) else 0, 3))
    for i in range(3):
        np.add.at(acc, weld[faces[:, i]], face_n)
    return _normalize_rows(acc[weld])


_MTL_BUMP = re.compile(r"^\s*(bump|map_bump)\s+(.*)$", re.IGNORECASE)


def _mtl_bump_path(obj_path: str) -> str | None:
    """The height map named in the OBJ's MTL (``bump`` / ``map_Bump``), or None."""
    folder = os.path.dirname(os.path.abspath(obj_path))
    try:
        with open(obj_path, "r", errors="replace") as f:
            mtllibs = [line.split(None, 1)[1].strip() for line in f if line.startswith("mtllib ")]
    except OSError:
        return None
    for lib in mtllibs:
        mtl = os.path.join(folder, lib)
        if not os.path.isfile(mtl):
            continue
        with open(mtl, "r", errors="replace") as f:
            for line in f:
                m = _MTL_BUMP.match(line)
                if not m:
                    continue
                # Options such as "-bm 0.5" come before the file name; the name may hold spaces.
                tokens = m.group(2).strip().split()
                while tokens and tokens[0].startswith("-") and len(tokens) > 1:
                    tokens = tokens[2:]
                if tokens:
                    return os.path.join(os.path.dirname(mtl), " ".join(tokens))
    return None


def _trimesh_parts(path: str) -> list:
    """(positions, uvs or None, the file's own normals or None, faces) per geometry, by trimesh."""
    import trimesh  # half a second to import: only for files the fast reader leaves

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loaded = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many kinds; all mean "not a mesh we can read"
        raise InputError(path, f"cannot be read as a mesh ({type(exc).__name__}: {exc})") from None
    geoms = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
    parts = []
    for g in geoms:
        if not isinstance(g, trimesh.Trimesh):
            continue
        uv = getattr(g.visual, "uv", None)
        # the file's own vn, kept by process=False, sit in the cache
        n = g._cache.cache.get("vertex_normals") if "vertex_normals" in g._cache.cache else None
        parts.append((np.asarray(g.vertices, dtype=np.float64),
                      None if uv is None else np.asarray(uv, dtype=np.float64),
                      None if n is None else np.asarray(n, dtype=np.float64),
                      np.asarray(g.faces, dtype=np.int64)))
    return parts


def load_mesh(path: str) -> Mesh:
    """Load a mesh file with texture coordinates (any format trimesh loads).

    Parameters
    ----------
    path : str
        OBJ (or other trimesh format) with texture coordinates.

    Returns
    -------
    Mesh

    Raises
    ------
    InputError
        The file is missing, unreadable, not a mesh, empty, has no texture
        coordinates, has non-finite values or out-of-range face indices.
    """
    if not os.path.exists(path):
        raise InputError(path, "no such file")
    if os.path.isdir(path):
        raise InputError(path, "is a folder, not a mesh file")
    simple = read_simple_obj(path) if str(path).lower().endswith(".obj") else None
    if simple is not None:
        parts = [simple]
    else:
        parts = _trimesh_parts(path)
    if not parts or sum(len(p[3]) for p in parts) == 0:
        raise InputError(path, "holds no triangles")

    positions, normals, uvs, faces, notes = [], [], [], [], []
    offset = 0
    any_uv = False
    for v, uv, n, f in parts:
        if uv is not None and len(uv) == len(v):
            any_uv = True
        else:
            # Faces without vt (a mixed file): their UV triangles have zero area, so the
            # renderer shades them unbumped and counts them as degenerate-UV triangles.
            uv = np.zeros((len(v), 2))
            notes.append(f"{len(f)} faces have no texture coordinates")
        positions.append(v)
        uvs.append(uv)
        normals.append(n)
        faces.append(f + offset)
        offset += len(v)
    if not any_uv:
        raise InputError(path, "mesh has no texture coordinates; bump mapping needs UVs")

    P = np.concatenate(positions)
    F = np.concatenate(faces)
    UV = np.concatenate(uvs)
    if not np.all(np.isfinite(P)):
        raise InputError(path, "vertex positions contain NaN or Inf")
    if not np.all(np.isfinite(UV)):
        raise InputError(path, "texture coordinates contain NaN or Inf")
    if F.size and (F.min() < 0 or F.max() >= len(P)):
        raise InputError(path, "face indices out of range")
    if any(n is None for n in normals):
        computed = vertex_normals(P, F)
        N = np.concatenate(
            [computed[s : s + len(p)] if n is None else n
             for s, p, n in zip(np.cumsum([0] + [len(p) for p in positions[:-1]]), positions, normals)]
        )
    else:
        N = np.concatenate(normals)
    if not np.all(np.isfinite(N)):
        raise InputError(path, "vertex normals contain NaN or Inf")
    N = _normalize_rows(N)
    return Mesh(P, N, UV, F.astype(np.int32), _mtl_bump_path(path), path, notes)
