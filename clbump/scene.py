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
from .geometry import FLOAT32_MAX

METHODS = ("blinn", "emboss", "normalmap")
MAX_SIDE = 16384  # pixels; larger images are refused (memory, and int32 pixel indices)
# The shortest emboss shift, in texels. Shorter, float32 rounds away what the shifted lookup
# should see: against the float64 recipe (reference.render_emboss), clbump's emboss on the
# cylinder at 96 x 96 was 0.0018 off at 0.01 texels, 0.0097 at 0.001, 0.14 at 1e-4 and 0.70
# at 1e-5, and black at 1e-40 (eps itself 0 in float32).
MIN_SHIFT = 1e-3
SHIFT_RULE = f"must be at least {MIN_SHIFT:g} texels (float32 cannot resolve a shorter one)"  # (the file's and --shift's words)


def _hold_as_given_in_python(obj, vectors: tuple = (), paths: tuple = ()) -> None:
    """A frozen Camera's, Light's, Bump's or Scene's fields given as Python spells them, held
    as a Scene holds them: a list or an array as a tuple (an array would not compare as one,
    frame to frame), a path-like as a str. What is still wrong then, ``_check_scene`` names."""
    for name in vectors:
        value = getattr(obj, name)
        if isinstance(value, (list, np.ndarray)):
            object.__setattr__(obj, name, tuple(value.tolist() if isinstance(value, np.ndarray) else value))
    for name in paths:
        if isinstance(getattr(obj, name), os.PathLike):
            object.__setattr__(obj, name, os.fspath(getattr(obj, name)))


@dataclass(frozen=True)
class Camera:
    eye: tuple[float, float, float] = (0.0, 0.0, 4.0)
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_y: float = 40.0
    width: int = 512
    height: int = 512

    def __post_init__(self):
        _hold_as_given_in_python(self, vectors=("eye", "target", "up"))


@dataclass(frozen=True)
class Light:
    type: str = "directional"
    to_light: tuple[float, float, float] = (1.0, 1.0, 1.0)
    position: tuple[float, float, float] = (0.0, 0.0, 10.0)
    intensity: float = 1.0

    def __post_init__(self):
        _hold_as_given_in_python(self, vectors=("to_light", "position"))


@dataclass(frozen=True)
class Bump:
    path: str
    scale: float = 0.02
    wrap: str = "repeat"

    def __post_init__(self):
        _hold_as_given_in_python(self, paths=("path",))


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

    def __post_init__(self):
        _hold_as_given_in_python(self, paths=("mesh_path", "source"))
        _check_scene(self)  # every Scene, however made (scene_from_dict, with_, Scene(...), replace)

    def with_(self, **changes) -> "Scene":
        """A copy with some fields changed (camera/light fields by name too), checked as a
        scene file's values are: InputError naming ``source`` where one breaks the contract.

        A value may be spelled as in a scene file or as Python would (``scene_from_dict``):
        ``with_(eye=np.array(...))`` is ``with_(eye=(...))``. ``mesh_path`` and ``bump.path``
        are taken as they are given (make them absolute)."""
        for name in list(changes):
            where = _FIELD_KEYS.get(name)
            if where is not None:
                table_key = f"{where[0]}.{where[1]}"
                value = changes[name]
                if not (name == "transform" and value is None):
                    value = _stored(name, _typed(self.source, table_key, _SCHEMA[where[0]][where[1]][0], value))
                changes[name] = value
        cam = {k: changes.pop(k) for k in list(changes) if k in Camera.__dataclass_fields__}
        lig = {k: changes.pop(k) for k in list(changes) if k in Light.__dataclass_fields__}
        if cam:
            changes["camera"] = replace(changes.get("camera", self.camera), **cam)
        if lig:
            changes["light"] = replace(changes.get("light", self.light), **lig)
        return replace(self, **changes)  # (checked by __post_init__)


# A Scene's, Camera's or Light's field -> its (table, key) in a scene file (Scene.with_)
_FIELD_KEYS = {"mesh_path": ("mesh", "path"), "transform": ("mesh", "transform"),
               **{k: ("camera", k) for k in ("eye", "target", "up", "fov_y", "width", "height")},
               **{k: ("light", k) for k in ("type", "to_light", "position", "intensity")},
               "albedo": ("material", "albedo"), "ambient": ("material", "ambient"),
               **{k: ("render", k) for k in ("method", "shift", "background", "samples", "normalize")}}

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
    # The types a Scene holds, first: every Scene is checked (a light-only with_ too, once a
    # frame in an animation), and the general checks below took 2 us a value.
    t = type(value)
    if t is float and kind == "float" and math.isfinite(value):
        return value
    if t is int and kind == "int":
        return value
    if t is tuple and kind == "vec3" and len(value) == 3 and type(value[0]) is type(value[1]) is type(value[2]) is float \
            and math.isfinite(value[0]) and math.isfinite(value[1]) and math.isfinite(value[2]):
        return list(value)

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
        elif kind == "mat4" and isinstance(value, (list, tuple)) and len(value) == 4 and \
                all(isinstance(row, (list, tuple)) and len(row) == 4 for row in value):
            value = [x for row in value for x in row]  # (rows, as a Scene holds its transform)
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
    bump = None
    if "bump" in data:
        if ("bump", "path") not in v:
            raise InputError(path, "[bump] needs a path")
        bump = Bump(os.path.join(base_dir, get("bump", "path")), get("bump", "scale"), get("bump", "wrap"))
    scene = Scene(
        mesh_path=os.path.join(base_dir, get("mesh", "path")), transform=_stored("transform", get("mesh", "transform")),
        bump=bump,
        camera=Camera(*(_stored(k, get("camera", k)) for k in ("eye", "target", "up", "fov_y", "width", "height"))),
        light=Light(*(_stored(k, get("light", k)) for k in ("type", "to_light", "position", "intensity"))),
        albedo=get("material", "albedo"), ambient=get("material", "ambient"), method=get("render", "method"),
        shift=get("render", "shift"), background=get("render", "background"), samples=get("render", "samples"),
        normalize=get("render", "normalize"), source=path,
    )  # (checked by Scene.__post_init__)
    return scene


def _stored(name: str, value):
    """A field's checked value as a Scene holds it: vectors as tuples, the transform as a (4, 4)
    tuple of tuples, or None for none."""
    if name == "transform":
        return tuple(map(tuple, np.array(value).reshape(4, 4))) if len(value) else None
    if name in ("eye", "target", "up", "to_light", "position"):
        return tuple(float(x) for x in value)
    return value


def _cross(a: tuple, b: tuple) -> tuple:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def _check_scene(scene: Scene) -> None:
    """What a Scene's values must be (SCENE.md), InputError naming ``scene.source`` where one
    is not: their types as a Scene holds them (scene_from_dict and with_ convert other
    spellings first), then the contract's ranges."""
    path, cam, light = scene.source, scene.camera, scene.light
    if not isinstance(path, str):
        raise InputError(str(path), f"source must be a string, got {path!r}")
    for name, value, kind in (("camera", cam, Camera), ("light", light, Light)):
        if not isinstance(value, kind):
            raise InputError(path, f"{name} must be a {kind.__name__}, got {value!r}")
    if scene.bump is not None and not isinstance(scene.bump, Bump):
        raise InputError(path, f"bump must be a Bump or None, got {scene.bump!r}")
    for where, value in (("camera.eye", cam.eye), ("camera.target", cam.target), ("camera.up", cam.up),
                         ("light.to_light", light.to_light), ("light.position", light.position)):
        if not isinstance(value, tuple):  # (a list or an array would not compare as one, frame to frame)
            raise InputError(path, f"{where} must be a tuple of 3 numbers (with_ and scene_from_dict take "
                                   f"other spellings), got {value!r}")
        _typed(path, where, "vec3", value)
    for where, value in (("mesh.path", scene.mesh_path), ("bump.path", None if scene.bump is None else scene.bump.path)):
        if value is not None and not isinstance(value, str):  # (a Scene holds its paths as str)
            raise InputError(path, f"{where} must be a string, got {value!r}")
    for where, value, kind in (("camera.fov_y", cam.fov_y, "float"),
                               ("camera.width", cam.width, "int"), ("camera.height", cam.height, "int"),
                               ("light.type", light.type, "str"), ("light.intensity", light.intensity, "float"),
                               ("material.albedo", scene.albedo, "float"),
                               ("material.ambient", scene.ambient, "float"), ("render.method", scene.method, "str"),
                               ("render.shift", scene.shift, "float"), ("render.background", scene.background, "float"),
                               ("render.samples", scene.samples, "int"), ("render.normalize", scene.normalize, "bool")):
        _typed(path, where, kind, value)
    if scene.transform is not None:
        if not (isinstance(scene.transform, tuple) and len(scene.transform) == 4
                and all(isinstance(row, tuple) and len(row) == 4 for row in scene.transform)):
            raise InputError(path, f"mesh.transform must be a (4, 4) tuple of tuples or None, got {scene.transform!r}")
        _typed(path, "mesh.transform", "mat4", scene.transform)
        m = np.array(scene.transform)
        if not np.allclose(m[3], [0, 0, 0, 1]) or abs(np.linalg.det(m[:3, :3])) < 1e-300:
            raise InputError(path, "mesh.transform must be an invertible affine matrix (last row 0 0 0 1)")
    if scene.bump is not None:
        _typed(path, "bump.scale", "float", scene.bump.scale)  # (a Bump made in Python: a number, finite)
        if scene.bump.wrap not in ("repeat", "clamp"):
            raise InputError(path, f"bump.wrap must be \"repeat\" or \"clamp\", got {scene.bump.wrap!r}")

    if not 0.0 < cam.fov_y < 180.0:
        raise InputError(path, f"camera.fov_y must be between 0 and 180 degrees (exclusive), got {cam.fov_y}")
    for name, side in (("width", cam.width), ("height", cam.height)):
        if not 1 <= side <= MAX_SIDE:
            raise InputError(path, f"camera.{name} must be between 1 and {MAX_SIDE}, got {side}")
    # (in Python floats, float64 as numpy's: the checks of a light-only with_ took 0.1 ms in numpy)
    view = tuple(t - e for t, e in zip(cam.target, cam.eye))
    # relative to the coordinates' size: a scene scaled by 1e-9 is still a scene
    size = max(abs(x) for x in (*cam.eye, *cam.target))
    view_length, up_length = math.hypot(*view), math.hypot(*cam.up)  # (hypot: no overflow in its squares)
    if view_length == 0 or view_length <= 1e-12 * size:
        raise InputError(path, "camera.eye equals camera.target: no view direction")
    if up_length == 0 or math.hypot(*_cross(tuple(x / view_length for x in view),
                                            tuple(x / up_length for x in cam.up))) < 1e-9:
        raise InputError(path, "camera.up is zero or parallel to the view direction")

    if light.type not in ("directional", "point"):
        raise InputError(path, f"light.type must be \"directional\" or \"point\", got {light.type!r}")
    if light.type == "directional" and not any(light.to_light):
        raise InputError(path, "light.to_light is the zero vector: no light direction")
    # The kernels take these as float32: past its largest one became infinite, and infinity times
    # a pixel's max(0, n . L) = 0 is NaN, which shading read as 0 (the unlit side black, not
    # albedo * ambient).
    for name, x in (("light.intensity", light.intensity), ("material.albedo", scene.albedo),
                    ("material.ambient", scene.ambient)):
        if x < 0:
            raise InputError(path, f"{name} must be >= 0, got {x}")
        if x > FLOAT32_MAX:
            raise InputError(path, f"{name} must be at most {FLOAT32_MAX:.4g} (float32's largest), got {x:g}")

    if scene.method not in METHODS:
        raise InputError(path, f"render.method must be one of {', '.join(METHODS)}, got {scene.method!r}")
    if not scene.shift > 0:
        raise InputError(path, f"render.shift must be > 0 texels, got {scene.shift}")
    if scene.shift < MIN_SHIFT:
        raise InputError(path, f"render.shift {SHIFT_RULE}, got {scene.shift:g}")
    if not 1 <= scene.samples <= 16:
        raise InputError(path, f"render.samples must be between 1 and 16, got {scene.samples}")
    if not 0.0 <= scene.background <= 1.0:
        raise InputError(path, f"render.background must be between 0 and 1 (an image value), got {scene.background}")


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
