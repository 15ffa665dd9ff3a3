"""A fast reader for plain OBJ files, giving exactly what trimesh gives them.

Importing trimesh costs about half a second, more than a whole render of the
default scene. Plain OBJ files (the ones ``meshes/generate.py`` writes: ``v``,
``vt``, optional ``vn``, triangles whose corners use one index for all three,
at most one material) are read here with numpy instead; anything else returns
None and goes to trimesh. ``tests/test_objfast.py`` checks that both readers
give the same arrays on every mesh they both read.
"""

from __future__ import annotations

import numpy as np

_SKIPPED = {"o", "g", "s", "mtllib"}


def read_simple_obj(path: str):
    """Read a plain OBJ, or return None when it is not one.

    Returns
    -------
    (positions (V, 3) float64, uvs (V, 2) float64, normals (V, 3) float64 or None,
    faces (F, 3) int64) or None
    """
    try:
        with open(path, "r", encoding="utf-8") as f:
            lines = f.read().splitlines()
    except (OSError, UnicodeDecodeError):
        return None
    groups = {"v": [], "vt": [], "vn": [], "f": []}
    materials = 0
    for line in lines:
        line = line.strip()
        if not line or line[0] == "#":
            continue
        key, _, rest = line.partition(" ")
        if key in groups:
            groups[key].append(rest)
        elif key == "usemtl":
            materials += 1
        elif key not in _SKIPPED:
            return None
    if materials > 1 or not groups["f"] or not groups["vt"]:
        return None
    try:
        v = np.array(" ".join(groups["v"]).split(), dtype=np.float64)
        vt = np.array(" ".join(groups["vt"]).split(), dtype=np.float64)
        vn = np.array(" ".join(groups["vn"]).split(), dtype=np.float64)
    except ValueError:
        return None
    nv = len(groups["v"])
    if v.size != 3 * nv or vt.size != 2 * len(groups["vt"]) or len(groups["vt"]) != nv:
        return None
    if groups["vn"] and (vn.size != 3 * nv or len(groups["vn"]) != nv):
        return None
    corners = " ".join(groups["f"]).split()
    if len(corners) != 3 * len(groups["f"]):
        return None  # polygons: trimesh fans them
    width = 3 if groups["vn"] else 2
    text = " ".join(corners)
    if "//" in text or text.count("/") != (width - 1) * len(corners):
        return None
    try:
        idx = np.array(text.replace("/", " ").split(), dtype=np.int64).reshape(-1, width)
    except ValueError:
        return None
    if np.any(idx != idx[:, :1]) or idx.min() < 1 or idx.max() > nv:
        return None
    return (v.reshape(-1, 3), vt.reshape(-1, 2), vn.reshape(-1, 3) if groups["vn"] else None,
            idx[:, 0].reshape(-1, 3) - 1)
