"""Image files: the PNG and NPY outputs of ``SCENE.md`` ("Image"), and reading images back.

- A PNG is 8-bit grey, ``round(255 * clip(value, 0, 1))``, linear (no gamma).
- A float image is a ``.npy`` float32 array of shape (height, width).

Writing is atomic: the bytes go to a temporary file in the destination's
folder, which then replaces the destination with :func:`os.replace`. A
failure (a bad image, a full disk, a missing folder) therefore never leaves
a half-written file, and never clobbers an existing one.
"""

from __future__ import annotations

import io
import os
import secrets
import stat

import numpy as np

from .errors import InputError

__all__ = ["save_png", "save_npy", "load_image", "png_bytes", "npy_bytes", "write_atomically",
           "check_writable"]


# ---------------------------------------------------------------- encoding

def _checked_image(path: str, image) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 2 or a.size == 0:
        raise InputError(path, f"image to write must be a non-empty 2-D (height, width) array, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)
            or a.dtype == np.bool_):
        raise InputError(path, f"image to write must hold numbers, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise InputError(path, "image to write holds NaN or Inf")
    return a


def png_bytes(image, path: str = "<image>") -> bytes:
    """Encode an image as an 8-bit grey PNG, in memory.

    Parameters
    ----------
    image : (H, W) array_like
        Values; 0 is black, 1 is white.
    path : str
        Name used in error messages.

    Returns
    -------
    bytes
        The PNG file. Pixel values are ``round(255 * clip(v, 0, 1))``
        computed in float64 (``numpy.rint``: ties to even; the only exact
        tie a float32 value can produce in [0, 1] is v = 0.5 -> 128, the
        same as rounding half up).

    Raises
    ------
    InputError
        The image is not 2-D, is empty, or holds NaN or Inf.
    """
    from PIL import Image

    a = _checked_image(path, image)
    q = np.rint(255.0 * np.clip(a, 0.0, 1.0)).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(q, mode="L").save(buf, format="PNG")
    return buf.getvalue()


def npy_bytes(image, path: str = "<image>") -> bytes:
    """Encode an image as a float32 (H, W) ``.npy`` file, in memory.

    Parameters
    ----------
    image : (H, W) array_like
    path : str
        Name used in error messages.

    Returns
    -------
    bytes

    Raises
    ------
    InputError
        The image is not 2-D, is empty, or holds NaN or Inf.
    """
    a = _checked_image(path, image)
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a, dtype=np.float32), allow_pickle=False)
    return buf.getvalue()


# ---------------------------------------------------------------- atomic writing

def check_writable(path: str) -> None:
    """Check, before any work is done, that a file could be written at ``path``.

    Parameters
    ----------
    path : str

    Raises
    ------
    InputError
        The path is a folder, or its folder does not exist or is not a folder.
    """
    path = os.fspath(path)
    if not path:
        raise InputError(path, "empty output path")
    if os.path.isdir(path):
        raise InputError(path, "is a folder; give a file name to write")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise InputError(path, f"cannot be written: folder {folder} does not exist")


def _temp_beside(path: str) -> tuple[str, int]:
    folder = os.path.dirname(os.path.abspath(path))
    base = os.path.basename(path)
    for _ in range(100):
        tmp = os.path.join(folder, f".{base}.{secrets.token_hex(6)}.tmp")
        try:
            # 0o666 minus the umask: the permissions a plain open() would give.
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        except FileExistsError:
            continue
        return tmp, fd
    raise FileExistsError(f"no free temporary name in {folder}")


def write_atomically(files) -> None:
    """Write several files, all or none, each atomically.

    Every file's bytes are first written (and flushed to disk) under a
    temporary name in its destination folder; only when all of them are
    written are they moved into place with :func:`os.replace`. If anything
    fails before that, the temporary files are removed and no destination is
    touched. An existing destination keeps its permission bits.

    Parameters
    ----------
    files : iterable of (str, bytes)
        Destination path and content.

    Raises
    ------
    InputError
        A destination cannot be written (its folder is missing, it is a
        folder, no permission, disk full, ...).
    """
    files = [(os.fspath(p), bytes(b)) for p, b in files]
    for path, _ in files:
        check_writable(path)
    temps: list[tuple[str, str]] = []
    try:
        for path, data in files:
            try:
                tmp, fd = _temp_beside(path)
            except OSError as exc:
                raise InputError(path, f"cannot be written ({exc.strerror or exc})") from None
            temps.append((tmp, path))
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
                try:
                    os.chmod(tmp, stat.S_IMODE(os.stat(path).st_mode))
                except OSError:
                    pass  # no existing file (or no say over its mode): keep the umask default
            except OSError as exc:
                raise InputError(path, f"cannot be written ({exc.strerror or exc})") from None
        for tmp, path in temps:
            try:
                os.replace(tmp, path)
            except OSError as exc:
                raise InputError(path, f"cannot be written ({exc.strerror or exc})") from None
        temps = []
    finally:
        for tmp, _ in temps:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def save_png(path, image) -> None:
    """Write an image as an 8-bit grey PNG, atomically (``SCENE.md``, "Image").

    Parameters
    ----------
    path : str or os.PathLike
        Destination; replaced only once the whole file is written.
    image : (H, W) array_like
        Values; the PNG holds ``round(255 * clip(v, 0, 1))``, linear.

    Raises
    ------
    InputError
        Bad image (not 2-D, empty, NaN or Inf) or the file cannot be written.
    """
    path = os.fspath(path)
    write_atomically([(path, png_bytes(image, path))])


def save_npy(path, image) -> None:
    """Write an image as a float32 (H, W) ``.npy`` file, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Destination, written as given (no ``.npy`` is appended).
    image : (H, W) array_like
        Values, stored unquantized as float32.

    Raises
    ------
    InputError
        Bad image (not 2-D, empty, NaN or Inf) or the file cannot be written.
    """
    path = os.fspath(path)
    write_atomically([(path, npy_bytes(image, path))])


# ---------------------------------------------------------------- reading

def _load_npy(path: str) -> np.ndarray:
    try:
        a = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(path, f"cannot be read as a .npy array ({exc})") from None
    if not isinstance(a, np.ndarray):
        raise InputError(path, "holds several arrays (.npz); expected one 2-D image")
    if a.ndim != 2 or a.size == 0:
        raise InputError(path, f"must hold a non-empty 2-D (height, width) array, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise InputError(path, f"must hold a real float array, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise InputError(path, "holds NaN or Inf")
    return a


def _load_picture(path: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    from .textures import image_to_height

    try:
        with Image.open(path) as img:
            img.load()
            a = image_to_height(img)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise InputError(path, f"cannot be read as an image ({exc})") from None
    if a.ndim != 2 or a.size == 0:
        raise InputError(path, "image is empty")
    if not np.all(np.isfinite(a)):  # (a float TIFF)
        raise InputError(path, "holds NaN or Inf")
    return np.ascontiguousarray(a, dtype=np.float64)


def load_image(path) -> np.ndarray:
    """Read a grey image: a PNG (or other image Pillow reads) or a ``.npy`` float image.

    Parameters
    ----------
    path : str or os.PathLike
        ``*.npy`` (by name, case-insensitive) is read with :func:`numpy.load`;
        anything else with Pillow.

    Returns
    -------
    (H, W) float64
        PNG: 8-bit values / 255, 16-bit / 65535, RGB(A) as Rec.709 luminance
        (as height maps are read, :func:`clbump.textures.image_to_height`),
        so in [0, 1]; a float TIFF as its values. NPY: the stored values,
        unchanged (a contract float image is in [0, 1]; nothing is clipped,
        so a comparison sees any value outside it).

    Raises
    ------
    InputError
        Missing or unreadable file; a NPY that is not a non-empty 2-D real
        array or holds NaN or Inf.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(path, "no such file")
    if os.path.isdir(path):
        raise InputError(path, "is a folder, not an image file")
    if path.lower().endswith(".npy"):
        return _load_npy(path)
    return _load_picture(path)
