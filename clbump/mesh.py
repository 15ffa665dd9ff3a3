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

import io
import os
import re
import warnings
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .geometry import norm3, normalize_rows, power_of_two_scale
from .objfast import ObjText, corner_fields, corner_fields_slow, read_integers, read_obj_text, read_simple_obj


def _own_frozen(a, dtype, width: int) -> np.ndarray:
    """``a`` as a C-contiguous (n, width) array of ``dtype`` that no one else can write: a
    read-only copy, unless ``a`` is another Mesh's array already (read-only, its own memory)."""
    out = np.ascontiguousarray(a, dtype=dtype).reshape(-1, width)
    if isinstance(a, np.ndarray) and np.may_share_memory(out, a):  # the caller's memory
        another_meshs = not a.flags.writeable and a.flags.owndata
        if not another_meshs:
            out = out.copy()
    out.flags.writeable = False
    return out


def _handed_over(*arrays: np.ndarray) -> tuple:
    """Arrays made for a new Mesh and held by no one else, read-only: the Mesh takes them as
    they are (``_own_frozen``), without a copy of its own (46 MB for the 1M torus)."""
    for a in arrays:
        if a.flags.owndata:  # (a view's base could still be written through)
            a.flags.writeable = False
    return arrays


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh with one (u, v) per vertex.

    A Mesh does not change: its arrays are its own, read-only copies (the caller's arrays
    stay the caller's to change), and its fields cannot be set. The renderer keeps a mesh's
    upload for as long as the Mesh lives; a mesh changed in place would have been drawn as
    it was when first uploaded. For another mesh, make another Mesh.

    Attributes
    ----------
    positions : (V, 3) float64
        Vertex positions in model (world) space.
    normals : (V, 3) float64
        Unit vertex normals (the shading normals N of the contract). Rows given at another
        length are scaled to unit length (the caller's array is left as it is); a zero row
        stays zero, and the renderer gives that vertex a normal of its own.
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
        for name, dtype, width in (("positions", np.float64, 3), ("normals", np.float64, 3), ("uvs", np.float64, 2),
                                   ("faces", np.int32, 3)):
            object.__setattr__(self, name, _own_frozen(getattr(self, name), dtype, width))
        self.check()
        # The contract's N is a unit normal, and the kernels take it as one: emboss's and
        # normalmap's tangent frames, and blinn's interpolation weights. load_mesh's normals
        # are unit already; a caller's own arrays may not be (normals of length 2 had put
        # emboss's image 0.65 off its picture with unit normals). Rows within 2^-20 of unit
        # length, under float32's resolution of a unit vector, are kept bit for bit.
        sq = np.einsum("ij,ij->i", self.normals, self.normals)
        off = ~(np.abs(sq - 1.0) <= 2.0**-20)  # (sq overflows to inf or underflows to 0 at extremes: off too)
        if off.any():
            normals = self.normals.copy()
            normals[off] = normalize_rows(normals[off])
            normals.flags.writeable = False
            object.__setattr__(self, "normals", normals)

    def check(self) -> None:
        """Raise :class:`InputError` (a ValueError) naming ``source`` unless the arrays make a
        mesh the kernels can read safely: one normal and one UV per vertex, face indices in
        range (an index past the end would make a kernel read out of bounds), and no NaN or
        Inf anywhere (they would spread into the picture)."""
        nv = len(self.positions)
        if len(self.normals) != nv or len(self.uvs) != nv:
            raise InputError(self.source, f"{nv} positions but {len(self.normals)} normals and "
                                          f"{len(self.uvs)} texture coordinates: one of each per vertex")
        if self.faces.size and (int(self.faces.min()) < 0 or int(self.faces.max()) >= nv):
            raise InputError(self.source, f"face indices out of range: {int(self.faces.min())}.."
                                          f"{int(self.faces.max())} for {nv} vertices")
        for name, a in (("vertex positions", self.positions), ("texture coordinates", self.uvs),
                        ("vertex normals", self.normals)):
            if not np.isfinite(a).all():
                raise InputError(self.source, f"{name} contain NaN or Inf")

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
        return (lo + hi) * 0.5, norm3(hi - lo) * 0.5

    def transformed(self, matrix: np.ndarray) -> "Mesh":
        """The mesh under a 4x4 model matrix (normals by the inverse transpose)."""
        p, n, faces = transform_arrays(self.positions, self.normals, self.faces, matrix)
        return Mesh(*_handed_over(p, n, self.uvs, faces), self.bump_path, self.source, list(self.notes))


def transform_arrays(positions: np.ndarray, normals: np.ndarray | None, faces: np.ndarray, matrix):
    """(V, 3) positions, (V, 3) unit normals or None and (F, 3) faces under a 4x4 model matrix:
    the normals by the inverse transpose, and the winding reversed where it mirrors.
    numpy.linalg.LinAlgError where the matrix's 3 x 3 part is singular."""
    m = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
    p = positions @ m[:3, :3].T + m[:3, 3]
    n = None if normals is None else normalize_rows(normals @ np.linalg.inv(m[:3, :3]))
    if np.linalg.det(m[:3, :3]) < 0:  # a mirroring matrix flips the winding
        faces = faces[:, [0, 2, 1]]
    return p, n, faces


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
    # divided by a power of two near the largest coordinate: exact (the same normals), and the
    # cross products and their squares stay in float64's range at any scale
    positions = positions / power_of_two_scale(float(np.abs(positions).max(initial=0.0)))
    p0, p1, p2 = (positions[faces[:, i]] for i in range(3))
    face_n = np.cross(p1 - p0, p2 - p0)  # |cross| = 2 * area: area weighting for free
    acc = np.zeros((weld.max() + 1 if len(weld) else 0, 3))
    for i in range(3):
        np.add.at(acc, weld[faces[:, i]], face_n)
    return normalize_rows(acc[weld])


_MTL_BUMP = re.compile(r"^\s*(bump|map_bump)\s+(.*)$", re.IGNORECASE)


def _mtl_bump_paths(obj: ObjText | None) -> list[str]:
    """Every height map the OBJ's MTLs name (``bump`` / ``map_Bump``), in order, each once;
    none for a file that is not an OBJ (None)."""
    found = []
    if obj is None:
        return found
    folder = os.path.dirname(os.path.abspath(obj.path))
    # (split only the lines that can name one, from the text read already: reading a 120 MB
    # file again for them took 0.45 s)
    words = (line.decode(errors="replace").split(None, 1) for _, line in obj.other_lines
             if line.startswith(b"mtllib"))
    mtllibs = [w[1].strip() for w in words if len(w) == 2 and w[0] == "mtllib"]
    for lib in mtllibs:
        mtl = os.path.join(folder, lib)
        if not os.path.isfile(mtl):
            continue
        with open(mtl, "r", errors="replace") as f:
            for line in f:
                m = _MTL_BUMP.match(line.lstrip("\ufeff"))
                if not m:
                    continue
                # Options such as "-bm 0.5" come before the file name; the name may hold spaces.
                tokens = m.group(2).strip().split()
                while tokens and tokens[0].startswith("-") and len(tokens) > 1:
                    tokens = tokens[2:]
                path = os.path.join(os.path.dirname(mtl), " ".join(tokens)) if tokens else None
                if path is not None and path not in found:
                    found.append(path)
    return found


def _check_obj_faces(obj: ObjText) -> int:
    """Check an OBJ's faces for what trimesh drops or reads silently wrong.

    trimesh (``process=False``) silently accepts a face index 0, drops faces with fewer
    than three corners, and drops every normal when one ``vn`` index is out of range (and
    all UVs when one ``vt`` index is). So, before trimesh reads the file: every face needs
    three corners whose ``v``, ``vt`` and ``vn`` indices are in range (1-based, or negative
    counting back from the end). Also counts the corners with a ``vt``, for the message when
    trimesh keeps no UVs.
    Vectorised with numpy: about 1 s for a 120 MB, million-triangle file (trimesh takes 6).

    Returns
    -------
    int
        The number of triangles the faces make when fanned, for the caller to compare
        with what trimesh returns.

    Raises
    ------
    InputError
        Naming the first offending line.
    """
    path = obj.path
    if not obj.counts["f"]:
        return 0
    text, line_at = obj.body("f")
    pos, per_line = obj.tokens(text)
    short = np.flatnonzero(per_line < 3)
    if short.size:
        raise InputError(path, f"line {obj.line_number(int(line_at[short[0]]))}: a face needs at least 3 "
                               f"corners, got {int(per_line[short[0]])}")
    # (v, vt, vn) of every corner: 'a', 'a/b', 'a/b/c', 'a//c'
    b = np.frombuffer(text, dtype=np.uint8)
    slashes = np.bincount(np.searchsorted(pos, np.flatnonzero(b == 47), side="right") - 1, minlength=len(pos))
    values = read_integers(text.replace(b"//", b"/0/").replace(b"/", b" "))
    if values is not None and slashes.max(initial=0) <= 2 and len(values) == int((slashes + 1).sum()):
        fields = corner_fields(values, slashes + 1)
    else:  # empty fields ('1/'), junk: corner by corner
        fields = corner_fields_slow(text.split())
    corner_line = np.repeat(np.arange(len(per_line)), per_line)
    for j, (kind, name) in enumerate((("v", "vertex"), ("vt", "texture coordinate"), ("vn", "normal"))):
        idx, count = fields[:, j], obj.counts[kind]
        present = idx != 0 if j else np.ones(len(idx), dtype=bool)
        bad = present & ((idx > count) | (idx < -count) | (idx == 0))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            line = obj.line_number(int(line_at[corner_line[k]]))
            value = int(idx[k])
            if value == -(2**62):
                raise InputError(path, f"line {line}: face corner '{text.split()[k].decode(errors='replace')}' "
                                       "is not a valid index")
            why = "OBJ indices start at 1" if value == 0 else f"the file has {count} '{kind}' lines"
            raise InputError(path, f"line {line}: face {name} index {value} is out of range ({why})")
    # for the message when trimesh keeps no UVs of a file where only some corners have vt
    obj.corners, obj.vt_corners = len(fields), int((fields[:, 1] != 0).sum())
    return int((per_line - 2).sum())


def _trimesh_parts(path: str, obj_text: bytes | None = None) -> list:
    """(positions, uvs or None, the file's own normals or None, faces) per geometry, by trimesh;
    ``obj_text``: the OBJ's text to read instead of the file's (its MTL still found beside it)."""
    import trimesh  # half a second to import: only for files the fast reader leaves

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if obj_text is None:
                loaded = trimesh.load(path, process=False)
            else:
                loaded = trimesh.load(io.BytesIO(obj_text), file_type="obj", process=False,
                                      resolver=trimesh.resolvers.FilePathResolver(path))
    except Exception as exc:  # trimesh raises many kinds; all mean "not a mesh we can read"
        raise InputError(path, f"cannot be read as a mesh ({type(exc).__name__}: {exc})") from None
    parts = []
    for g, node, matrix in _placed_geometries(loaded):
        if not isinstance(g, trimesh.Trimesh):
            continue
        uv = getattr(g.visual, "uv", None)
        # the file's own vn, kept by process=False, sit in the cache
        n = g._cache.cache.get("vertex_normals") if "vertex_normals" in g._cache.cache else None
        v, n, f = (np.asarray(g.vertices, dtype=np.float64), None if n is None else np.asarray(n, dtype=np.float64),
                   np.asarray(g.faces, dtype=np.int64))
        if matrix is not None:
            try:
                v, n, f = transform_arrays(v, n, f, matrix)
            except np.linalg.LinAlgError:
                raise InputError(path, f"scene node {node!r} has a singular transform") from None
        parts.append((v, None if uv is None else np.asarray(uv, dtype=np.float64), n, f))
    return parts


def _placed_geometries(loaded):
    """(geometry, node name, its 4x4 world transform or None) for each placement of a
    geometry in what trimesh loaded. A scene (glTF, or an OBJ's objects) places each geometry
    by the transforms of its nodes, and may place one geometry several times: drawn from the
    geometry alone, a glTF's parts had all sat at the origin. Where every geometry is placed
    once, untransformed (every OBJ), they come in trimesh's order with no transform."""
    import trimesh

    if not isinstance(loaded, trimesh.Scene):
        return [(loaded, None, None)]
    placed = [(node, *loaded.graph[node]) for node in loaded.graph.nodes_geometry]
    names = [name for _, _, name in placed]
    if sorted(names) == sorted(loaded.geometry) and all(np.array_equal(m, np.eye(4)) for _, m, _ in placed):
        return [(g, None, None) for g in loaded.geometry.values()]
    return [(loaded.geometry[name], node, np.asarray(m, dtype=np.float64)) for node, m, name in placed]


class NoTextureCoordinates(InputError):
    """The mesh file has no texture coordinates, and they were asked for (``load_mesh``)."""


def load_mesh(path: str, need_uvs: bool = True) -> Mesh:
    """Load a mesh file with texture coordinates (any format trimesh loads).

    Parameters
    ----------
    path : str
        OBJ (or other trimesh format) with texture coordinates.
    need_uvs : bool
        False where the mesh is rendered without a bump map: a file with no texture
        coordinates then loads with every UV (0, 0), and is shaded unbumped (its triangles
        counted as UV-degenerate).

    Returns
    -------
    Mesh

    Raises
    ------
    InputError
        The file is missing, unreadable, not a mesh, empty, has non-finite values or
        out-of-range face indices; :class:`NoTextureCoordinates` (an InputError) where it has
        no texture coordinates and ``need_uvs``.
    """
    if not os.path.exists(path):
        raise InputError(path, "no such file")
    if os.path.isdir(path):
        raise InputError(path, "is a folder, not a mesh file")
    obj = read_obj_text(path) if str(path).lower().endswith(".obj") else None
    simple = read_simple_obj(obj) if obj is not None else None
    if simple is not None:
        parts = simple
    else:
        expected = _check_obj_faces(obj) if obj is not None else None
        try:
            parts = _trimesh_parts(path, obj.data if obj is not None and obj.rewritten else None)
        except InputError:
            if obj is not None:
                obj.diagnose()  # a clearer message when it finds the line
            raise
        got = sum(len(p[3]) for p in parts)
        # fewer triangles than the 'f' lines make: trimesh dropped some (none at all: the
        # check below says so)
        if expected is not None and 0 < got < expected:
            raise InputError(path, f"its faces make {expected} triangles but only {got} could be read")
    if not parts or sum(len(p[3]) for p in parts) == 0:
        raise InputError(path, "holds no triangles (no 'f' lines that make a mesh)")
    for v, uv, n, _ in parts:
        if v.ndim != 2 or v.shape[1] != 3:
            if simple is None and obj is not None:
                obj.check_numbers("v", 3, "x y z")  # names the line
            raise InputError(path, f"vertex positions must have 3 coordinates, got shape {v.shape}")
        if uv is not None and (uv.ndim != 2 or uv.shape[1] < 2):
            if simple is None and obj is not None:
                obj.check_numbers("vt", 2, "u v")
            raise InputError(path, f"texture coordinates must have 2 components (u v), got shape {uv.shape}")
        if n is not None and n.shape != v.shape:
            raise InputError(path, f"vertex normals have shape {n.shape}, positions {v.shape}")
    parts = [(v, None if uv is None else uv[:, :2], n, f) for v, uv, n, f in parts]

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
    if not any_uv and need_uvs:
        if obj is not None and getattr(obj, "vt_corners", 0):
            raise NoTextureCoordinates(path, f"only {obj.vt_corners} of {obj.corners} face corners have texture "
                                             "coordinates, and faces with and without them share one object and "
                                             "material (then no UVs can be kept); bump mapping needs UVs")
        raise NoTextureCoordinates(path, "mesh has no texture coordinates; bump mapping needs UVs")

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
    N = normalize_rows(N)
    bumps = _mtl_bump_paths(obj)
    if len(bumps) > 1:  # (a scene has one height map: SCENE.md)
        notes.append(f"its MTL names {len(bumps)} bump maps; the first, {bumps[0]}, is used for every face")
    return Mesh(*_handed_over(P, N, UV, F.astype(np.int32)), bumps[0] if bumps else None, path, notes)
