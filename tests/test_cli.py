"""Tests for the command line (clbump.cli), image files (clbump.images) and clbump.compare."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

import clbump
from clbump.cli import main
from clbump.compare import compare_images, ssim_window
from clbump.errors import InputError
from clbump.images import load_image, save_npy, save_png
from clbump.textures import image_to_height

MESHES = os.path.dirname(clbump.default_scene_path())
CYLINDER = os.path.join(MESHES, "cylinder.obj")
BRICKS = os.path.join(MESHES, "bricks.png")


# ---------------------------------------------------------------- helpers

def read_png(path) -> np.ndarray:
    with Image.open(path) as img:
        assert img.format == "PNG"
        assert img.mode == "L", img.mode  # 8-bit grey
        return np.asarray(img).copy()


def quantize(values) -> np.ndarray:
    """The contract's PNG value, computed independently of clbump.images."""
    return np.round(255.0 * np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)).astype(np.uint8)


def parse_compare(out: str) -> dict:
    values = {}
    for line in out.strip().splitlines():
        label, value = line.split(": ", 1)
        values[label] = float(value)
    assert set(values) == {"SSIM", "PSNR (dB)", "mean abs error", "max abs error"}, out
    return values


def assert_one_line_error(err: str, *needles: str):
    assert "Traceback" not in err
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1, err
    assert lines[0].startswith("clbump: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, err)


def emboss_available() -> bool:
    scene = clbump.load_scene(clbump.default_scene_path()).with_(width=8, height=8)
    assert scene.method == "emboss"
    try:
        clbump.render(scene)
    except NotImplementedError:
        return False
    return True


# ---------------------------------------------------------------- render: meshes

def test_render_mesh_png_is_quantized_float(tmp_path, capsys):
    png, npy = tmp_path / "out.png", tmp_path / "out.npy"
    rc = main(["render", CYLINDER, "--bump", BRICKS, "--method", "blinn", "--size", "64x48",
               "-o", str(png), "--float", str(npy)])
    out = capsys.readouterr().out
    assert rc == 0
    image = read_png(png)
    assert image.shape == (48, 64) and image.dtype == np.uint8
    f = np.load(npy)
    assert f.dtype == np.float32 and f.shape == (48, 64)
    np.testing.assert_array_equal(image, quantize(f))
    # A real picture: background, lit cylinder and brick structure, not a flat image.
    assert image.min() == 0 and image.max() > 100 and len(np.unique(image)) > 20
    assert f"wrote {png}" in out and f"wrote {npy}" in out
    assert "blinn" in out and "64x48" in out and "stages (ms)" in out


def test_render_mesh_defaults_match_the_documented_scene(tmp_path):
    """Framing, light (1,1,1) and scale = 1 % of the bounding-sphere radius, checked against the API."""
    npy = tmp_path / "out.npy"
    rc = main(["render", CYLINDER, "--bump", BRICKS, "--method", "blinn", "--width", "32", "--height", "24",
               "-o", str(tmp_path / "out.png"), "--float", str(npy)])
    assert rc == 0
    mesh = clbump.load_mesh(CYLINDER)
    centre, radius = mesh.bounding_sphere()
    eye, target = clbump.camera.frame_sphere(centre, radius, 40.0, 32, 24)
    scene = clbump.scene_from_dict({
        "mesh": {"path": CYLINDER},
        "bump": {"path": BRICKS, "scale": 0.01 * radius},
        "camera": {"eye": list(eye), "target": list(target), "up": [0.0, 1.0, 0.0], "fov_y": 40.0,
                   "width": 32, "height": 24},
        "light": {"type": "directional", "to_light": [1.0, 1.0, 1.0]},
        "render": {"method": "blinn"},
    }, path=CYLINDER, base_dir="/")
    expected, _ = clbump.render(scene, mesh=mesh)
    np.testing.assert_array_equal(np.load(npy), expected)
    # ... and the scale matters: the scene default 0.02 gives another image.
    other, _ = clbump.render(scene.with_(bump=clbump.scene.Bump(BRICKS, 0.02)), mesh=mesh)
    assert not np.array_equal(other, expected)


def test_render_mesh_light_and_scale_options(tmp_path):
    a, b = tmp_path / "a.npy", tmp_path / "b.npy"
    base = ["render", CYLINDER, "--bump", BRICKS, "--method", "blinn", "--size", "24x24",
            "-o", str(tmp_path / "x.png")]
    assert main(base + ["--float", str(a), "--light", "0,0,1", "--scale", "0"]) == 0
    assert main(base + ["--float", str(b), "--light", "1,0,0", "--scale", "0"]) == 0
    fa, fb = np.load(a), np.load(b)
    assert not np.array_equal(fa, fb)
    # scale 0 is plain Lambert: seen head-on with the light at the eye, the centre column is brightest.
    mid = fa[12]
    assert mid[11:13].max() == pytest.approx(mid.max())


# ---------------------------------------------------------------- render: scene files

def test_render_scene_with_overrides(tmp_path, capsys):
    png, npy = tmp_path / "s.png", tmp_path / "s.npy"
    scene_path = clbump.default_scene_path()
    rc = main(["render", scene_path, "--method", "blinn", "--width", "40", "--height", "30",
               "-o", str(png), "--float", str(npy)])
    out = capsys.readouterr().out
    assert rc == 0
    image = read_png(png)
    assert image.shape == (30, 40)
    expected, _ = clbump.render(clbump.load_scene(scene_path).with_(method="blinn", width=40, height=30))
    np.testing.assert_array_equal(np.load(npy), expected)
    np.testing.assert_array_equal(image, quantize(expected))
    assert scene_path in out and "40x30" in out


@pytest.mark.parametrize("fmt", ["obj", "stl", "ply"])
def test_a_mesh_without_uvs_renders_unbumped_where_there_is_no_bump(tmp_path, capsys, fmt):
    """Plain Lambert needs no texture coordinates: a mesh file without them (an STL, say) and no
    bump map renders, its triangles counted as UV-degenerate, and matches the float64
    reference; as a scene's mesh too. With a bump map it is refused (test_bad_input)."""
    import trimesh

    from clbump import reference

    sphere = trimesh.creation.icosphere(subdivisions=2)
    path = tmp_path / f"sphere.{fmt}"
    sphere.export(path)
    npy = tmp_path / "s.npy"
    rc = main(["render", str(path), "--method", "blinn", "--size", "40x40", "-o", str(tmp_path / "s.png"),
               "--float", str(npy)])
    out = capsys.readouterr().out
    assert rc == 0 and f"degenerate-UV {len(sphere.faces)}" in out
    mesh = clbump.load_mesh(str(path), need_uvs=False)
    assert not mesh.uvs.any()
    with pytest.raises(clbump.InputError, match="no texture coordinates"):
        clbump.load_mesh(str(path))
    scene = clbump.scene_from_dict({"mesh": {"path": str(path)}, "camera": {"width": 40, "height": 40},
                                    "render": {"method": "blinn"}}, str(tmp_path / "s.toml"))
    image, report = clbump.render(scene)  # the scene's mesh, loaded by the renderer
    ref = reference.render_blinn(scene, mesh)
    assert report.degenerate_uv == len(sphere.faces) and (image > 0.1).sum() > 400
    assert np.abs(image - ref).max() <= 1e-3
    via_cli = np.load(npy)
    assert via_cli.shape == (40, 40) and via_cli.max() > 0.1


def test_a_scene_file_with_a_byte_order_mark_is_the_same_scene(tmp_path):
    """Windows editors may start a UTF-8 file with a byte-order mark: the scene is the same
    (tomllib alone had refused it, "Invalid statement (at line 1, column 1)")."""
    import pathlib

    default = pathlib.Path(clbump.default_scene_path())
    text = default.read_text()
    for name in ("cylinder.obj", "bricks.png"):  # (the scene's paths are relative to its file)
        text = text.replace(f'"{name}"', f'"{default.parent / name}"')
    plain, marked = tmp_path / "plain.toml", tmp_path / "marked.toml"
    plain.write_text(text)
    marked.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    a, b = clbump.load_scene(str(plain)), clbump.load_scene(str(marked))
    assert a.with_(source=b.source) == b
    ia, _ = clbump.render(a.with_(width=24, height=24))
    ib, _ = clbump.render(b.with_(width=24, height=24))
    np.testing.assert_array_equal(ia, ib)


def test_render_default_scene_with_blinn(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    rc = main(["render", "--method", "blinn", "--size", "32x32"])
    out = capsys.readouterr().out
    assert rc == 0
    assert read_png(tmp_path / "clbump.png").shape == (32, 32)
    assert clbump.default_scene_path() in out
    assert "blinn" in out and "32x32" in out and "wrote clbump.png" in out
    assert "stages (ms)" in out  # the report's summary


def test_render_bare_command(tmp_path, monkeypatch, capsys):
    if not emboss_available():
        pytest.skip("method emboss (the default scene's) is not implemented yet")
    monkeypatch.chdir(tmp_path)
    assert main(["render"]) == 0
    out = capsys.readouterr().out
    assert read_png(tmp_path / "clbump.png").shape == (512, 512)
    assert clbump.default_scene_path() in out and "emboss" in out and "512x512" in out


# ---------------------------------------------------------------- compare

def test_compare_image_with_itself(tmp_path, capsys):
    png = tmp_path / "a.png"
    save_png(png, np.linspace(0, 1, 48 * 40).reshape(48, 40))
    rc = main(["compare", str(png), str(png), "--min-ssim", "1"])
    values = parse_compare(capsys.readouterr().out)
    assert rc == 0
    assert values["SSIM"] == 1.0
    assert values["PSNR (dB)"] == float("inf")
    assert values["mean abs error"] == 0.0 and values["max abs error"] == 0.0


def test_compare_matches_skimage(tmp_path, capsys):
    rng = np.random.default_rng(7)
    a = rng.random((40, 48))
    b = np.clip(a + 0.1 * rng.standard_normal(a.shape), 0.0, 1.0)
    pa, pb = tmp_path / "a.npy", tmp_path / "b.npy"
    np.save(pa, a)
    np.save(pb, b)
    rc = main(["compare", str(pa), str(pb)])
    values = parse_compare(capsys.readouterr().out)
    assert rc == 0
    ssim = structural_similarity(a, b, data_range=1.0)
    psnr = peak_signal_noise_ratio(a, b, data_range=1)
    assert 0.2 < ssim < 0.999
    assert abs(values["SSIM"] - ssim) <= 1e-12
    assert abs(values["PSNR (dB)"] - psnr) <= 1e-12
    assert abs(values["mean abs error"] - np.abs(a - b).mean()) <= 1e-12
    assert abs(values["max abs error"] - np.abs(a - b).max()) <= 1e-12

    rc = main(["compare", str(pa), str(pb), "--min-ssim", "0.999"])
    captured = capsys.readouterr()
    assert rc == 1
    assert parse_compare(captured.out)["SSIM"] == values["SSIM"]
    assert "below --min-ssim" in captured.err


def test_compare_png_against_npy(tmp_path, capsys):
    f = np.linspace(0, 1, 30 * 20, dtype=np.float32).reshape(30, 20)
    save_png(tmp_path / "a.png", f)
    save_npy(tmp_path / "a.npy", f)
    assert main(["compare", str(tmp_path / "a.png"), str(tmp_path / "a.npy")]) == 0
    values = parse_compare(capsys.readouterr().out)
    assert 0 < values["max abs error"] <= 0.5 / 255 + 1e-7  # only the 8-bit quantization differs


def test_compare_images_small_and_mismatched():
    assert ssim_window((64, 64)) == 7
    assert [ssim_window((s, 9)) for s in (6, 5, 4, 3, 2, 1)] == [5, 5, 3, 3, 1, 1]
    rng = np.random.default_rng(1)
    for shape in ((3, 5), (2, 2), (1, 9)):
        a = rng.random(shape)
        same = compare_images(a, a)
        assert same["ssim"] == pytest.approx(1.0) and same["psnr"] == float("inf")
        diff = compare_images(a, 1 - a)
        assert np.isfinite(diff["ssim"]) and diff["ssim"] < 1
    a5 = rng.random((5, 6))
    b5 = rng.random((5, 6))
    assert compare_images(a5, b5)["ssim"] == structural_similarity(a5, b5, data_range=1.0, win_size=5)
    with pytest.raises(ValueError, match=r"\(4, 5\).*\(5, 4\)"):
        compare_images(np.zeros((4, 5)), np.zeros((5, 4)))


# ---------------------------------------------------------------- errors

def _unknown_key_scene(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(f'[mesh]\npath = "{CYLINDER}"\n\n[camera]\nwidht = 64\n')
    return str(p), ("bad.toml", "widht")


def _missing_bump_scene(tmp_path):
    # Parses fine; fails inside render, when the height map is loaded.
    p = tmp_path / "nobump.toml"
    p.write_text(f'[mesh]\npath = "{CYLINDER}"\n\n[bump]\npath = "missing.png"\n\n'
                 '[camera]\nwidth = 16\nheight = 16\n\n[render]\nmethod = "blinn"\n')
    return str(p), ("missing.png",)


ERROR_CASES = {
    "missing scene": lambda t: (["render", str(t / "nope.toml")], ("nope.toml", "no such file")),
    "missing mesh": lambda t: (["render", str(t / "nope.obj")], ("nope.obj", "no such file")),
    "unknown key": lambda t: (lambda p, n: (["render", p], n))(*_unknown_key_scene(t)),
    "missing bump at render": lambda t: (lambda p, n: (["render", p], n))(*_missing_bump_scene(t)),
    "size 0x10": lambda t: (["render", CYLINDER, "--method", "blinn", "--size", "0x10"], ("--size", "0x10")),
    "light 0,0,0": lambda t: (["render", CYLINDER, "--method", "blinn", "--light", "0,0,0"], ("--light", "zero")),
    "light a,b": lambda t: (["render", CYLINDER, "--light", "a,b"], ("--light", "a,b")),
    "samples 17": lambda t: (["render", CYLINDER, "--samples", "17"], ("--samples", "17")),
    "shift 0": lambda t: (["render", CYLINDER, "--shift", "0"], ("--shift",)),
    "size and width": lambda t: (["render", CYLINDER, "--size", "8x8", "--width", "8"], ("--size",)),
}


@pytest.mark.parametrize("existing", [False, True], ids=["no-output", "existing-output"])
@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_render_errors(case, existing, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv, needles = ERROR_CASES[case](tmp_path)
    out = tmp_path / "out.png"
    old = b"not a png, must survive"
    if existing:
        out.write_bytes(old)
    rc = main(argv + ["-o", str(out), "--float", str(tmp_path / "out.npy")])
    assert rc == 2
    assert_one_line_error(capsys.readouterr().err, *needles)
    if existing:
        assert out.read_bytes() == old
    else:
        assert not out.exists()
    assert not (tmp_path / "out.npy").exists()
    assert not (tmp_path / "clbump.png").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


@pytest.mark.parametrize("output, float_output, needles", [
    ("x.jpg", None, ("-o/--output", "writes a PNG", "'x.jpg'", "name it *.png")),
    ("x.npy", None, ("-o/--output", "use --float for a .npy")),
    ("x", None, ("-o/--output", "'x'")),
    ("x.PNG", "y.txt", ("--float", "'y.txt'", "name it *.npy")),
])
def test_outputs_must_be_named_for_what_they_hold(tmp_path, monkeypatch, capsys, output, float_output, needles):
    """-o writes a PNG and --float a .npy: a name that says otherwise is a usage error, before
    anything is rendered or written."""
    monkeypatch.chdir(tmp_path)
    argv = ["render", "--size", "8x8", "-o", output] + ([] if float_output is None else ["--float", float_output])
    assert main(argv) == 2
    assert_one_line_error(capsys.readouterr().err, *needles)
    assert list(tmp_path.iterdir()) == []


def test_compare_shape_mismatch(tmp_path, capsys):
    save_npy(tmp_path / "a.npy", np.zeros((10, 12)))
    save_npy(tmp_path / "b.npy", np.zeros((12, 10)))
    rc = main(["compare", str(tmp_path / "a.npy"), str(tmp_path / "b.npy")])
    captured = capsys.readouterr()
    assert rc == 2 and captured.out == ""
    assert_one_line_error(captured.err, "a.npy", "b.npy", "12x10", "10x12")


def test_compare_missing_file(tmp_path, capsys):
    save_npy(tmp_path / "a.npy", np.zeros((4, 4)))
    assert main(["compare", str(tmp_path / "a.npy"), str(tmp_path / "gone.png")]) == 2
    assert_one_line_error(capsys.readouterr().err, "gone.png", "no such file")


def test_no_command_is_an_error(capsys):
    assert main([]) == 2
    assert_one_line_error(capsys.readouterr().err, "command")


def test_python_dash_m_error_exit_code(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "clbump", "render", "missing.toml", "-o", "out.png"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2, proc
    assert_one_line_error(proc.stderr, "missing.toml", "no such file")
    assert not (tmp_path / "out.png").exists()


def test_python_dash_m_render_flushes_its_output_before_it_exits(tmp_path):
    """``python -m clbump`` ends with os._exit once main() returns (cli.run): stdout, a pipe
    here and so block-buffered, still holds every line, and the image is whole; the same
    image as main() in this process renders."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # (which would flush every line)
    proc = subprocess.run([sys.executable, "-m", "clbump", "render", "--size", "48x32", "-o", "out.png"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=600,
                          env=dict(env, CLBUMP_COMPILE_AHEAD="0"))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("rendering scene") and lines[-1] == "wrote out.png", lines
    assert main(["render", "--size", "48x32", "-o", str(tmp_path / "here.png")]) == 0
    image = load_image(tmp_path / "out.png")
    assert image.shape == (32, 48) and np.array_equal(image, load_image(tmp_path / "here.png"))


def test_python_dash_m_bad_option(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "clbump", "render", CYLINDER, "--size", "0x5"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc
    assert_one_line_error(proc.stderr, "--size")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- image files

def test_load_image_bit_depths_and_rgb(tmp_path):
    g16 = (np.arange(12 * 10, dtype=np.uint16).reshape(12, 10) * 500)
    Image.fromarray(g16).save(tmp_path / "g16.png")
    np.testing.assert_allclose(load_image(tmp_path / "g16.png"), g16 / 65535.0, rtol=0, atol=1e-15)
    g8 = (np.arange(12 * 10) % 256).astype(np.uint8).reshape(12, 10)
    Image.fromarray(g8, mode="L").save(tmp_path / "g8.png")
    np.testing.assert_array_equal(load_image(tmp_path / "g8.png"), g8 / 255.0)
    rgba = np.random.default_rng(3).integers(0, 256, (6, 7, 4), dtype=np.uint8)
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "c.png")
    with Image.open(tmp_path / "c.png") as img:
        expected = image_to_height(img)
    lum = load_image(tmp_path / "c.png")
    assert lum.dtype == np.float64 and lum.shape == (6, 7)
    np.testing.assert_array_equal(lum, expected)
    np.testing.assert_allclose(lum, rgba[..., :3] / 255.0 @ [0.2126, 0.7152, 0.0722], atol=1e-12)


def test_save_and_load_round_trip(tmp_path):
    f = np.array([[0.0, 0.5, 1.0, 1.7], [-0.3, 0.25, 0.75, 1 / 255.0]], dtype=np.float32)
    save_npy(tmp_path / "f.npy", f)
    back = np.load(tmp_path / "f.npy")
    assert back.dtype == np.float32 and back.shape == (2, 4)
    np.testing.assert_array_equal(back, f)
    np.testing.assert_array_equal(load_image(tmp_path / "f.npy"), f.astype(np.float64))
    save_png(tmp_path / "f.png", f)
    np.testing.assert_array_equal(read_png(tmp_path / "f.png"), [[0, 128, 255, 255], [0, 64, 191, 1]])


@pytest.mark.parametrize("content, problem", [
    (np.array([[0.0, np.nan]]), "NaN"),
    (np.zeros((2, 3, 1)), "2-D"),
    (np.array([["a", "b"]]), "dtype"),
])
def test_load_image_rejects_bad_npy(tmp_path, content, problem):
    np.save(tmp_path / "bad.npy", content)
    with pytest.raises(InputError, match=problem) as info:
        load_image(tmp_path / "bad.npy")
    assert info.value.path.endswith("bad.npy")


def test_load_image_rejects_non_image(tmp_path):
    (tmp_path / "x.png").write_text("hello")
    with pytest.raises(InputError, match="cannot be read"):
        load_image(tmp_path / "x.png")


def test_load_image_reads_a_float_tiff_as_its_values(tmp_path):
    """compare reads a float TIFF as its values, as it reads a .npy: nothing clipped, so a
    comparison sees a value outside [0, 1]; NaN in one is refused, naming the file."""
    f = np.array([[0.0, 0.5], [1.25, -0.5]], dtype=np.float32)
    Image.fromarray(f, mode="F").save(tmp_path / "f.tif")
    np.testing.assert_array_equal(load_image(tmp_path / "f.tif"), f)
    Image.fromarray(np.full((2, 2), np.nan, np.float32), mode="F").save(tmp_path / "nan.tif")
    with pytest.raises(InputError, match="NaN or Inf") as info:
        load_image(tmp_path / "nan.tif")
    assert info.value.path == str(tmp_path / "nan.tif")


def test_save_is_atomic(tmp_path, monkeypatch):
    target = tmp_path / "keep.png"
    target.write_bytes(b"old")

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(InputError, match="keep.png"):
        save_png(target, np.zeros((4, 4)))
    monkeypatch.undo()
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.png"]  # no temporary left behind
    with pytest.raises(InputError, match="NaN"):
        save_png(target, np.full((2, 2), np.nan))
    with pytest.raises(InputError, match="does not exist"):
        save_npy(tmp_path / "no" / "x.npy", np.zeros((2, 2)))
    assert target.read_bytes() == b"old"
    save_png(target, np.ones((3, 2)))
    np.testing.assert_array_equal(read_png(target), np.full((3, 2), 255))


def test_separate_passes_flag_times_each_pass(tmp_path, capsys):
    from clbump.cli import main

    out = tmp_path / "sep.png"
    assert main(["render", "--size", "32x32", "--separate-passes", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "pass1 height" in text and "pass2 shifted" in text and "pass3 diffuse" in text
    fused = tmp_path / "fused.png"
    assert main(["render", "--size", "32x32", "-o", str(fused)]) == 0
    assert "passes (fused)" in capsys.readouterr().out
    assert out.read_bytes() == fused.read_bytes()
