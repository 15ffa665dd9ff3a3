"""Bad input: a clear one-line error naming the file and the problem, exit code 2, no traceback,
and no output file created or overwritten (in process through ``clbump.cli.main`` and, for a
few, through ``python -m clbump``). Also the memory guard (``clbump.memory``) and the checks
``clbump.mesh.Mesh`` makes of arrays given to it directly.

What trimesh (``process=False``) does with malformed OBJ files, and so why clbump.mesh checks
the OBJ text itself: it silently accepts a face index 0; silently drops faces with fewer than
three corners; silently drops every normal when one ``vn`` index is out of range, and every UV
when one ``vt`` index is; reads a ``v`` line with two numbers as 2-D vertices (which a reshape
would scramble); raises IndexError for ``v`` indices out of range and odd errors (a missing
``charset_normalizer``) for random bytes. None of those may become a picture.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

import clbump
from clbump import memory, pipeline
from clbump.cli import main
from clbump.scene import Bump
from clbump.errors import InputError
from clbump.mesh import Mesh
from conftest import make_scene

MESHES = os.path.dirname(clbump.default_scene_path())
CYLINDER = os.path.join(MESHES, "cylinder.obj")
BRICKS = os.path.join(MESHES, "bricks.png")

TRIANGLE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
QUAD = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\n"


# ---------------------------------------------------------------- helpers

def assert_one_line_error(err: str, *needles: str):
    assert "Traceback" not in err, err
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1, err
    assert lines[0].startswith("clbump: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, err)


def write(path, text: str | bytes):
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return str(path)


def scene_file(tmp_path, body: str, name: str = "scene.toml", mesh: str = CYLINDER) -> str:
    """A scene TOML whose [mesh] table is given (unless the body has its own)."""
    text = body if "[mesh]" in body else f'[mesh]\npath = "{mesh}"\n\n{body}'
    return write(tmp_path / name, text)


def png(path, array, mode=None):
    Image.fromarray(array, mode=mode).save(path)
    return str(path)


def tiff(path, array, mode):
    Image.fromarray(array, mode=mode).save(path)
    return str(path)


def truncated_png(path):
    png(path, (np.arange(64 * 64) % 251).astype(np.uint8).reshape(64, 64))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return str(path)


def obj(tmp_path, name, text):
    return write(tmp_path / name, text)


# Each case: tmp_path -> (argv after "render", needles the error line must hold). The file
# at fault is always among the needles (its path).
def _mesh_case(name, text, *problem, bump=False):
    def make(t):
        p = obj(t, name, text)
        return [p, "--method", "blinn", "--size", "16x16"] + (["--bump", BRICKS] if bump else []), (p, *problem)
    return make


def _bump_case(make_file, *problem):
    def make(t):
        p = make_file(t)
        return [CYLINDER, "--bump", p, "--method", "blinn", "--size", "16x16"], (p, *problem)
    return make


def _scene_case(body, *problem):
    def make(t):
        p = scene_file(t, body)
        return [p, "--size", "16x16"] if "width" not in body and "[camera]" not in body else [p], (p, *problem)
    return make


def _random_bytes(t):
    p = t / "noise.obj"
    p.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    return [str(p), "--size", "16x16"], (str(p), "binary data")


def _folder_mesh(t):
    (t / "folder.obj").mkdir()
    return [str(t / "folder.obj")], (str(t / "folder.obj"), "folder")


def _txt_mesh(t):
    p = write(t / "notes.txt", "these are notes, not a mesh\n")
    return [p], (p, "cannot be read as a mesh")


def _scene_missing_mesh(t):
    p = scene_file(t, '[camera]\nwidth = 16\nheight = 16\n', mesh="gone.obj")
    return [p], ("gone.obj", "no such file")


def _scene_bad_mesh(t):
    obj(t, "nouv.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    p = scene_file(t, f'[bump]\npath = "{BRICKS}"\n[camera]\nwidth = 16\nheight = 16\n', mesh="nouv.obj")
    return [p], ("nouv.obj", "mesh has no texture coordinates; bump mapping needs UVs")


def _no_uvs_but_an_mtl_bump(t):
    write(t / "m.mtl", f"newmtl a\nmap_Bump {BRICKS}\n")
    p = obj(t, "nouv_mtl.obj", "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl a\nf 1 2 3\n")
    return [p, "--size", "16x16"], (p, "mesh has no texture coordinates; bump mapping needs UVs")


def _all_uv_degenerate(t):
    p = obj(t, "palette.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0.3 0.3\nf 1/1 2/1 3/1\n")
    return [p, "--bump", BRICKS, "--method", "blinn", "--size", "16x16"], (p, "zero UV area")


def _gltf_node_flattened(t):
    """A glTF whose one node scales its mesh to nothing along y: its normals have no inverse
    transpose to follow (a scene file's singular mesh.transform is refused alike)."""
    import trimesh

    from clbump import shapes

    torus = shapes.torus(segments=8, rings=4)
    geom = trimesh.Trimesh(torus.positions, torus.faces, vertex_normals=torus.normals, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=torus.uvs))
    scene = trimesh.Scene()
    scene.add_geometry(geom, node_name="flat", transform=np.diag([1.0, 0.0, 1.0, 1.0]))
    p = str(t / "flat.glb")
    scene.export(p)
    return [p, "--size", "16x16"], (p, "scene node 'flat' has a singular transform")


def _uvs_too_dense_for_emboss(t):
    """A quad whose UVs repeat the map 1e40 times across it: emboss's shift of a mean texel
    is below float32's range (blinn and normalmap render it)."""
    p = obj(t, "dense.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1e40 0\nvt 0 1e40\nvt 1e40 1e40\n"
                            "f 1/1 2/2 4/4\nf 1/1 4/4 3/3\n")
    return [p, "--bump", BRICKS, "--method", "emboss", "--size", "16x16"], (p, "mean texel", "too short for float32")


def _folder_scene(t):
    (t / "dir.toml").mkdir()
    return [str(t / "dir.toml")], ("dir.toml", "folder")


def _not_utf8_scene(t):
    p = write(t / "latin.toml", b'[mesh]\npath = "caf\xe9.obj"\n')
    return [p], (p, "TOML")


MESH_CASES = {
    "missing": lambda t: ([str(t / "nope.obj")], (str(t / "nope.obj"), "no such file")),
    "folder": _folder_mesh,
    "random bytes": _random_bytes,
    "text file .obj": _mesh_case("hello.obj", "hello world\nthis is not a mesh\n", "holds no triangles"),
    "text file .txt": _txt_mesh,
    "empty file": _mesh_case("empty.obj", "", "holds no triangles"),
    "vertices only": _mesh_case("points.obj", TRIANGLE, "holds no triangles"),
    "no texture coordinates, with a bump map": _mesh_case("nouv.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
                                                          "mesh has no texture coordinates; bump mapping needs UVs",
                                                          bump=True),
    "no texture coordinates, a bump map in its MTL": _no_uvs_but_an_mtl_bump,
    "some texture coordinates, with a bump map": _mesh_case("mixed.obj", TRIANGLE + "f 1/1 2/2 3/3\nf 1/1 3 2/2\n",
                                                            "only 5 of 6 face corners have texture coordinates",
                                                            bump=True),
    "NaN coordinate": _mesh_case("nan.obj", TRIANGLE.replace("v 1 0 0", "v 1 nan 0") + "f 1/1 2/2 3/3\n",
                                 "NaN or Inf"),
    "Inf coordinate": _mesh_case("inf.obj", TRIANGLE.replace("v 1 0 0", "v 1 0 inf") + "f 1/1 2/2 3/3\n",
                                 "NaN or Inf"),
    "overflowing coordinate": _mesh_case("big.obj", TRIANGLE.replace("v 1 0 0", "v 1e400 0 0") +
                                         "f 1/1 2/2 3/3\n", "NaN or Inf"),
    "NaN texture coordinate": _mesh_case("nanuv.obj", TRIANGLE.replace("vt 1 0", "vt nan 0") + "f 1/1 2/2 3/3\n",
                                         "texture coordinates contain NaN"),
    "NaN normal": _mesh_case("nanvn.obj", TRIANGLE + "vn 0 nan 1\nf 1/1/1 2/2/1 3/3/1\n", "normals contain NaN"),
    "vertex index out of range": _mesh_case("oor.obj", QUAD + "f 1/1 2/2 3/3\nf 2/2 4/4 7/3\n",
                                            "line 10", "vertex index 7 is out of range", "4 'v' lines"),
    "negative index out of range": _mesh_case("neg.obj", TRIANGLE + "f -5/1 2/2 3/3\n", "vertex index -5"),
    "vertex index 0": _mesh_case("zero.obj", TRIANGLE + "f 0/1 2/2 3/3\n", "index 0", "start at 1"),
    "uv index out of range": _mesh_case("oorvt.obj", TRIANGLE + "f 1/1 2/2 3/9\n",
                                        "texture coordinate index 9 is out of range"),
    "normal index out of range": _mesh_case("oorvn.obj", TRIANGLE + "vn 0 0 1\nf 1/1/1 2/2/1 3/3/5\n",
                                            "normal index 5 is out of range"),
    "face with two corners": _mesh_case("short.obj", QUAD + "f 1/1 2/2 3/3\nf 2/2 4/4\nf 2/2 4/4 3/3\n",
                                        "line 10", "at least 3 corners, got 2"),
    "2-D vertex": _mesh_case("flat.obj", QUAD.replace("v 1 0 0", "v 1 0") + "f 1/1 2/2 3/3\n",
                             "line 2", "'v' needs 3 numbers"),
    "1-D texture coordinate": _mesh_case("vt1.obj", TRIANGLE.replace("vt 1 0", "vt 1") + "f 1/1 2/2 3/3\n",
                                         "'vt' needs 2 numbers"),
    "not a number": _mesh_case("badnum.obj", TRIANGLE.replace("v 1 0 0", "v 1 x 0") + "f 1/1 2/2 3/3\n",
                               "line 2", "'x' is not a number"),
    "not an index": _mesh_case("badidx.obj", TRIANGLE + "f 1/1 2/2 3/3\nf a b c\n", "line 8",
                               "'a' is not a valid index"),
    "all UVs on one point, with a bump map": _all_uv_degenerate,
    "UVs too dense for emboss's shift": _uvs_too_dense_for_emboss,
    "a glTF node's singular transform": _gltf_node_flattened,
    "bump scale a million times the mesh": lambda t: ([CYLINDER, "--bump", BRICKS, "--scale", "1e9"],
                                                      (CYLINDER, "bump scale 1e+09", "bounding radius")),
    "emboss shift below 0.001 texels": lambda t: ([CYLINDER, "--bump", BRICKS, "--shift", "1e-4"],
                                                  ("--shift", "at least 0.001 texels", "1e-4")),
    "scene names a missing mesh": _scene_missing_mesh,
    "scene with a bump names a mesh without UVs": _scene_bad_mesh,
}

BUMP_CASES = {
    "missing height map": _bump_case(lambda t: str(t / "gone.png"), "no such file"),
    "folder as height map": _bump_case(lambda t: (os.mkdir(t / "h.png"), str(t / "h.png"))[1], "folder"),
    "zero-byte PNG": _bump_case(lambda t: write(t / "empty.png", b""), "empty file"),
    "truncated PNG": _bump_case(lambda t: truncated_png(t / "cut.png"), "truncated"),
    "text file as PNG": _bump_case(lambda t: write(t / "text.png", "not an image"), "cannot be read as an image"),
    "float heights past 1": _bump_case(lambda t: tiff(t / "metres.tif", np.linspace(0, 120, 64, dtype=np.float32)
                                                      .reshape(8, 8), "F"), "heights run from 0 to 120",
                                       "32-bit float", "[0, 1]"),
    "negative float heights": _bump_case(lambda t: tiff(t / "neg.tif", np.linspace(-0.5, 0.5, 64, dtype=np.float32)
                                                        .reshape(8, 8), "F"), "from -0.5 to 0.5", "[0, 1]"),
    "32-bit heights past 16 bits": _bump_case(lambda t: tiff(t / "i32.tif", np.arange(64, dtype=np.int32)
                                                             .reshape(8, 8) * 100000, "I"),
                                              "32-bit integer", "value / 65535", "[0, 1]"),
    "NaN in a float height map": _bump_case(lambda t: tiff(t / "nan.tif", np.full((8, 8), np.nan, np.float32), "F"),
                                            "NaN or Inf"),
}

SCENE_CASES = {
    "not TOML": _scene_case("[camera\nwidth = 16\n", "not valid TOML"),
    "not UTF-8": _not_utf8_scene,
    "folder": _folder_scene,
    "unknown key": _scene_case("[camera]\nwidht = 64\n", "unknown key 'widht'"),
    "unknown table": _scene_case("[lights]\ntype = \"point\"\n", "unknown table [lights]"),
    "mesh without path": _scene_case("[mesh]\ntransform = []\n", "[mesh] path is required"),
    "bump without path": _scene_case("[bump]\nscale = 0.1\n", "[bump] needs a path"),
    "wrong type: width string": _scene_case('[camera]\nwidth = "64"\nheight = 16\n', "camera.width must be an integer"),
    "wrong type: fov string": _scene_case('[camera]\nfov_y = "wide"\n', "camera.fov_y must be a number"),
    "wrong type: eye of two": _scene_case("[camera]\neye = [0.0, 4.0]\n", "camera.eye must be a list of 3"),
    "wrong type: albedo bool": _scene_case("[material]\nalbedo = true\n", "material.albedo must be a number"),
    "wrong type: table as key": _scene_case("[camera]\neye = { x = 1 }\n", "camera.eye must be a list"),
    "NaN value": _scene_case("[camera]\nfov_y = nan\n", "camera.fov_y must be a finite number"),
    "fov 0": _scene_case("[camera]\nfov_y = 0.0\n", "camera.fov_y", "between 0 and 180"),
    "fov 180": _scene_case("[camera]\nfov_y = 180\n", "camera.fov_y", "between 0 and 180"),
    "width 0": _scene_case("[camera]\nwidth = 0\nheight = 16\n", "camera.width", "between 1 and"),
    "width 100000": _scene_case("[camera]\nwidth = 100000\nheight = 16\n", "camera.width", "100000"),
    "height negative": _scene_case("[camera]\nwidth = 16\nheight = -4\n", "camera.height"),
    "eye equals target": _scene_case("[camera]\neye = [1.0, 2.0, 3.0]\ntarget = [1.0, 2.0, 3.0]\n",
                                     "camera.eye equals camera.target"),
    "up parallel to the view": _scene_case("[camera]\neye = [0.0, 0.0, 4.0]\nup = [0.0, 0.0, -2.0]\n",
                                           "camera.up", "parallel"),
    "up zero": _scene_case("[camera]\nup = [0.0, 0.0, 0.0]\n", "camera.up is zero"),
    "zero light direction": _scene_case("[light]\nto_light = [0.0, 0.0, 0.0]\n", "light.to_light", "zero"),
    "unknown light type": _scene_case('[light]\ntype = "spot"\n', "light.type"),
    "negative intensity": _scene_case("[light]\nintensity = -1.0\n", "light.intensity must be >= 0"),
    "negative albedo": _scene_case("[material]\nalbedo = -0.5\n", "material.albedo must be >= 0"),
    "negative ambient": _scene_case("[material]\nambient = -0.1\n", "material.ambient must be >= 0"),
    "background above 1": _scene_case("[render]\nbackground = 2.0\n", "render.background", "between 0 and 1"),
    "unknown method": _scene_case('[render]\nmethod = "phong"\n', "render.method", "phong"),
    "samples 0": _scene_case("[render]\nsamples = 0\n", "render.samples"),
    "shift 0": _scene_case("[render]\nshift = 0.0\n", "render.shift must be > 0"),
    "shift 1e-4": _scene_case("[render]\nshift = 1e-4\n", "render.shift must be at least 0.001", "got 0.0001"),
    "intensity past float32": _scene_case("[light]\nintensity = 1e300\n", "light.intensity must be at most",
                                          "float32", "1e+300"),
    "ambient past float32": _scene_case("[material]\nambient = 4e38\n", "material.ambient must be at most"),
    "albedo past float32": _scene_case("[material]\nalbedo = 1e39\n", "material.albedo must be at most"),
    "bump scale a million times the mesh": _scene_case(f'[mesh]\npath = "{CYLINDER}"\n[bump]\npath = "{BRICKS}"\n'
                                                       'scale = -3e7\n', "bump scale -3e+07", "float32"),
    "eye 1e40 times as far as the mesh is large": _scene_case(f'[mesh]\npath = "{CYLINDER}"\n[camera]\n'
                                                             'eye = [0.0, 1e40, 0.0]\nup = [0.0, 0.0, 1.0]\n',
                                                             "camera.eye is", "too far"),
    "field of view too narrow for float32": _scene_case(f'[mesh]\npath = "{CYLINDER}"\n[camera]\nfov_y = 1e-20\n',
                                                        "camera.fov_y 1e-20", "too narrow"),
    "unknown wrap": _scene_case(f'[bump]\npath = "{BRICKS}"\nwrap = "mirror"\n', "bump.wrap"),
    "singular transform": _scene_case(f'[mesh]\npath = "{CYLINDER}"\ntransform = [1,0,0,0, 0,0,0,0, 0,0,1,0, '
                                      '0,0,0,1]\n', "mesh.transform", "invertible"),
    "transform of 15 numbers": _scene_case(f'[mesh]\npath = "{CYLINDER}"\ntransform = [1,0,0,0, 0,1,0,0, 0,0,1,0, '
                                           '0,0,0]\n', "mesh.transform must be a list of 16"),
}

ALL_CASES = {**{f"mesh: {k}": v for k, v in MESH_CASES.items()},
             **{f"bump: {k}": v for k, v in BUMP_CASES.items()},
             **{f"scene: {k}": v for k, v in SCENE_CASES.items()}}


@pytest.mark.parametrize("existing", [False, True], ids=["no-output", "existing-output"])
@pytest.mark.parametrize("case", list(ALL_CASES))
def test_bad_input_is_one_clear_line_and_exit_2(case, existing, tmp_path, monkeypatch, capsys):
    work = tmp_path / "in"
    work.mkdir()
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    monkeypatch.chdir(out_dir)
    argv, needles = ALL_CASES[case](work)
    png_out, npy_out = out_dir / "out.png", out_dir / "out.npy"
    old = b"an earlier picture, must survive"
    if existing:
        png_out.write_bytes(old)
        npy_out.write_bytes(old)
    rc = main(["render", *argv, "-o", str(png_out), "--float", str(npy_out)])
    captured = capsys.readouterr()
    assert rc == 2, (case, captured)
    assert_one_line_error(captured.err, *needles)
    assert "rendering" not in captured.out  # refused before the render is announced, whichever check refused it
    if existing:
        assert png_out.read_bytes() == old and npy_out.read_bytes() == old
        assert sorted(p.name for p in out_dir.iterdir()) == ["out.npy", "out.png"]
    else:
        assert list(out_dir.iterdir()) == []  # nothing created, no temporary left behind


@pytest.mark.parametrize("case", ["mesh: random bytes", "mesh: no texture coordinates, with a bump map",
                                  "bump: truncated PNG",
                                  "scene: fov 180", "mesh: normal index out of range"])
def test_bad_input_through_python_dash_m(case, tmp_path):
    work = tmp_path / "in"
    work.mkdir()
    argv, needles = ALL_CASES[case](work)
    out = tmp_path / "out.png"
    out.write_bytes(b"old")
    proc = subprocess.run([sys.executable, "-m", "clbump", "render", *argv, "-o", str(out)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc
    assert_one_line_error(proc.stderr, *needles)
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out.png"]


def test_unreadable_file_is_reported(tmp_path, capsys):
    """A mesh the process may not read. Root reads any file whatever its mode, so there the
    unreadable file is simulated by a folder (covered above) and this test skips."""
    if os.geteuid() == 0:
        pytest.skip("running as root: chmod 000 does not stop root from reading a file")
    p = obj(tmp_path, "locked.obj", TRIANGLE + "f 1/1 2/2 3/3\n")
    os.chmod(p, 0)
    try:
        rc = main(["render", p, "-o", str(tmp_path / "o.png")])
    finally:
        os.chmod(p, 0o644)
    assert rc == 2
    assert_one_line_error(capsys.readouterr().err, p)
    assert not (tmp_path / "o.png").exists()


# ---------------------------------------------------------------- loaders, called directly

def test_load_mesh_accepts_what_is_valid(tmp_path):
    """The checks refuse nothing valid: negative (relative) indices, quads, CRLF line ends,
    vertex colours after x y z, a 'vt u v w', unused vertices, comments, indented lines."""
    cases = {
        "relative.obj": TRIANGLE + "f -3/-3 -2/-2 -1/-1\n",
        "quad.obj": QUAD + "f 1/1 2/2 4/4 3/3\n",
        "crlf.obj": (TRIANGLE + "f 1/1 2/2 3/3\n").replace("\n", "\r\n"),
        "colours.obj": TRIANGLE.replace("v 1 0 0", "v 1 0 0 0.5 0.5 0.5") + "f 1/1 2/2 3/3\n",
        "vt3.obj": TRIANGLE.replace("vt 1 0", "vt 1 0 0") + "f 1/1 2/2 3/3\n",
        "unused.obj": TRIANGLE + "v 5 5 5\nf 1/1 2/2 3/3\n",
        "comments.obj": "# a triangle\n" + TRIANGLE + "# the face\nf 1/1 2/2 3/3\n",
        "normals.obj": TRIANGLE + "vn 0 0 1\nf 1/1/1 2/2/1 3/3/1\n",
        "indented.obj": TRIANGLE + "  f 1/1 2/2 3/3\n",
    }
    for name, text in cases.items():
        m = clbump.load_mesh(obj(tmp_path, name, text))
        assert m.n_faces == (2 if name == "quad.obj" else 1), name
        assert np.all(np.isfinite(m.positions)) and m.uvs.shape == (m.n_vertices, 2)
        assert np.allclose(np.linalg.norm(m.normals, axis=1), 1.0)


def test_mesh_arrays_are_checked():
    p = np.zeros((3, 3)); p[1, 0] = p[2, 1] = 1.0
    n = np.tile([0.0, 0.0, 1.0], (3, 1))
    uv = p[:, :2].copy()
    Mesh(p, n, uv, [[0, 1, 2]])  # fine
    with pytest.raises(InputError, match="out of range"):
        Mesh(p, n, uv, [[0, 1, 3]], source="<arrays>")
    with pytest.raises(InputError, match="out of range"):
        Mesh(p, n, uv, [[0, -1, 2]])
    with pytest.raises(InputError, match="one of each per vertex"):
        Mesh(p, n[:2], uv, [[0, 1, 2]])
    for bad, what in ((p, "positions"), (uv, "texture"), (n, "normals")):
        a = bad.copy()
        a[0, 0] = np.nan
        arrays = {"positions": p, "texture": uv, "normals": n}
        arrays[what] = a
        with pytest.raises(InputError, match="NaN or Inf") as info:
            Mesh(arrays["positions"], arrays["normals"], arrays["texture"], [[0, 1, 2]], source="<made here>")
        assert info.value.path == "<made here>"
    with pytest.raises(ValueError):  # InputError is a ValueError: API callers can catch either
        Mesh(p, n, uv, [[0, 1, 5]])


def test_a_scene_from_python_and_numpy_values_is_the_scene_from_toml_values():
    """scene_from_dict takes what Python code would pass (a pathlib.Path, tuples and arrays for
    vectors, a 4 x 4 array for the transform, numpy scalars) as the TOML's str, lists and numbers;
    bools stay no numbers, and a vector of the wrong length is refused as before."""
    import pathlib

    plain = {"mesh": {"path": CYLINDER, "transform": [2.0, 0, 0, 0, 0, 2.0, 0, 0, 0, 0, 2.0, 1.0, 0, 0, 0, 1]},
             "camera": {"eye": [0.0, 1.0, 6.0], "width": 40, "height": 30, "fov_y": 35.0},
             "light": {"to_light": [1.0, 2.0, 3.0], "intensity": 0.5}, "render": {"normalize": True}}
    numpyish = {"mesh": {"path": pathlib.Path(CYLINDER), "transform": np.array(plain["mesh"]["transform"]).reshape(4, 4)},
                "camera": {"eye": (0.0, 1.0, 6.0), "width": np.int64(40), "height": np.int32(30),
                           "fov_y": np.float32(35.0)},
                "light": {"to_light": np.array([1, 2, 3]), "intensity": np.float64(0.5)},
                "render": {"normalize": np.True_}}
    a, b = clbump.scene_from_dict(plain, "/s.toml"), clbump.scene_from_dict(numpyish, "/s.toml")
    assert a == b and type(b.camera.width) is int and isinstance(b.mesh_path, str)
    for bad, words in (({"camera": {"width": True}}, "camera.width must be an integer"),
                       ({"camera": {"eye": np.array([0.0, 4.0])}}, "camera.eye must be a list of 3"),
                       ({"light": {"intensity": np.True_}}, "light.intensity must be a number")):
        with pytest.raises(InputError, match=words):
            clbump.scene_from_dict({"mesh": {"path": CYLINDER}, **bad}, "/s.toml")


@pytest.mark.parametrize("change, words", [
    ({"fov_y": 0.0}, "camera.fov_y must be between 0 and 180"),
    ({"width": 0}, "camera.width must be between 1 and 16384"),
    ({"height": 2.5}, "camera.height must be an integer"),
    ({"method": "phong"}, "render.method must be one of blinn, emboss, normalmap, got 'phong'"),
    ({"eye": (0.0, 0.0, 0.0)}, "camera.eye equals camera.target"),
    ({"to_light": [0, 0, 0]}, "light.to_light is the zero vector"),
    ({"samples": 17}, "render.samples must be between 1 and 16"),
    ({"albedo": float("nan")}, "material.albedo must be a finite number"),
    ({"transform": np.zeros((4, 4))}, "mesh.transform must be an invertible affine matrix"),
    ({"bump": "bricks.png"}, "bump must be a Bump or None"),
    ({"bump": Bump(BRICKS, float("inf"))}, "bump.scale must be a finite number"),
    ({"bump": Bump(BRICKS, 0.1, "mirror")}, "bump.wrap must be"),
])
def test_scene_with_checks_what_it_changes(change, words):
    """Scene.with_ checks the scene it makes as a scene file's values are checked: a field of
    view of 0 had divided by zero in the render, a width of 0 had failed in OpenCL, and an
    unknown method had been drawn as normalmap."""
    scene = make_scene("cylinder.obj", "bricks.png", size=(16, 16))
    with pytest.raises(InputError, match=re.escape(words)) as info:
        scene.with_(**change)
    assert info.value.path == scene.source


def test_scene_with_takes_pythons_spellings_as_a_scene_files(renderer):
    """with_ takes a value as scene_from_dict does (an array for a vector, numpy scalars, the
    transform's rows): the scene is the one a scene file with those values makes, and a
    renderer draws it twice alike (an array eye had broken the second frame's comparison)."""
    scene = make_scene("cylinder.obj", "bricks.png", size=(16, 16))
    changed = scene.with_(eye=np.array([0.0, 1.0, 5.0]), width=np.int64(24), to_light=np.array([0, 1, 1]),
                          transform=((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0.5), (0, 0, 0, 1)))
    data = {"mesh": {"path": CYLINDER, "transform": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0.5, 0, 0, 0, 1]},
            "bump": {"path": BRICKS}, "camera": {"eye": [0.0, 1.0, 5.0], "width": 24, "height": 16},
            "light": {"to_light": [0.0, 1.0, 1.0]}, "render": {"method": "blinn"}}
    assert changed == clbump.scene_from_dict(data, scene.source)
    a, _ = renderer.render(changed)
    b, _ = renderer.render(changed.with_(to_light=(0.0, 1.0, 1.0)))
    assert np.array_equal(a, b) and a.max() > 0


def test_every_scene_is_checked_however_it_is_made():
    """An emboss shift under 0.001 texels is refused in the words of the scene file's check and
    --shift's, however the Scene is made: by with_, by dataclasses.replace, by Scene(...). A
    Scene built directly holds its vectors as tuples (an array would not compare as one from
    frame to frame), its numbers as numbers."""
    import dataclasses

    from clbump.scene import Camera, Scene

    base = make_scene("cylinder.obj", "bricks.png", size=(16, 16), method="emboss")
    words = "render.shift must be at least 0.001 texels (float32 cannot resolve a shorter one), got 0.0001"
    for make in (lambda: base.with_(shift=1e-4), lambda: dataclasses.replace(base, shift=1e-4),
                 lambda: Scene(base.mesh_path, bump=base.bump, shift=1e-4, source=base.source)):
        with pytest.raises(InputError) as info:
            make()
        assert info.value.path == base.source and info.value.problem == words
    for camera, needle in ((Camera(eye=np.array([[0.0], [0.0], [4.0]])), "camera.eye must be a list of 3 finite numbers"),
                           (Camera(eye=[0.0, 4.0]), "camera.eye must be a list of 3 numbers"),
                           (Camera(eye="0 0 4"), "camera.eye must be a tuple of 3 numbers"),
                           (Camera(fov_y="wide"), "camera.fov_y must be a number"),
                           (Camera(width=0), "camera.width must be between 1 and 16384")):
        with pytest.raises(InputError, match=re.escape(needle)):
            Scene(base.mesh_path, camera=camera, source=base.source)
    with pytest.raises(InputError, match="render.method must be one of"):
        Scene(base.mesh_path, method="phong")
    assert Scene(base.mesh_path, camera=Camera(eye=(0, 0, 4)), source=base.source).camera.eye == (0, 0, 4)


def test_camera_light_bump_and_scene_take_python_s_spellings():
    """A Camera, Light, Bump or Scene built directly takes a list or an array for a vector and a
    pathlib.Path for a path, as scene_from_dict and with_ do, and holds them as a Scene from a
    file does: the same scene, equal to it and of the same hash (both had been refused)."""
    import pathlib

    from clbump.scene import Camera, Light, Scene

    base = make_scene("cylinder.obj", "bricks.png", size=(16, 16), method="emboss",
                      camera={"eye": [0.0, 1.0, 4.0]}, light={"to_light": [1.0, 2.0, 3.0]})
    made = Scene(pathlib.Path(base.mesh_path), bump=Bump(pathlib.Path(base.bump.path)),
                 camera=Camera(eye=np.array([0.0, 1.0, 4.0]), target=[0, 0, 0], width=16, height=16),
                 light=Light(to_light=np.array([1, 2, 3])), source=pathlib.Path(base.source))
    assert made == base and hash(made) == hash(base)
    assert isinstance(made.mesh_path, str) and isinstance(made.bump.path, str) and isinstance(made.source, str)
    assert made.camera.eye == (0.0, 1.0, 4.0) and isinstance(made.camera.target, tuple)


def test_a_height_array_outside_0_1_is_refused(renderer):
    """Heights are in [0, 1] (SCENE.md): an 8-bit image's array passed as it is (0-255) had drawn
    bumps 255 times as high; it is refused, saying what to divide by, and so is a float array
    past 1 or below 0. The same array divided is rendered."""
    scene = make_scene("cylinder.obj", "bricks.png", size=(16, 16))
    grey = np.arange(64, dtype=np.uint8).reshape(8, 8) * 4
    with pytest.raises(ValueError, match=r"\[0, 1\].*0 to 252 in a uint8 array: divide it by 255"):
        renderer.render(scene, height_map=grey)
    for bad in (np.full((4, 4), 1.5), np.full((4, 4), -0.25)):
        with pytest.raises(ValueError, match=r"must lie in \[0, 1\]"):
            renderer.render(scene, height_map=bad)
    image, _ = renderer.render(scene, height_map=grey / 255.0)
    assert np.isfinite(image).all() and image.max() > 0


def test_a_height_array_past_32_bit_indices_is_refused(renderer):
    """A height array whose padded texels would pass the kernels' int index (46,341 squared, made
    as a broadcast view: refused before it is copied) raises a ValueError that says so; one of
    46,334 squared would fit (not rendered here: 8.6 GB)."""
    scene = make_scene("cylinder.obj", "bricks.png", size=(16, 16))
    huge = np.broadcast_to(np.float32(0.5), (46341, 46341))
    with pytest.raises(ValueError, match="too large.*32 bits"):
        renderer.render(scene, height_map=huge)
    assert (46334 + 2 * pipeline.TEX_PAD) ** 2 <= pipeline.MAX_TEXTURE_TEXELS < (46335 + 2 * pipeline.TEX_PAD) ** 2


@pytest.mark.parametrize("mode", ["L", "I;16", "RGB", "RGBA", "P", "LA", "1"])
def test_height_maps_of_every_mode_load(tmp_path, mode):
    rng = np.random.default_rng(2)
    g = rng.integers(0, 256, (5, 7), dtype=np.uint8)
    if mode == "I;16":
        img = Image.fromarray(g.astype(np.uint16) * 257)
    elif mode in ("RGB", "RGBA"):
        img = Image.fromarray(np.dstack([g] * (3 if mode == "RGB" else 4)), mode=mode)
    elif mode == "LA":
        img = Image.fromarray(np.dstack([g, 255 - g]), mode="LA")
    else:
        img = Image.fromarray(g, mode="L").convert(mode)
    img.save(tmp_path / "h.png")
    h = clbump.load_height_map(str(tmp_path / "h.png"))
    assert h.shape == (5, 7) and h.dtype == np.float32
    assert np.all(np.isfinite(h)) and h.min() >= 0.0 and h.max() <= 1.0
    if mode in ("L", "I;16", "RGB", "RGBA", "LA"):  # grey: the same heights whatever the encoding
        np.testing.assert_allclose(h, g / 255.0, atol=1e-6)


def test_float_and_32_bit_height_maps_in_range_load_as_they_are(tmp_path):
    """A float TIFF with values in [0, 1] reads as those values, and a 32-bit integer one (what
    Pillow makes of a 16-bit grey PNG) as value / 65535; outside [0, 1] each is refused (the
    cases "float heights past 1" and "32-bit heights past 16 bits" above)."""
    f = np.random.default_rng(4).random((6, 5)).astype(np.float32)
    Image.fromarray(f, mode="F").save(tmp_path / "f.tif")
    np.testing.assert_array_equal(clbump.load_height_map(str(tmp_path / "f.tif")), f)
    i = np.random.default_rng(5).integers(0, 65536, (6, 5)).astype(np.int32)
    Image.fromarray(i, mode="I").save(tmp_path / "i.tif")
    np.testing.assert_array_equal(clbump.load_height_map(str(tmp_path / "i.tif")), (i / 65535.0).astype(np.float32))


# ---------------------------------------------------------------- memory

def _scene(width, height, samples=1, method="emboss", normalize=False):
    data = {"mesh": {"path": CYLINDER}, "bump": {"path": BRICKS},
            "camera": {"width": width, "height": height},
            "render": {"samples": samples, "method": method, "normalize": normalize}}
    return clbump.scene_from_dict(data, path=os.path.join(MESHES, "big.toml"))


def test_memory_estimate_follows_the_model():
    s = _scene(1000, 500)
    base = memory.estimate_render_bytes(s, 0, 0)
    tiles = 125 * 63 * memory.PER_TILE  # 8 x 8 tiles: counts, offsets, initial bins
    assert base == 1000 * 500 * (8 + 4 + 4 + 4) + tiles  # visibility, image, host image, accumulation
    assert memory.estimate_render_bytes(s.with_(method="blinn"), 0, 0) == 1000 * 500 * 16 + tiles
    assert memory.estimate_render_bytes(s.with_(samples=4), 0, 0) == base + 1000 * 500 * 4
    tri = memory.estimate_render_bytes(s, 0, 1000) - base
    vert = memory.estimate_render_bytes(s, 1000, 0) - base
    assert tri == 1000 * memory.PER_TRIANGLE and memory.PER_TRIANGLE >= 16 * (3 + pipeline.LOCAL_EDGE_FLOAT4S + 2)
    blinn_tri = memory.estimate_render_bytes(s.with_(method="blinn"), 0, 1000) - (1000 * 500 * 16 + tiles)
    assert blinn_tri == 1000 * (memory.PER_TRIANGLE + pipeline.CORNER_RECORD_BYTES)  # and its corner records
    assert vert == 1000 * memory.PER_VERTEX and memory.PER_VERTEX >= 100
    tex = memory.estimate_render_bytes(s, 0, 0, (320, 1024)) - base
    assert tex == 326 * 1030 * 4 + 320 * 1024 * 8
    # the normal map's slopes (normalmap) cost 8 bytes a padded texel more, emboss normalize's 1/|N'| 4
    nm = memory.estimate_render_bytes(s.with_(method="normalmap"), 0, 0, (320, 1024))
    assert nm - memory.estimate_render_bytes(s.with_(method="normalmap"), 0, 0) == tex + 326 * 1030 * 8
    inv = memory.estimate_render_bytes(s.with_(normalize=True), 0, 0, (320, 1024))
    assert inv - memory.estimate_render_bytes(s.with_(normalize=True), 0, 0) == tex + 326 * 1030 * 4
    # the example: 16384 x 16384, samples 16, a million triangles: gigabytes
    big = memory.estimate_render_bytes(_scene(16384, 16384, samples=16), 2**19, 2**20, (320, 1024))
    assert 5 * 2**30 < big < 8 * 2**30


def test_available_memory_is_read():
    avail = memory.available_bytes()
    assert avail is not None and 2**28 < avail < 2**50
    # an ordinary render fits
    assert memory.check_memory(_scene(512, 512), 585, 1024, (320, 1024)) < avail


def test_check_memory_refuses_naming_the_scene():
    s = _scene(16384, 16384, samples=16)
    with pytest.raises(InputError) as info:
        memory.check_memory(s, 2**19, 2**20, (320, 1024), available=4 * 2**30)
    assert info.value.path == s.source
    assert "16384x16384" in info.value.problem and "GiB" in info.value.problem
    assert memory.check_memory(_scene(64, 64), 100, 100, available=4 * 2**30) > 0


def test_cli_refuses_a_render_larger_than_memory_before_it_starts(tmp_path, monkeypatch, capsys):
    """16384 x 16384 with 16 samples, on a machine that has (so we pretend) 3 GiB left: the
    guard runs before the render, so this takes no time and writes nothing."""
    import time

    monkeypatch.setattr(memory, "available_bytes", lambda: 3 * 2**30)
    p = scene_file(tmp_path, f'[bump]\npath = "{BRICKS}"\n\n[render]\nsamples = 16\n', name="huge.toml")
    out = tmp_path / "o.png"
    t0 = time.perf_counter()
    rc = main(["render", p, "--size", "16384x16384", "-o", str(out)])
    elapsed = time.perf_counter() - t0
    captured = capsys.readouterr()
    assert rc == 2
    assert_one_line_error(captured.err, p, "16384x16384", "memory", "GiB")
    assert not out.exists() and "rendering" not in captured.out
    assert elapsed < 30
