"""OBJ text read with numpy, and a fast reader that gives trimesh's mesh of most OBJ files.

:class:`ObjText` splits an OBJ's bytes into lines by kind with numpy: ``load_mesh`` checks
every file's faces with it before trimesh reads them, and names the lines trimesh cannot read.

Importing trimesh costs about 0.6 s, more than a whole warm render of the default scene, and
trimesh takes 5 s or more to read a 120 MB, million-triangle OBJ. :func:`read_simple_obj`
reads the OBJs whose faces have corners of one layout in each material (``v``, ``v/vt`` or
``v/vt/vn``: all 20 shared OBJs, and every one ``shapes.write_obj`` writes) with numpy instead,
a kind of line at a time, into trimesh's parts; anything else gives None and goes to trimesh. ``tests/test_objfast.py`` checks that both readers give the same mesh of every file
they both read.
"""

from __future__ import annotations

import io
import re
import warnings

import numpy as np

from .errors import InputError

# Control characters that never occur in a text OBJ (tab, newlines, form feed and DOS's EOF do).
_BINARY_BYTES = bytes(c for c in range(32) if c not in (9, 10, 11, 12, 13, 26))
_NOT_BINARY = bytes(c for c in range(256) if c not in _BINARY_BYTES)


def read_integers(text: bytes) -> np.ndarray | None:
    """Every blank-separated integer of ``text`` (int64), or None where one is not an integer
    (NumPy >= 2.3 raises there, older NumPy warns and stops: the count then falls short)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return np.fromstring(text, dtype=np.int64, sep=" ")
    except ValueError:
        return None


def corner_fields(numbers: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """(corners, 3) int64 of (v, vt, vn) per face corner, 0 where absent, from the corners'
    numbers one after another and each corner's count of them (1 to 3)."""
    fields = np.zeros((len(widths), 3), dtype=np.int64)
    if len(widths) and np.all(widths == widths[0]):  # (every corner alike: the usual file, a third of the time)
        fields[:, :widths[0]] = numbers.reshape(len(widths), widths[0])
    else:
        first = np.cumsum(widths) - widths
        for j in range(3):
            has = widths > j
            fields[has, j] = numbers[first[has] + j]
    return fields


def corner_fields_slow(tokens: list[bytes]) -> np.ndarray:
    """(n, 3) int64 of (v, vt, vn) per face corner, 0 where absent; -2**62 where unreadable."""
    out = np.zeros((len(tokens), 3), dtype=np.int64)
    for i, tok in enumerate(tokens):
        parts = tok.split(b"/")
        if len(parts) > 3:
            out[i] = -(2**62)
            continue
        for j, part in enumerate(parts):
            if part == b"" and j > 0:
                continue
            try:
                out[i, j] = int(part)
            except ValueError:
                out[i, j] = -(2**62)
    return out


class ObjText:
    """An OBJ file's bytes, split into lines by kind with numpy (no per-line Python work
    but slicing out the lines of one kind)."""

    def __init__(self, path: str, data: bytes, rewritten: bool = False):
        self.path, self.data = path, data
        self.rewritten = rewritten  # data is not the file's bytes (_plain_obj_bytes): trimesh reads data
        a = np.frombuffer(data, dtype=np.uint8)
        n = len(a)
        newlines = np.flatnonzero(a == 10)
        starts = np.concatenate([[0], newlines + 1])
        self.starts = starts[starts < n]
        self.ends = np.concatenate([newlines, [n]])[: len(self.starts)]
        # the first three bytes of every line (_plain_obj_bytes has taken blanks before them,
        # and made every blank a space)
        padded = np.concatenate([a, np.zeros(3, dtype=np.uint8)])
        c0, c1, c2 = padded[self.starts], padded[self.starts + 1], padded[self.starts + 2]
        self.kinds = {"v": (c0 == 118) & (c1 == 32), "vt": (c0 == 118) & (c1 == 116) & (c2 == 32),
                      "vn": (c0 == 118) & (c1 == 110) & (c2 == 32), "f": (c0 == 102) & (c1 == 32)}
        self.counts = {k: int(m.sum()) for k, m in self.kinds.items()}
        other = ~(self.kinds["v"] | self.kinds["vt"] | self.kinds["vn"] | self.kinds["f"])
        # (offset, line without its newline) of every line of no kind above: comments, o, g,
        # usemtl, mtllib, ... (the fast reader and the MTL scan both read them)
        self.other_lines = list(zip(self.starts[other].tolist(), self.lines(other)))

    def lines(self, mask: np.ndarray) -> list[bytes]:
        """The lines that ``mask`` (one bool per line) picks, each without its newline."""
        return [self.data[s:e] for s, e in zip(self.starts[mask].tolist(), self.ends[mask].tolist())]

    def block(self, kind: str) -> bytes:
        """Every line of this kind, each ending in a newline, in file order. Sliced a run of
        consecutive lines at a time (files write each kind's lines together): a few slices,
        where :meth:`body` makes one per line."""
        mask = np.concatenate([[False], self.kinds[kind], [False]])
        edges = np.flatnonzero(mask[1:] != mask[:-1])  # run i: lines edges[2i] .. edges[2i+1]-1
        text = b"".join([self.data[s:e + 1] for s, e in
                         zip(self.starts[edges[::2]].tolist(), self.ends[edges[1::2] - 1].tolist())])
        return text if text.endswith(b"\n") else text + b"\n"  # (the file's last line)

    def line_number(self, offset: int) -> int:
        return self.data.count(b"\n", 0, offset) + 1

    def body(self, kind: str):
        """The text after the keyword of every line of this kind, comments cut, one per
        line, and the lines' byte offsets."""
        skip = len(kind) + 1
        at = self.starts[self.kinds[kind]]
        lines = [self.data[s + skip:e] for s, e in zip(at.tolist(), self.ends[self.kinds[kind]].tolist())]
        text = b"\n".join(lines) + b"\n"
        if b"#" in text:
            text = b"\n".join(line.split(b"#", 1)[0] for line in lines) + b"\n"
        return text, at

    @staticmethod
    def tokens(text: bytes):
        """Start offset of every blank-separated token, and the number of tokens per line."""
        b = np.frombuffer(text, dtype=np.uint8)
        sep = b <= 32
        first = ~sep
        first[1:] &= sep[:-1]
        pos = np.flatnonzero(first)
        line = np.searchsorted(np.flatnonzero(b == 10), pos)
        return pos, np.bincount(line, minlength=text.count(b"\n"))

    def check_numbers(self, kind: str, need: int, what: str) -> None:
        """Every line of this kind has at least ``need`` numbers, or InputError names it."""
        if not self.counts[kind]:
            return
        text, at = self.body(kind)
        _, per_line = self.tokens(text)
        short = np.flatnonzero(per_line < need)
        if short.size:
            raise InputError(self.path, f"line {self.line_number(int(at[short[0]]))}: '{kind}' needs {need} "
                                        f"numbers ({what}), got {int(per_line[short[0]])}")


    def diagnose(self) -> None:
        """After trimesh failed: name the first line whose numbers do not read (slow; the
        error path only). Returns quietly if none is found."""
        for kind in ("v", "vt", "vn"):
            if not self.counts[kind]:
                continue
            text, at = self.body(kind)
            for k, line in enumerate(text.split(b"\n")[:-1]):
                for tok in line.split():
                    try:
                        float(tok)
                    except ValueError:
                        raise InputError(self.path, f"line {self.line_number(int(at[k]))}: '{kind}' value "
                                                    f"{tok.decode(errors='replace')!r} is not a number") from None
        if self.counts["f"]:
            at = self.starts[self.kinds["f"]]
            raw = [self.data[s + 2:e] for s, e in zip(at.tolist(), self.ends[self.kinds["f"]].tolist())]
            for k, line in enumerate(raw):  # comments left in: trimesh does not read them there
                for tok in line.split():
                    if corner_fields_slow([tok]).min() == -(2**62):
                        raise InputError(self.path, f"line {self.line_number(int(at[k]))}: face corner "
                                                    f"{tok.decode(errors='replace')!r} is not a valid index")


_UTF8_BOM = b"\xef\xbb\xbf"
_TABS_AS_SPACES = bytes.maketrans(b"\t\v\f", b"   ")
_INDENT = re.compile(rb"^ +", re.MULTILINE)


def _plain_obj_bytes(data: bytes) -> bytes:
    """OBJ text in the form trimesh reads: no UTF-8 byte-order mark (some Windows tools write
    one), tabs, vertical tabs and form feeds as spaces, and no blanks before a line's keyword.
    The format separates fields by any whitespace, but trimesh 5 splits them on spaces alone: a
    tab-separated file gave no triangles, one starting with a mark lost its first line, and it
    reads no indented line (an indented 'v' made later faces' indices fail)."""
    if data.startswith(_UTF8_BOM):
        data = data[len(_UTF8_BOM):]
    if any(c in data for c in b"\t\v\f"):
        data = data.translate(_TABS_AS_SPACES)
    if data.startswith(b" ") or b"\n " in data:
        data = _INDENT.sub(b"", data)
    return data


def read_obj_text(path: str) -> ObjText | None:
    """The file as an :class:`ObjText` (in ``_plain_obj_bytes``' form), or InputError if it
    holds binary data; None if unreadable."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    binary = data.translate(None, _NOT_BINARY)
    if binary:
        raise InputError(path, f"is not a mesh: binary data (byte 0x{binary[0]:02x} at offset "
                               f"{data.find(binary[:1])}) in what should be a text OBJ file")
    plain = _plain_obj_bytes(data)
    return ObjText(path, plain, rewritten=plain is not data)


# the other lines a plain OBJ may hold: what trimesh reads of them is not geometry
_SKIPPED = (b"o", b"g", b"s", b"mtllib", b"usemtl")
_KEYWORD_AND_SLASHES_AS_SPACES = bytes.maketrans(b"f/", b"  ")
_BLANKS, _TRAILING_BLANKS = re.compile(rb" +"), re.compile(rb" \n")


def _without_keyword(text: bytes, keyword: bytes) -> bytes:
    """``text``'s lines (:meth:`ObjText.block`), their keyword blanked where it starts a line
    (there it is followed by a space, as :class:`ObjText` classifies them)."""
    return (b"\n" + text).replace(b"\n" + keyword + b" ", b"\n" + b" " * (len(keyword) + 1))[1:]


def _numbers(text: bytes, rows: int, columns: int, dtype, wider: tuple = ()) -> np.ndarray | None:
    """``text``'s numbers as a (rows, columns) array, or None unless it is exactly that (or
    has, on every line, one of the counts in ``wider``, whose first ``columns`` it returns):
    ``np.loadtxt`` refuses a line whose count differs from the first's, and anything not a
    number (with ``comments=None``, a '#' too)."""
    try:
        a = np.loadtxt(io.BytesIO(text), dtype=dtype, comments=None, ndmin=2)
    except ValueError:
        return None
    return a[:, :columns] if a.shape[0] == rows and a.shape[1] in (columns, *wider) else None


def _face_corners(text: bytes, lines: int):
    """The corners of face lines: their indices, an int64 (corners, 3) array of (v, vt, vn)
    with 0 where a corner has none, each corner's count of them (1: ``v``, 2: ``v/vt``, 3:
    ``v/vt/vn``), and each line's corner count; or None unless every line is exactly ``f``
    and 3 or more such corners, one blank apart.

    ``text``: the lines (:meth:`ObjText.block`), blanks single, none at a line's end. Checked
    with numpy on the bytes that are not numbers (digits and a leading minus): only ``f``,
    blank, ``/`` and newline, and a number after every blank and slash, so each corner is its
    count of numbers, which ``np.fromstring`` reads.
    """
    b = np.frombuffer(text, dtype=np.uint8)
    at = np.flatnonzero(((b < 48) | (b > 57)) & (b != 45))  # f, blank, slash, newline: nothing else
    marks = b[at]
    blank, slash, newline = marks == 32, marks == 47, marks == 10
    keyword = np.flatnonzero(marks == 102)  # each line starts with one: so 'f' is nowhere else
    if len(keyword) != lines or np.count_nonzero(blank | slash | newline) + lines != len(marks) \
            or not np.all(blank[keyword + 1]):
        return None
    if np.any(np.diff(at)[(blank | slash)[:-1]] < 2):
        return None  # an empty number ('1//2' among them)
    minus = np.flatnonzero(b == 45)
    if minus.size and not (np.all((b[minus - 1] == 32) | (b[minus - 1] == 47))
                           and np.all((b[minus + 1] >= 48) & (b[minus + 1] <= 57))):
        return None
    # a corner ends at a blank or newline, save the blank after 'f'
    ends = np.flatnonzero(blank | newline)
    ends = ends[marks[ends - 1] != 102]
    widths = np.diff(np.concatenate([[0], np.cumsum(slash)[ends]])) + 1  # numbers: its slashes + 1
    sizes = np.diff(np.concatenate([[-1], np.flatnonzero(newline[ends])]))
    numbers = read_integers(text.translate(_KEYWORD_AND_SLASHES_AS_SPACES))
    if numbers is None or widths.max() > 3 or sizes.min() < 3 or numbers.size != widths.sum():
        return None
    return corner_fields(numbers, widths), widths, sizes


def _fans(sizes: np.ndarray) -> np.ndarray:
    """(triangles, 3) indices into the corner list, for faces of these corner counts, as
    trimesh splits them (SCENE.md's fan from each face's first corner): all triangles as they
    are; all quads into every (0, 1, 2), then every (2, 3, 0); other faces face by face, a
    quad into (0, 1, 2), (2, 3, 0), a larger one into (0, i + 1, i + 2)."""
    first = np.cumsum(sizes) - sizes
    if np.all(sizes == 3):
        return first[:, None] + np.arange(3)
    if np.all(sizes == 4):
        return np.concatenate([first[:, None] + [0, 1, 2], first[:, None] + [2, 3, 0]])
    count = sizes - 2
    face = np.repeat(np.arange(len(sizes)), count)
    j = np.arange(len(face)) - np.repeat(np.cumsum(count) - count, count)  # the triangle's place in its fan
    local = np.stack([np.zeros_like(j), j + 1, j + 2], axis=1)
    local[(sizes[face] == 4) & (j == 1)] = [2, 3, 0]
    return first[face][:, None] + local


def _part(v, vt, vn, corners: np.ndarray, sizes: np.ndarray) -> tuple:
    """One part's (positions, uvs or None, normals or None, faces) from its faces' corners
    (indices into v, and vt and vn where it has them: 0-based, one row per corner, 1 to 3
    columns) and corner counts, as trimesh makes it: a vertex per distinct (v, vt, vn), only
    the vertices that faces use."""
    triangles = _fans(sizes)
    width = corners.shape[1]
    if np.all(corners == corners[:, :1]):  # one index for all: v[i] (vt[i], vn[i]) is vertex i
        used = np.zeros(len(v), dtype=bool)
        used[corners[:, 0]] = True
        keep = np.flatnonzero(used)  # as trimesh: only the vertices that faces use, in file order
        faces = (np.cumsum(used) - 1)[corners[:, 0]]
        picks = [keep] * width
    else:  # a vertex per distinct (v, vt, vn)
        counts = [len(v), len(vt), 0 if vn is None else len(vn)][:width]
        if np.prod(np.array(counts, dtype=float)) < 2.0**62:  # one int64 key per corner, ordered as (v, vt, vn)
            key = corners[:, 0]
            for j in range(1, width):
                key = key * counts[j] + corners[:, j]
            _, first, faces = np.unique(key, return_index=True, return_inverse=True)
        else:
            _, first, faces = np.unique(corners, axis=0, return_index=True, return_inverse=True)
        picks = list(corners[first].T)
    return (v[picks[0]], vt[picks[1]] if width > 1 else None, vn[picks[2]] if width > 2 else None,
            faces.reshape(-1)[triangles].astype(np.int64))


def _parts_of_faces(obj: ObjText, named: list) -> list:
    """The face lines of each part, as trimesh parts an OBJ: a part per material name
    (``named``: the (offset, name) of each ``usemtl`` line that starts one), the faces before
    any forming one too, the parts in the reverse order of their first faces. A list of index
    arrays into the face lines, one per part, in trimesh's order."""
    if not named:
        return [np.arange(obj.counts["f"])]
    ids = {None: 0}  # None: the faces before any material
    name_id = np.array([0] + [ids.setdefault(name, len(ids)) for _, name in named])
    which = np.searchsorted(np.array([at for at, _ in named]), obj.starts[obj.kinds["f"]])  # (0: before the first)
    key = name_id[which]
    faces_of = np.split(np.argsort(key, kind="stable"), np.cumsum(np.bincount(key))[:-1])  # by id, in file order
    part, first = np.unique(key, return_index=True)
    return [faces_of[part[i]] for i in np.argsort(first)[::-1]]


def read_simple_obj(obj: ObjText) -> list | None:
    """Read a plain OBJ into trimesh's parts, or return None when it is not one.

    Plain: faces of 3 or more corners, in each material every corner ``v``, every one
    ``v/vt`` or every one ``v/vt/vn`` (1-based, or negative counting back from the end of the
    file, as trimesh counts them; a material whose corners mix them loses its UVs in trimesh), and
    no elements but ``v``, ``vt``, ``vn``, ``f``, ``usemtl`` and the lines trimesh takes no
    geometry from (``o``, ``g``, ``s``, ``mtllib``, comments). Anything else, including every
    malformed line, gives None: trimesh reads the file, and ``load_mesh``'s checks name what
    is wrong. Each material's faces make a part, as trimesh makes them, in its order
    (:func:`_parts_of_faces`), and faces are split into trimesh's triangles, in its order
    (:func:`_fans`).

    Where a corner's indices differ (a vertex on a UV seam), each distinct (v, vt, vn) is one
    vertex, as trimesh makes them. Vertices come in the order of their (v, vt, vn) indices,
    where trimesh orders them by v alone, leaving ties in no fixed order: the same mesh, its
    vertices perhaps listed otherwise (``pipeline.upload_mesh`` reorders them by first use,
    so no image changes). Where all three indices agree, the arrays are trimesh's exactly.
    One more difference: a corner that names an element by a negative index and another that
    names it by its positive one share a vertex here; trimesh makes two of it.

    Parameters
    ----------
    obj : ObjText
        The file's text (:func:`read_obj_text`).

    Returns
    -------
    list of (positions (V, 3) float64, uvs (V, 2) float64, normals (V, 3) float64 or None,
    faces (F, 3) int64), one per part, or None
    """
    n = obj.counts
    if not n["f"]:
        return None
    named = []  # (offset, name) of each usemtl line that starts a part
    for at, line in obj.other_lines:
        if line.startswith(b"usemtl "):  # (as trimesh reads them: "usemtl" alone starts no part)
            named.append((at, line[7:].strip()))
        elif b"usemtl " in line:
            return None  # trimesh starts a part at 'usemtl ' anywhere, a comment's included
        elif line.strip() and not line.startswith(b"#") and line.split(None, 1)[0] not in _SKIPPED:
            return None  # an element trimesh reads (l, p, vp, ...)
    faces = obj.block("f")
    if b"\r" in faces:
        faces = faces.replace(b"\r\n", b"\n")
    if b"  " in faces or b" \n" in faces:  # corners apart by several blanks, or blanks at the end
        faces = _TRAILING_BLANKS.sub(b"\n", _BLANKS.sub(b" ", faces))
    parsed = _face_corners(faces, n["f"])
    if parsed is None:
        return None
    fields, widths, sizes = parsed
    counts = np.array([n["v"], n["vt"], n["vn"]])
    corners = np.where(fields > 0, fields - 1, fields + counts)  # 0 and too far back: out of range
    for j in range(3):  # each field where corners have it (absent ones are 0: counts[j] here)
        has = widths > j
        col = corners[:, j] if has.all() else corners[has, j]
        if col.size and (col.min() < 0 or col.max() >= counts[j]):
            return None
    v = _numbers(_without_keyword(obj.block("v"), b"v"), n["v"], 3, np.float64, wider=(6,))  # x y z (r g b)
    # (vt and vn lines that no corner names are read too: trimesh refuses a file where one does not read)
    vt = (_numbers(_without_keyword(obj.block("vt"), b"vt"), n["vt"], 2, np.float64, wider=(3,))  # u v (w)
          if n["vt"] and v is not None else None)
    vn = (_numbers(_without_keyword(obj.block("vn"), b"vn"), n["vn"], 3, np.float64)
          if n["vn"] and v is not None else None)
    if v is None or (n["vt"] and vt is None) or (n["vn"] and vn is None):
        return None
    first_corner = np.cumsum(sizes) - sizes
    parts = []
    for lines in _parts_of_faces(obj, named):
        at = np.repeat(first_corner[lines], sizes[lines])  # the part's corners, face by face
        at += np.arange(len(at)) - np.repeat(np.cumsum(sizes[lines]) - sizes[lines], sizes[lines])
        width = int(widths[at[0]])
        if np.any(widths[at] != width):
            return None  # corners of several kinds in one part: trimesh keeps none of their vt
        parts.append(_part(v, vt, vn, corners[at, :width], sizes[lines]))
    return parts
