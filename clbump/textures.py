"""Height maps: image files -> float arrays h in [0, 1] (``SCENE.md``, "Scene file").

Grayscale 8- or 16-bit images are read as they are; RGB(A) and palette
images become Rec.709 luminance of their RGB (alpha ignored). Row 0 of the
array is the top of the image, which is v = 1.
"""

from __future__ import annotations

import os

import numpy as np

from .errors import InputError

REC709 = np.array([0.2126, 0.7152, 0.0722])


def image_to_height(img) -> np.ndarray:
    """A Pillow image as heights, (H, W) float64: in [0, 1] for 8- and 16-bit images; a
    32-bit integer image ("I") as value / 65535 and a float one ("F", a TIFF) as its values,
    not clipped (``load_height_map`` refuses values outside [0, 1])."""
    mode = img.mode
    if mode in ("I;16", "I;16B", "I;16L", "I;16N"):
        return np.asarray(img, dtype=np.uint16).astype(np.float64) / 65535.0
    if mode == "I":  # Pillow opens 16-bit grayscale PNGs as 32-bit "I"
        return np.asarray(img, dtype=np.int64).astype(np.float64) / 65535.0
    if mode == "F":
        return np.asarray(img, dtype=np.float64)
    if mode in ("L", "1"):
        return np.asarray(img.convert("L"), dtype=np.float64) / 255.0
    if mode == "LA":
        return np.asarray(img, dtype=np.float64)[..., 0] / 255.0
    rgb = np.asarray(img.convert("RGB"), dtype=np.float64) / 255.0
    return rgb @ REC709


def load_height_map(path: str) -> np.ndarray:
    """Read a height map.

    Parameters
    ----------
    path : str
        Any image Pillow reads (PNG 8/16-bit, JPEG, ...).

    Returns
    -------
    (H, W) float32
        Heights in [0, 1].

    Raises
    ------
    InputError
        Missing, unreadable or empty image.
    """
    from PIL import Image, UnidentifiedImageError

    if not os.path.exists(path):
        raise InputError(path, "no such file (height map)")
    if os.path.isdir(path):
        raise InputError(path, "is a folder, not a height map image")
    if os.path.getsize(path) == 0:
        raise InputError(path, "is an empty file (0 bytes), not a height map image")
    try:
        with Image.open(path) as img:
            img.load()
            mode = img.mode
            h = image_to_height(img)
    except Image.DecompressionBombError as exc:
        raise InputError(path, f"height map is too large to read ({exc})") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, EOFError) as exc:
        what = "is truncated or corrupt" if "truncated" in str(exc) or isinstance(exc, EOFError) else \
            "cannot be read as an image"
        raise InputError(path, f"{what} ({exc})") from None
    if h.ndim != 2 or h.size == 0:
        raise InputError(path, "height map is empty")
    if not np.all(np.isfinite(h)):
        raise InputError(path, "height map holds NaN or Inf")
    if h.min() < 0.0 or h.max() > 1.0:
        # (a float TIFF of heights in metres, or a 32-bit integer one: held to [0, 1], most of
        # such a map had read as 1, a flat picture with no word said)
        raise InputError(path, f"heights run from {h.min():.6g} to {h.max():.6g} ({_read_as(mode)}): "
                               "a height map's values must lie in [0, 1] (scale them, and set bump.scale)")
    return np.ascontiguousarray(h, dtype=np.float32)


def _read_as(mode: str) -> str:
    """How an image of a Pillow mode whose values can leave [0, 1] is read, in words."""
    return {"F": "a 32-bit float image", "I": "a 32-bit integer image, read as value / 65535"}.get(mode, mode)
