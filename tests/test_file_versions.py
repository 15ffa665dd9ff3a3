"""A scene's files changed between renders of one Renderer (render._upload_key, _changed).

A renderer uploads a mesh or height-map file once per version of it (modification time, size,
inode). A file it has seen is looked at again only once the frame's commands are enqueued, and
if it changed the frame is drawn again from the new file: either way a render's image is that of
the files as they are during the call, the same bits a renderer that never saw the old file gives.
"""

from __future__ import annotations

import importlib
import os
import shutil

import numpy as np
import pytest

import clbump
from clbump.errors import InputError
from conftest import fresh, make_scene, mesh_file

RENDER = importlib.import_module("clbump.render")  # the module (clbump.render is the function)


def lit(scene, i):
    return scene.with_(to_light=(np.cos(i), np.sin(i), 1.5))


@pytest.mark.parametrize("method", ["blinn", "emboss", "normalmap"])
def test_a_height_map_rewritten_between_renders_is_read_again(renderer, tmp_path, method):
    bump = str(tmp_path / "heights.png")
    shutil.copy(mesh_file("bricks.png"), bump)
    scene = make_scene("torus.obj", bump, size=(48, 40), method=method, camera={"eye": [0.0, 3.0, 3.0]})
    r = clbump.Renderer(renderer.rt)
    for i in range(3):  # light-only frames: the last ones take the file to be as it was
        before, _ = r.render(lit(scene, i))
    shutil.copy(mesh_file("dimples.png"), bump)
    after, rep = r.render(lit(scene, 2))
    assert after.tobytes() == fresh(renderer, lit(scene, 2)).tobytes()
    assert np.abs(after - before).max() > 0.05  # the new heights reached the image
    again, rep = r.render(lit(scene, 3))  # and stay: the new version is the one seen now
    assert again.tobytes() == fresh(renderer, lit(scene, 3)).tobytes() and rep.reused_visibility


def test_a_mesh_rewritten_between_renders_is_read_again(renderer, tmp_path):
    path = str(tmp_path / "mesh.obj")
    shutil.copy(mesh_file("torus.obj"), path)
    scene = make_scene(path, "bricks.png", size=(48, 40), method="emboss", camera={"eye": [0.0, 0.0, 4.0]})
    r = clbump.Renderer(renderer.rt)
    r.render(lit(scene, 0))
    before, rep0 = r.render(lit(scene, 1))
    shutil.copy(mesh_file("sphere.obj"), path)
    after, rep = r.render(lit(scene, 1))
    assert rep.triangles != rep0.triangles and not rep.reused_visibility
    assert after.tobytes() == fresh(renderer, lit(scene, 1)).tobytes()
    assert np.abs(after - before).max() > 0.05


def write_bmp(path, h):
    """An 8-bit grayscale BMP: uncompressed, so its size is its dimensions' alone."""
    from PIL import Image

    Image.fromarray(np.round(255 * np.asarray(h)).astype(np.uint8)).save(path, format="BMP")


def test_a_file_replaced_with_its_old_time_and_size_is_still_read_again(renderer, tmp_path):
    """A rename over the file changes its inode, whatever its time and size."""
    bump = str(tmp_path / "heights.bmp")
    rng = np.random.default_rng(3)
    write_bmp(bump, rng.random((32, 32)))
    scene = make_scene("plane.obj", bump, size=(32, 32), method="blinn", camera={"eye": [0.0, 0.0, 3.0]})
    r = clbump.Renderer(renderer.rt)
    r.render(lit(scene, 0))
    before, _ = r.render(lit(scene, 1))
    old = os.stat(bump)
    new = str(tmp_path / "new.bmp")
    write_bmp(new, rng.random((32, 32)))
    os.utime(new, ns=(old.st_atime_ns, old.st_mtime_ns))
    os.replace(new, bump)
    st = os.stat(bump)
    assert (st.st_mtime_ns, st.st_size) == (old.st_mtime_ns, old.st_size) and st.st_ino != old.st_ino
    after, _ = r.render(lit(scene, 1))
    assert after.tobytes() == fresh(renderer, lit(scene, 1)).tobytes()
    assert np.abs(after - before).max() > 0.01


def test_a_file_deleted_after_a_render_is_an_input_error(renderer, tmp_path):
    bump = str(tmp_path / "heights.png")
    shutil.copy(mesh_file("bricks.png"), bump)
    scene = make_scene("torus.obj", bump, size=(32, 32), method="emboss")
    r = clbump.Renderer(renderer.rt)
    r.render(lit(scene, 0))
    r.render(lit(scene, 1))
    os.remove(bump)
    with pytest.raises(InputError, match="heights.png"):
        r.render(lit(scene, 2))


def test_files_seen_before_are_looked_at_once_the_frame_is_enqueued(renderer, monkeypatch):
    """The point of the order: no stat call before a steady frame's first enqueue (each had cost
    the frame more than its own time there), one per file after it."""
    scene = make_scene("torus.obj", "bricks.png", size=(32, 32), method="emboss")
    r = clbump.Renderer(renderer.rt)
    r.render(lit(scene, 0))
    r.render(lit(scene, 1))
    calls = []
    stamp, enqueue = RENDER._file_stamp, r.rt.enqueue
    monkeypatch.setattr(RENDER, "_file_stamp", lambda path: calls.append(("stat", path)) or stamp(path))
    monkeypatch.setattr(r.rt, "enqueue", lambda *a: calls.append(("enqueue", None)) or enqueue(*a))
    image, _ = r.render(lit(scene, 2))
    assert calls[0][0] == "enqueue"
    assert sorted(p for what, p in calls if what == "stat") == sorted([scene.mesh_path, scene.bump.path])
    assert image.tobytes() == fresh(renderer, lit(scene, 2)).tobytes()


def test_an_old_version_of_a_file_is_not_kept_on_the_device(renderer, tmp_path):
    """A file rewritten again and again while a renderer runs (an editing loop) leaves one upload
    of it, not one per version; the same file under another transform is another upload, kept."""
    bump, path = str(tmp_path / "heights.png"), str(tmp_path / "mesh.obj")
    shutil.copy(mesh_file("torus.obj"), path)
    scene = make_scene(path, bump, size=(24, 24), method="emboss")
    moved = scene.with_(transform=((1, 0, 0, 0.1), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1)))
    r = clbump.Renderer(renderer.rt)
    for i, source in enumerate(["bricks.png", "dimples.png", "bricks.png", "dimples.png"]):
        shutil.copy(mesh_file(source), bump)
        shutil.copy(mesh_file("sphere.obj" if i % 2 else "torus.obj"), path)
        r.render(lit(scene, i))
        r.render(lit(moved, i))
        assert len(r._textures) == 1 and [k[0] for k in r._textures] == [bump]
        assert len(r._meshes) == 2 and {k[0] for k in r._meshes} == {path}
        assert r.render(lit(scene, i))[0].tobytes() == fresh(renderer, lit(scene, i)).tobytes()
