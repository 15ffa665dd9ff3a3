"""The ``clbump`` command line: ``clbump render`` and ``clbump compare``.

Exit codes: 0 success; 1 ``compare`` found the SSIM below ``--min-ssim``;
130 interrupted; 2 bad input (a missing or malformed file, a bad option value, a method not
available), reported as one line ``clbump: error: <message>`` on stderr with
no traceback. A render is made in memory and its files are written only
afterwards, atomically, so a failed command never creates or changes an
output file.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import replace

from .errors import InputError
from .scene import MAX_SIDE, METHODS, MIN_SHIFT, SHIFT_RULE

PROG = "clbump"
DEFAULT_OUTPUT = "clbump.png"
MAX_SAMPLES = 16
MESH_FOV_Y = 40.0
MESH_SIZE = (512, 512)
MESH_SCALE_FRACTION = 0.01
MESH_LIGHT = (1.0, 1.0, 1.0)


class _UsageError(Exception):
    """A bad command line (argparse's errors, and option checks done after parsing)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse prints usage and exits; we want one line, raised
        raise _UsageError(message)


# ---------------------------------------------------------------- option value types

def _whole(text: str, top: int, unit: str = "") -> int:
    """A whole number in 1..top; ``unit`` ("pixels") names what it counts in the messages."""
    of, per = (f" of {unit}", f" {unit}") if unit else ("", "")
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number{of}, got {text!r}") from None
    if not 1 <= n <= top:
        raise argparse.ArgumentTypeError(f"must be between 1 and {top}{per}, got {n}")
    return n


def _side(text: str) -> int:
    return _whole(text, MAX_SIDE, "pixels")


def _size(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 512x512, got {text!r}")
    try:
        w, h = int(parts[0]), int(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 512x512, got {text!r}") from None
    if not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE):
        raise argparse.ArgumentTypeError(f"width and height must be between 1 and {MAX_SIDE} pixels, got {text!r}")
    return w, h


def _samples(text: str) -> int:
    return _whole(text, MAX_SAMPLES)


def _finite(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return x


def _positive(text: str) -> float:
    x = _finite(text)
    if not x > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return x


def _shift(text: str) -> float:
    x = _positive(text)
    if x < MIN_SHIFT:
        raise argparse.ArgumentTypeError(f"{SHIFT_RULE}, got {text!r}")
    return x


def _vec3(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three numbers X,Y,Z such as 1,1,1, got {text!r}")
    try:
        v = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers X,Y,Z such as 1,1,1, got {text!r}") from None
    if not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"must be three finite numbers, got {text!r}")
    if not any(v):
        raise argparse.ArgumentTypeError(f"is the zero vector: no light direction, got {text!r}")
    return v


# ---------------------------------------------------------------- the parser

def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Bump mapping (Blinn, emboss, normal map) as an image-space OpenCL pipeline on PoCL.",
        epilog="Exit codes: 0 done, 1 compare below --min-ssim, 2 bad input (one line on stderr).",
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser(
        "render", help="render a scene file or a mesh to a PNG",
        description=(
            "Render INPUT to an 8-bit grey PNG (and optionally a float32 .npy). INPUT is a scene "
            "file (*.toml, see SCENE.md) or any mesh file trimesh loads (anything not named *.toml; "
            "a bump map needs its texture coordinates). Without INPUT the bundled default scene is rendered. "
            "For a mesh the camera looks down -z at its bounding sphere (eye on +z, up +y, "
            f"fov_y {MESH_FOV_Y:g}), the light is directional and the bump map is --bump, else the "
            "one its MTL names, else none (plain Lambert)."
        ),
    )
    r.add_argument("input", nargs="?", metavar="INPUT",
                   help="scene (*.toml) or mesh file (default: the bundled default scene)")
    r.add_argument("-o", "--output", default=DEFAULT_OUTPUT, metavar="OUT.png",
                   help=f"8-bit grey PNG to write (default: {DEFAULT_OUTPUT} in the current folder)")
    r.add_argument("--float", dest="float_output", metavar="OUT.npy",
                   help="also write the float image: a float32 (height, width) .npy")
    r.add_argument("--method", choices=METHODS,
                   help="bump-mapping method (default: the scene's; emboss for a mesh, as in SCENE.md)")
    r.add_argument("--width", type=_side, metavar="W", help="image width in pixels")
    r.add_argument("--height", type=_side, metavar="H", help="image height in pixels")
    r.add_argument("--size", type=_size, metavar="WxH",
                   help=f"image size, e.g. 640x480 (mesh default {MESH_SIZE[0]}x{MESH_SIZE[1]}); "
                        "not together with --width/--height")
    r.add_argument("--samples", type=_samples, metavar="K",
                   help=f"K x K samples per pixel, 1..{MAX_SAMPLES}")
    r.add_argument("--shift", type=_shift, metavar="S",
                   help=f"emboss shift length in texels, at least {MIN_SHIFT:g}")
    r.add_argument("--normalize", action=argparse.BooleanOptionalAction, default=None,
                   help="set the scene's render.normalize (clbump's emboss extension, see the README)")
    r.add_argument("--separate-passes", action="store_true",
                   help="emboss: one kernel per pass into an accumulation buffer, as glAccum does, so the "
                        "report times each pass (default: the passes fused in one kernel; the same image)")
    r.add_argument("--bump", metavar="HEIGHT.png",
                   help="height map (grey 8/16-bit or RGB(A) -> Rec.709 luminance); replaces the "
                        "scene's or the mesh MTL's")
    r.add_argument("--scale", type=_finite, metavar="S",
                   help="bump height scale, world units along the normal for h = 1. For a mesh the "
                        f"default is {MESH_SCALE_FRACTION * 100:g} %% of its bounding-sphere radius (a fixed "
                        "world-units value such as the scene default 0.02 means nothing for a mesh of "
                        "size 80 or 0.07); for a scene file, the scene's bump.scale")
    r.add_argument("--light", type=_vec3, metavar="X,Y,Z",
                   help="directional light: direction from the surface toward the light "
                        f"(mesh default {','.join(f'{c:g}' for c in MESH_LIGHT)}; for a scene file it "
                        "replaces the scene's light direction and makes the light directional)")

    c = sub.add_parser(
        "compare", help="compare two images (SSIM, PSNR, absolute errors)",
        description=("Compare two grey images of the same size, PNG (8/16-bit; RGB as Rec.709 luminance) "
                     "or float .npy, with data range 1. Prints SSIM, PSNR (dB), mean and max absolute "
                     "error, one per line."),
    )
    c.add_argument("a", metavar="A", help="first image (.png or .npy)")
    c.add_argument("b", metavar="B", help="second image (.png or .npy)")
    c.add_argument("--min-ssim", type=_finite, metavar="X",
                   help="exit with code 1 if the SSIM is below X")
    return parser


# ---------------------------------------------------------------- render

def _render_size(args, default):
    if args.size is not None and (args.width is not None or args.height is not None):
        raise _UsageError("argument --size: not allowed together with --width/--height")
    if args.size is not None:
        return args.size
    return (args.width if args.width is not None else default[0],
            args.height if args.height is not None else default[1])


def _render_overrides(args) -> dict:
    out = {}
    if args.method is not None:
        out["method"] = args.method
    if args.shift is not None:
        out["shift"] = args.shift
    if args.samples is not None:
        out["samples"] = args.samples
    if args.normalize is not None:
        out["normalize"] = args.normalize
    return out


def _scene_from_file(args, path: str):
    from .scene import Bump, load_scene

    scene = load_scene(path)
    w, h = _render_size(args, (scene.camera.width, scene.camera.height))
    scene = scene.with_(width=w, height=h, **_render_overrides(args))
    if args.bump is not None:
        bump = scene.bump if scene.bump is not None else Bump(os.path.abspath(args.bump))
        scene = scene.with_(bump=replace(bump, path=os.path.abspath(args.bump)))
    if args.scale is not None:
        if scene.bump is None:
            raise InputError(path, "--scale given but the scene has no [bump] table (add --bump)")
        scene = scene.with_(bump=replace(scene.bump, scale=args.scale))
    if args.light is not None:
        scene = scene.with_(type="directional", to_light=tuple(args.light))
    return scene, None, []


def _scene_from_mesh(args, path: str):
    from .camera import frame_sphere
    from .mesh import NoTextureCoordinates, load_mesh
    from .scene import scene_from_dict

    try:
        mesh = load_mesh(path)
    except NoTextureCoordinates:
        if args.bump is not None:
            raise
        mesh = load_mesh(path, need_uvs=False)  # plain Lambert needs none, unless its MTL names a map
        if mesh.bump_path is not None:
            raise
    centre, radius = mesh.bounding_sphere()
    if not radius > 0:
        raise InputError(path, "all vertices are at one point: nothing to frame")
    w, h = _render_size(args, MESH_SIZE)
    eye, target = frame_sphere(centre, radius, MESH_FOV_Y, w, h)
    light = args.light if args.light is not None else MESH_LIGHT
    data = {
        "mesh": {"path": os.path.abspath(path)},
        "camera": {"eye": list(eye), "target": list(target), "up": [0.0, 1.0, 0.0],
                   "fov_y": MESH_FOV_Y, "width": w, "height": h},
        "light": {"type": "directional", "to_light": [float(x) for x in light]},
        "render": _render_overrides(args),
    }
    bump_path = args.bump if args.bump is not None else mesh.bump_path
    info = []
    if bump_path is not None:
        scale = args.scale if args.scale is not None else MESH_SCALE_FRACTION * radius
        data["bump"] = {"path": os.path.abspath(bump_path), "scale": float(scale)}
        origin = "--bump" if args.bump is not None else "the mesh's MTL"
        how = "--scale" if args.scale is not None else \
            f"{MESH_SCALE_FRACTION * 100:g} % of the bounding-sphere radius {radius:.6g}"
        info.append(f"bump: {bump_path} (from {origin}), scale {scale:.6g} ({how})")
    else:
        if args.scale is not None:
            raise InputError(path, "--scale given but there is no bump map "
                                   "(no --bump, and the mesh's MTL names none)")
        info.append("bump: none (plain Lambert)")
    info.append(f"light: directional toward {','.join(f'{x:g}' for x in light)}")
    scene = scene_from_dict(data, path=path, base_dir="/")
    return scene, mesh, info


def _same_file(p: str, q: str) -> bool:
    return os.path.realpath(os.path.abspath(p)) == os.path.realpath(os.path.abspath(q))


def _cmd_render(args) -> int:
    from .images import check_writable
    from .warmup import Helper, helper_wanted

    out_png, out_npy = args.output, args.float_output
    # Each output's name says what it holds: a PNG named x.jpg, or a .npy named y.txt, had
    # been written as asked, under a name that misleads every program that opens it.
    if not out_png.lower().endswith(".png"):
        hint = "use --float for a .npy" if out_png.lower().endswith(".npy") else "name it *.png"
        raise _UsageError(f"argument -o/--output: writes a PNG, got {out_png!r} ({hint})")
    if out_npy is not None and not out_npy.lower().endswith(".npy"):
        raise _UsageError(f"argument --float: writes a NumPy .npy file, got {out_npy!r} (name it *.npy)")
    if out_npy is not None and _same_file(out_png, out_npy):
        raise _UsageError("arguments -o/--output and --float name the same file")
    # Fail before the (possibly long) render if an output cannot be written at all.
    check_writable(out_png)
    if out_npy is not None:
        check_writable(out_npy)

    # A first render in this process: a helper process compiles its kernels beside it, on the
    # second core (warmup.py: most of a cold start is compiling, one core a process). Started
    # now, so that it starts up while the inputs are read; it gets them once they are checked.
    helper = Helper.start() if helper_wanted() else None
    try:
        return _render(args, out_png, out_npy, helper)
    finally:
        if helper is not None:
            helper.close()  # every kernel is compiled now, or the command failed


def _render(args, out_png: str, out_npy: str | None, helper) -> int:
    from . import default_scene_path
    from .images import npy_bytes, png_bytes, write_atomically
    from .render import Renderer, default_renderer

    path = args.input if args.input is not None else default_scene_path()
    if path.lower().endswith(".toml"):
        scene, mesh, info = _scene_from_file(args, path)
        what = f"scene {path}" + (" (the bundled default scene)" if args.input is None else "")
    else:
        scene, mesh, info = _scene_from_mesh(args, path)
        what = f"mesh {path}"
    # Every input is read and checked before the render starts (and before any output is
    # written): here the mesh (with the scene's transform), the height map, and whether the
    # render fits in memory; then the render itself checks what needs the uploaded mesh (the
    # bump's scale against its size, its UVs, the camera's view), and only then, once
    # nothing is left to refuse, is the render announced.
    import numpy as np

    from .memory import check_memory
    from .mesh import load_mesh
    from .textures import load_height_map

    if mesh is None:
        mesh = load_mesh(scene.mesh_path, need_uvs=scene.bump is not None)
        if scene.transform is not None:
            mesh = mesh.transformed(np.array(scene.transform))
    height_map = load_height_map(scene.bump.path) if scene.bump is not None else None
    render_bytes = check_memory(scene, mesh.n_vertices, mesh.n_faces,
                                None if height_map is None else height_map.shape)

    def announce():  # once the render has checked what it alone can (the mesh's UVs, the view)
        cam = scene.camera
        print(f"rendering {what} with method {scene.method}, {cam.width}x{cam.height}, "
              f"samples {scene.samples} -> {out_png}" + (f" and {out_npy}" if out_npy else ""))
        for line in info:
            print(f"  {line}")
        sys.stdout.flush()

    if helper is not None:
        helper.send(scene, not args.separate_passes, mesh, height_map, render_bytes)
    renderer = Renderer(fused=False) if args.separate_passes else default_renderer()
    try:
        image, report = renderer.render(scene, mesh=mesh, height_map=height_map, announce=announce)
    except NotImplementedError as exc:
        raise InputError(scene.source, f"cannot be rendered: {exc}") from None
    if helper is not None:
        helper.close()  # every kernel is compiled now

    # Encode everything in memory, then write all files at once, atomically.
    files = [(out_png, png_bytes(image, out_png))]
    if out_npy is not None:
        files.append((out_npy, npy_bytes(image, out_npy)))
    write_atomically(files)
    print(report.summary())
    for p, _ in files:
        print(f"wrote {p}")
    return 0


# ---------------------------------------------------------------- compare

def _fmt(x: float) -> str:
    return repr(float(x))  # shortest text that reads back as the same float ("inf" for inf)


def _cmd_compare(args) -> int:
    from .compare import compare_images
    from .images import load_image

    a = load_image(args.a)
    b = load_image(args.b)
    if a.shape != b.shape:
        raise InputError(args.b, f"is {b.shape[1]}x{b.shape[0]} but {args.a} is {a.shape[1]}x{a.shape[0]}: "
                                 "images to compare must have the same size")
    m = compare_images(a, b)
    print(f"SSIM: {_fmt(m['ssim'])}")
    print(f"PSNR (dB): {_fmt(m['psnr'])}")
    print(f"mean abs error: {_fmt(m['mean_abs'])}")
    print(f"max abs error: {_fmt(m['max_abs'])}")
    if args.min_ssim is not None and m["ssim"] < args.min_ssim:
        print(f"{PROG}: SSIM {_fmt(m['ssim'])} is below --min-ssim {_fmt(args.min_ssim)}", file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------- entry point

def _one_line(message: str) -> str:
    return " ".join(part.strip() for part in str(message).splitlines() if part.strip())


def _fail(message: str) -> int:
    sys.stdout.flush()
    print(f"{PROG}: error: {_one_line(message)}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    """Run the ``clbump`` command line.

    Parameters
    ----------
    argv : list of str, optional
        Arguments without the program name (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit code (0, 1 or 2, see the module docstring); the console
        script and ``python -m clbump`` exit with it (:func:`run`).
    """
    parser = build_parser()
    try:
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help, --version
            return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
        if args.command is None:
            raise _UsageError("a command is required: render or compare (see clbump --help)")
        if args.command == "render":
            return _cmd_render(args)
        return _cmd_compare(args)
    except _UsageError as exc:
        return _fail(str(exc))
    except InputError as exc:
        return _fail(str(exc))
    except MemoryError:
        return _fail("out of memory while rendering: make the image (--size) or the mesh smaller")
    except KeyboardInterrupt:
        _fail("interrupted")
        return 130  # the shell's convention for SIGINT


def run() -> None:
    """The ``clbump`` console script and ``python -m clbump``: :func:`main`, then the process
    ends at once with its exit code (``os._exit``), once its output is flushed.

    The interpreter's own teardown after a render (freeing every module, PoCL's context,
    threads and LLVM state) took 0.07-0.09 s after a warm ``clbump render``, an eighth of it,
    and 0.11-0.18 s after a cold one, and does nothing the command needs: by then every output
    file is written, flushed and moved into place (``images.write_atomically``), and a helper
    has been told to stop (it stops when its pipe closes, with this process). An exception
    that escapes :func:`main` (a bug) is raised as usual, with its traceback.
    """
    code = main()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can reach it
            pass
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
