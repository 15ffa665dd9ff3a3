"""Images written into the host's arrays (runtime.images_in_host_memory).

Where the device's memory is the host's (PoCL on a CPU), the shading kernels write a frame's
image into the numpy array that ``render`` returns, and no readback runs. That must give the
same bits as the image's own buffer copied back, for every method and build, in full and in
light-only frames; where a device kept such a buffer elsewhere, the first frame's check must
notice, and the frame come back right all the same."""

from __future__ import annotations

import numpy as np
import pytest

import clbump
from clbump import runtime
from clbump.render import ImagePool, aligned_empty
from conftest import make_scene


def test_only_pocl_on_a_cpu_with_host_memory_writes_host_arrays():
    pocl = "Portable Computing Language"
    assert runtime.images_in_host_memory(pocl, cpu=True, unified=True)
    assert not runtime.images_in_host_memory("Oclgrind", cpu=True, unified=True)
    assert not runtime.images_in_host_memory(pocl, cpu=False, unified=True)  # a PoCL GPU driver
    assert not runtime.images_in_host_memory(pocl, cpu=True, unified=False)
    assert not runtime.images_in_host_memory(pocl, cpu=True, unified=True, env="0")
    assert runtime.images_in_host_memory("Other", cpu=False, unified=False, env="1")
    assert runtime.images_in_host_memory(pocl, cpu=True, unified=True, env="yes")  # not an override


def test_arrays_are_aligned_for_host_buffers(renderer):
    rt = renderer.rt
    assert rt.base_align >= 16 and rt.base_align & (rt.base_align - 1) == 0
    for shape in ((1, 1), (3, 5), (64, 64), (1024, 1024)):
        a = aligned_empty(shape, rt.base_align)
        assert a.shape == shape and a.dtype == np.float32 and a.flags.c_contiguous
        assert a.ctypes.data % rt.base_align == 0
    pool = ImagePool(min_bytes=0, align=rt.base_align)
    assert all(pool.take(7, 9).ctypes.data % rt.base_align == 0 for _ in range(3))
    off = np.empty(65, dtype=np.float32)[1:]  # 4 bytes past an aligned start at best
    with pytest.raises(ValueError, match="aligned"):
        rt.host_buffer(off)
    with pytest.raises(ValueError, match="C-contiguous"):
        rt.host_buffer(aligned_empty((8, 8), rt.base_align)[:, ::2])


SCENES = [
    ("cylinder.obj", "bricks.png", (67, 45), "blinn", {}),
    ("sphere.obj", "dimples.png", (40, 33), "emboss", {"bump": {"wrap": "clamp"}}),
    ("torus.obj", "bricks.png", (64, 64), "normalmap", {"camera": {"eye": [0.0, 3.0, 3.0]}}),
    ("torus.obj", "bricks.png", (48, 40), "emboss", {"camera": {"eye": [0.0, 3.0, 3.0]}}),
    ("plane.obj", "bricks.png", (29, 64), "blinn", {"render": {"samples": 2}}),  # copied: two samples
]


@pytest.mark.parametrize("lanes", [None, 1, "gather"])
@pytest.mark.parametrize("mesh, bump, size, method, tables", SCENES)
def test_images_written_in_place_have_the_copied_bits(renderer, monkeypatch, mesh, bump, size, method, tables,
                                                      lanes):
    if not renderer.rt.host_images:
        pytest.skip(f"this device's kernels do not write host arrays ({renderer.rt.describe()})")
    scene = make_scene(mesh, bump, size=size, method=method, **tables)
    lights = [scene.light.to_light, (-1.0, 0.5, 0.2), (0.3, 1.0, 0.4)]
    in_place = clbump.Renderer(renderer.rt, lanes=lanes)
    copied = clbump.Renderer(renderer.rt, lanes=lanes)
    for to_light in lights:  # the first a full frame, the others light-only (one sample)
        lit = scene.with_(to_light=to_light)
        a, rep_a = in_place.render(lit)
        with monkeypatch.context() as m:
            m.setattr(renderer.rt, "host_images", False)
            b, rep_b = copied.render(lit)
        assert a.shape == (size[1], size[0]) and np.isfinite(a).all()
        assert a.tobytes() == b.tobytes(), (mesh, method, lanes, to_light)
        assert rep_a.reused_visibility == rep_b.reused_visibility
        assert rep_a.image_in_place == (scene.samples == 1) and not rep_b.image_in_place
        # no image readback where it was written in place (one sample a pixel)
        assert ("readback" in rep_a.stage_ms) == (not rep_a.reused_visibility or scene.samples > 1)
    assert in_place._host_images_checked == (scene.samples == 1)


def test_a_device_that_keeps_host_buffers_elsewhere_is_noticed(renderer, monkeypatch):
    """The first frame written in place starts unwritten: a device whose stores did not reach
    the array (here a buffer of its own in place of the array's) leaves it so; the renderer
    then copies images back, and returns the right one for that frame too."""
    if not renderer.rt.host_images:
        pytest.skip(f"this device's kernels do not write host arrays ({renderer.rt.describe()})")
    scene = make_scene("torus.obj", "bricks.png", size=(40, 32), method="emboss", camera={"eye": [0, 3, 3]})
    want, _ = clbump.Renderer(renderer.rt).render(scene)
    monkeypatch.setattr(renderer.rt, "host_buffer", lambda array: renderer.rt.buffer(array.nbytes))
    monkeypatch.setattr(renderer.rt, "host_images", True)
    r = clbump.Renderer(renderer.rt)
    got, rep = r.render(scene)
    assert not renderer.rt.host_images and got.tobytes() == want.tobytes()
    assert "readback" in rep.stage_ms
    lit = scene.with_(to_light=(0.3, 1.0, 0.4))
    again, _ = r.render(lit)
    assert again.tobytes() == clbump.Renderer(renderer.rt).render(lit)[0].tobytes()
