"""Procedural height maps and PNG writers.

A height map is a float64 array ``h`` of shape (H, W) with values in [0, 1].
Row 0 is the top of the image (v = 1), column 0 its left edge (u = 0), as in
``SCENE.md`` ("Texture coordinates"): texel (row r, column c) has its centre
at ``u = (c + 0.5) / W``, ``v = 1 - (r + 0.5) / H``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["bricks", "dimples", "ramp", "write_png16", "write_png8"]


def _check_size(width: int, height: int) -> tuple[int, int]:
    for name, value in (("width", width), ("height", height)):
        if int(value) != value or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(width), int(height)


def bricks(width: int = 512, height: int = 512, rows: int = 8, columns: int = 4,
           mortar: float = 0.06, bevel: float = 0.25) -> np.ndarray:
    """Running-bond brick wall.

    The image holds ``rows`` courses of ``columns`` bricks; every other course
    (counting from the bottom) is offset by half a brick. Mortar joints are
    centred on the brick-cell boundaries, ``mortar * brick_height`` texels wide
    (the same width horizontally and vertically). Height is 0 in the mortar
    and rises linearly, over ``bevel * brick_height`` texels, to 1 on the
    brick face: ``h = clip((d - mortar_width / 2) / bevel_width, 0, 1)`` where
    d is the texel centre's distance (in texels, the smaller of the two
    axes) to the nearest cell boundary.

    The pattern tiles with wrap = "repeat" across the left/right edges always,
    and across the top/bottom edges when ``rows`` is even.

    Parameters
    ----------
    width, height : int
        Image size in texels.
    rows, columns : int
        Brick courses (vertically) and bricks per course, >= 1.
    mortar : float
        Joint width as a fraction of the brick height, >= 0.
    bevel : float
        Ramp width as a fraction of the brick height, > 0.

    Returns
    -------
    (height, width) float64
        Values in [0, 1].
    """
    width, height = _check_size(width, height)
    if int(rows) != rows or rows < 1 or int(columns) != columns or columns < 1:
        raise ValueError(f"rows and columns must be integers >= 1, got {rows!r}, {columns!r}")
    if not (np.isfinite(mortar) and mortar >= 0):
        raise ValueError(f"mortar must be >= 0, got {mortar!r}")
    if not (np.isfinite(bevel) and bevel > 0):
        raise ValueError(f"bevel must be > 0, got {bevel!r}")
    bh = height / rows       # brick cell height, texels
    bw = width / columns     # brick cell width, texels
    half_mortar = 0.5 * mortar * bh
    ramp = bevel * bh

    # Texel centres, y measured upward from the bottom edge (v * H).
    x = np.arange(width, dtype=np.float64) + 0.5
    y = height - (np.arange(height, dtype=np.float64) + 0.5)
    course = np.floor(y / bh)
    py = y - course * bh                                  # (H,)
    dy = np.minimum(py, bh - py)
    shift = np.where(course % 2 == 1, 0.5 * bw, 0.0)      # (H,)
    xs = (x[None, :] + shift[:, None]) % width            # (H, W)
    px = xs - np.floor(xs / bw) * bw
    dx = np.minimum(px, bw - px)
    d = np.minimum(dx, dy[:, None])
    return np.clip((d - half_mortar) / ramp, 0.0, 1.0)


def dimples(width: int = 512, height: int = 512, count: int = 8, depth: float = 0.5) -> np.ndarray:
    """Smooth periodic bumps: ``0.5 + depth/2 * cos(2 pi count x/W) cos(2 pi count y/H)``.

    x, y are texel centres (``c + 0.5``, ``r + 0.5``). The pattern is
    C-infinity and tiles exactly with wrap = "repeat" (``count`` whole periods
    across each axis).

    Parameters
    ----------
    width, height : int
        Image size in texels.
    count : int
        Periods across the image along each axis, >= 1.
    depth : float
        Peak-to-peak amplitude, in [0, 1].

    Returns
    -------
    (height, width) float64
        Values in ``[0.5 - depth/2, 0.5 + depth/2]``.
    """
    width, height = _check_size(width, height)
    if int(count) != count or count < 1:
        raise ValueError(f"count must be an integer >= 1, got {count!r}")
    if not (0.0 <= depth <= 1.0):
        raise ValueError(f"depth must be in [0, 1], got {depth!r}")
    x = (np.arange(width, dtype=np.float64) + 0.5) / width
    y = (np.arange(height, dtype=np.float64) + 0.5) / height
    cx = np.cos(2.0 * np.pi * count * x)
    cy = np.cos(2.0 * np.pi * count * y)
    return np.clip(0.5 + 0.5 * depth * cy[:, None] * cx[None, :], 0.0, 1.0)


def ramp(width: int = 64, height: int = 64, axis: str = "u") -> np.ndarray:
    """Height equal to u (or v) at every texel centre.

    ``axis="u"``: ``h[:, c] = (c + 0.5) / W``; ``axis="v"``:
    ``h[r, :] = 1 - (r + 0.5) / H`` (row 0 is the top, v = 1). The bilinear
    height with texel centres at ``x = u W - 0.5`` is then exactly ``u``
    (resp. ``v``) between the first and last texel centres, so
    ``dh/du = 1`` (resp. ``dh/dv = 1``) there.

    Parameters
    ----------
    width, height : int
        Image size in texels.
    axis : {"u", "v"}

    Returns
    -------
    (height, width) float64
        Values in (0, 1).
    """
    width, height = _check_size(width, height)
    if axis == "u":
        row = (np.arange(width, dtype=np.float64) + 0.5) / width
        return np.broadcast_to(row[None, :], (height, width)).copy()
    if axis == "v":
        col = 1.0 - (np.arange(height, dtype=np.float64) + 0.5) / height
        return np.broadcast_to(col[:, None], (height, width)).copy()
    raise ValueError(f"axis must be 'u' or 'v', got {axis!r}")


def _as_height(h: np.ndarray) -> np.ndarray:
    h = np.asarray(h, dtype=np.float64)
    if h.ndim != 2 or h.size == 0:
        raise ValueError(f"height map must be a non-empty 2-D array, got shape {h.shape}")
    if not np.all(np.isfinite(h)):
        raise ValueError("height map contains NaN or Inf")
    return np.clip(h, 0.0, 1.0)


def write_png16(path: str, h: np.ndarray) -> None:
    """Write a height map as a 16-bit grayscale PNG, ``round(65535 * h)``.

    Values are clipped to [0, 1] first. The file is read back with Pillow and
    compared: a mismatch raises (it would mean Pillow changed how it stores
    16-bit images).

    Parameters
    ----------
    path : str
    h : (H, W) array_like of float
    """
    from PIL import Image

    q = np.round(_as_height(h) * 65535.0).astype(np.uint16)
    img = Image.fromarray(q)  # uint16 -> mode "I;16"
    if img.mode not in ("I;16", "I"):
        img = Image.frombytes("I;16", (q.shape[1], q.shape[0]), q.astype("<u2").tobytes())
    img.save(path, format="PNG")
    with Image.open(path) as back:
        got = np.asarray(back).astype(np.int64)
    if got.shape != q.shape or not np.array_equal(got, q.astype(np.int64)):
        raise RuntimeError(f"{path}: 16-bit PNG did not read back exactly (mode {back.mode})")


def write_png8(path: str, h: np.ndarray) -> None:
    """Write a height map as an 8-bit grayscale PNG, ``round(255 * h)``.

    Parameters
    ----------
    path : str
    h : (H, W) array_like of float
        Clipped to [0, 1].
    """
    from PIL import Image

    q = np.round(_as_height(h) * 255.0).astype(np.uint8)
    Image.fromarray(q).save(path, format="PNG")
