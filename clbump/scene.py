"""Scene files (TOML), as fixed by ``SCENE.md``: parsed, checked, defaulted.

Every key of the contract has the default shown there; unknown keys, wrong
types and out-of-range values raise :class:`~clbump.errors.InputError` naming
the file and the key. Paths are resolved relative to the scene file.
"""

from __future__ import annotations

import math
import numbers
import os
import tomllib
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import InputError
from .geometry import FLOAT32_MAX, norm3

METHODS = ("blinn", "emboss", "normalmap")
MAX_SIDE = 16384  # pixels; larger images are refused (memory, and int32 pixel indices)
# The shortest emboss shift, in texels. Shorter, float32 rounds away what the shifted lookup
# should see: against the float64 recipe (reference.render_emboss), clbump's emboss on the
# cylinder at 96 x 96 was 0.0018 off at 0.01 texels, 0.0097 at 0.001, 0.14 at 1e-4 and 0.70
# at 1e-5, and black at 1e-40 (eps itself 0 in float32).
MIN_SHIFT = 1e-3
SHIFT_RULE = f"must be at least {MIN_SHIFT:g} texels (float32 cannot resolve a shorter one)"  # (every check's words)


@dataclass(frozen=True)
class Camera:
    eye: tuple[float, float, float] = (0.0, 0.0, 4.0)
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_y: float = 40.0
    width: int = 512
    height: int = 512


@dataclass(frozen=True)
class Light:
    type: str = "directional"
    to_light: tuple[float, float, float] = (1.0, 1.0, 1.0)
    position: tuple[float, float, float] = (0.0, 0.0, 10.0)
    intensity: float = 1.0


@dataclass(frozen=True)
class Bump:
    path: str
    scale: float = 0.02
    wrap: str = "repeat"


@dataclass(frozen=True)
class Scene:
    """A parsed scene: what to draw and how (``SCENE.md``).

    ``mesh_path`` and ``bump.path`` are absolute. ``bump`` is None for an
    unbumped surface. ``normalize`` and ``literal_shift`` are clbump's
    extensions for emboss (see the README); ``transform`` is a (4, 4) tuple.
    """

    mesh_path: str
    transform: tuple | None = None
    bump: Bump | None = None
    camera: Camera = field(default_factory=Camera)
    light: Light = field(default_factory=Light)
    albedo: float = 0.8
    ambient: float = 0.0
    method: str = "emboss"
    shift: float = 1.0
    background: float = 0.0
    samples: int = 1
    normalize: bool = False
    source: str = "<scene>"

    def with_(self, **changes) -> "Scene":
        """A copy with some fields changed (camera/light fields by name too)."""
        cam = {k: changes.pop(k) for k in list(changes) if k in Camera.__dataclass_fields__}
        lig = {k: changes.pop(k) for k in list(changes) if k in Light.__dataclass_fields__}
        s = replace(self, **changes)
        if cam:
            s = replace(s, camera=replace(s.camera, **cam))
        if lig:
            s = replace(s, light=replace(s.light, **lig))
        return s


# (table, key) -> (kind, default). Kinds: "str", "float", "int", "vec3", "mat4", "bool".
_SCHEMA = {
    "mesh": {"path": ("str", None), "transform": ("mat4", [])},
    "bump": {"path": ("str", None), "scale": ("float", 0.02), "wrap": ("str", "repeat")},
    "camera": {"eye": ("vec3", [0.0, 0.0, 4.0]), "target": ("vec3", [0.0, 0.0, 0.0]),
               "up": ("vec3", [0.0, 1.0, 0.0]), "fov_y": ("float", 40.0),
               "width": ("int", 512), "height": ("int", 512)},
    "light": {"type": ("str", "directional"), "to_light": ("vec3", [1.0, 1.0, 1.0]),
              "position": ("vec3", [0.0, 0.0, 10.0]), "intensity": ("float", 1.0)},
    "material": {"albedo": ("float", 0.8), "ambient": ("float", 0.0)},
    "render": {"method": ("str", "emboss"), "shift": ("float", 1.0), "background": ("float", 0.0),
               "samples": ("int", 1), "normalize": ("bool", False)},
}


def _typed(path: str, where: str, kind: str, value):
    def bad(expected):
        raise InputError(path, f"{where} must be {expected}, got {value!r}")

    # A TOML file gives str, bool, int, float and list; a scene made in Python may give what
    # Python and numpy would (a pathlib.Path for a path, a tuple or an array for a vector, numpy
    # scalars), and means the same by them.
    if kind == "str":
        if where.endswith(".path") and isinstance(value, os.PathLike):
            value = os.fspath(value)
        return value if isinstance(value, str) else bad("a string")
    if kind == "bool":
        return bool(value) if isinstance(value, (bool, np.bool_)) else bad("true or false")
    if kind == "int":
        return int(value) if isinstance(value, numbers.Integral) and not isinstance(value, bool) else bad("an integer")
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            bad("a number")
        if not math.isfinite(value):
            bad("a finite number")
        return float(value)
    if kind in ("vec3", "mat4"):
        n = 3 if kind == "vec3" else 16
        if isinstance(value, np.ndarray) and value.size == n:
            value = value.ravel().tolist()  # (a 4 x 4 matrix row by row, as the TOML lists it)
        if not isinstance(value, (list, tuple)) or not (len(value) == n or (kind == "mat4" and not value)):
            bad(f"a list of {n} numbers" + (" (or [])" if kind == "mat4" else ""))
        for x in value:
            if isinstance(x, bool) or not isinstance(x, numbers.Real) or not math.isfinite(x):
                bad(f"a list of {n} finite numbers")
        return [float(x) for x in value]
    raise AssertionError(kind)


def scene_from_dict(data: dict, path: str = "<scene>", base_dir: str | None = None) -> Scene:
    """Check a scene given as nested dicts (the TOML's tables) and build it.

    Parameters
    ----------
    data : dict
        Tables ``mesh``, ``bump``, ``camera``, ``light``, ``material``, ``render``.
    path : str
        Name used in error messages.
    base_dir : str, optional
        Folder that relative paths are resolved against (default: the scene's folder).

    Raises
    ------
    InputError
        Unknown table or key, wrong type, value out of range, missing mesh path.
    """
    base_dir = base_dir if base_dir is not None else os.path.dirname(os.path.abspath(path))
    v = {}
    for table, content in data.items():
        if table not in _SCHEMA:
            raise InputError(path, f"unknown table [{table}] (known: {', '.join(_SCHEMA)})")
        if not isinstance(content, dict):
            raise InputError(path, f"[{table}] must be a table")
        for key, value in content.items():
            if key not in _SCHEMA[table]:
                raise InputError(path, f"unknown key '{key}' in [{table}] (known: {', '.join(_SCHEMA[table])})")
            v[table, key] = _typed(path, f"{table}.{key}", _SCHEMA[table][key][0], value)

    def get(table, key):
        return v.get((table, key), _SCHEMA[table][key][1])

    if ("mesh", "path") not in v:
        raise InputError(path, "[mesh] path is required")
    mesh_path = os.path.join(base_dir, get("mesh", "path"))

    transform = get("mesh", "transform")
    if transform:
        m = np.array(transform).reshape(4, 4)
        if not np.allclose(m[3], [0, 0, 0, 1]) or abs(np.linalg.det(m[:3, :3])) < 1e-300:
            raise InputError(path, "mesh.transform must be an invertible affine matrix (last row 0 0 0 1)")
        transform = tuple(map(tuple, m))
    else:
        transform = None

    bump = None
    if "bump" in data:
        if ("bump", "path") not in v:
            raise InputError(path, "[bump] needs a path")
        wrap = get("bump", "wrap")
        if wrap not in ("repeat", "clamp"):
            raise InputError(path, f"bump.wrap must be \"repeat\" or \"clamp\", got {wrap!r}")
        bump = Bump(os.path.join(base_dir, get("bump", "path")), get("bump", "scale"), wrap)

    fov = get("camera", "fov_y")
    if not 0.0 < fov < 180.0:
        raise InputError(path, f"camera.fov_y must be between 0 and 180 degrees (exclusive), got {fov}")
    width, height = get("camera", "width"), get("camera", "height")
    for name, side in (("width", width), ("height", height)):
        if not 1 <= side <= MAX_SIDE:
            raise InputError(path, f"camera.{name} must be between 1 and {MAX_SIDE}, got {side}")
    eye, target, up = (np.array(get("camera", k)) for k in ("eye", "target", "up"))
    view = target - eye
    # relative to the coordinates' size: a scene scaled by 1e-9 is still a scene
    size = max(np.abs(eye).max(), np.abs(target).max())
    view_length, up_length = norm3(view), norm3(up)
    if view_length == 0 or view_length <= 1e-12 * size:
        raise InputError(path, "camera.eye equals camera.target: no view direction")
    if up_length == 0 or norm3(np.cross(view / view_length, up / up_length)) < 1e-9:
        raise InputError(path, "camera.up is zero or parallel to the view direction")

    ltype = get("light", "type")
    if ltype not in ("directional", "point"):
        raise InputError(path, f"light.type must be \"directional\" or \"point\", got {ltype!r}")
    to_light = get("light", "to_light")
    if ltype == "directional" and not any(to_light):
        raise InputError(path, "light.to_light is the zero vector: no light direction")
    # The kernels take these as float32: past its largest one became infinite, and infinity times
    # a pixel's max(0, n . L) = 0 is NaN, which shading read as 0 (the unlit side black, not
    # albedo * ambient).
    intensity, albedo, ambient = get("light", "intensity"), get("material", "albedo"), get("material", "ambient")
    for name, x in (("light.intensity", intensity), ("material.albedo", albedo), ("material.ambient", ambient)):
        if x < 0:
            raise InputError(path, f"{name} must be >= 0, got {x}")
        if x > FLOAT32_MAX:
            raise InputError(path, f"{name} must be at most {FLOAT32_MAX:.4g} (float32's largest), got {x:g}")

    method = get("render", "method")
    if method not in METHODS:
        raise InputError(path, f"render.method must be one of {', '.join(METHODS)}, got {method!r}")
    shift = get("render", "shift")
    if not shift > 0:
        raise InputError(path, f"render.shift must be > 0 texels, got {shift}")
    if shift < MIN_SHIFT:
        raise InputError(path, f"render.shift {SHIFT_RULE}, got {shift:g}")
    samples = get("render", "samples")
    if not 1 <= samples <= 16:
        raise InputError(path, f"render.samples must be between 1 and 16, got {samples}")
    background = get("render", "background")
    if not 0.0 <= background <= 1.0:
        raise InputError(path, f"render.background must be between 0 and 1 (an image value), got {background}")

    return Scene(
        mesh_path=mesh_path, transform=transform, bump=bump,
        camera=Camera(tuple(eye), tuple(target), tuple(up), fov, width, height),
        light=Light(ltype, tuple(to_light), tuple(get("light", "position")), intensity),
        albedo=albedo, ambient=ambient, method=method, shift=shift, background=background,
        samples=samples, normalize=get("render", "normalize"), source=path,
    )


def load_scene(path: str) -> Scene:
    """Read and check a scene file.

    Parameters
    ----------
    path : str
        A TOML file following ``SCENE.md``.

    Returns
    -------
    Scene

    Raises
    ------
    InputError
        The file is missing, not TOML, or breaks the contract (the message says how).
    """
    path = str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
        # (a UTF-8 byte-order mark, which Windows editors may write, read as nothing: tomllib
        # takes it for a statement, and its "line 1, column 1" shows the reader nothing wrong)
        data = tomllib.loads(raw.removeprefix(b"\xef\xbb\xbf").decode("utf-8"))
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a folder, not a scene file") from None
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"is not valid TOML ({exc})") from None
    return scene_from_dict(data, path)
