"""Height maps given as arrays: one upload per content, and the derived maps follow the array."""

from __future__ import annotations

import numpy as np

import clbump
from clbump import heightmaps
from conftest import make_scene


def test_alternating_height_arrays_give_each_its_own_normals(renderer):
    a = heightmaps.bricks(256, 128, rows=4, columns=4).astype(np.float32)
    b = heightmaps.dimples(256, 256).astype(np.float32)
    for method in ("normalmap", "emboss"):
        scene = make_scene("sphere.obj", "bricks.png", size=(32, 32), method=method, render={"normalize": True})
        ref_a, _ = clbump.Renderer(renderer.rt).render(scene, height_map=a)
        ref_b, _ = clbump.Renderer(renderer.rt).render(scene, height_map=b)
        assert np.abs(ref_a - ref_b).max() > 0.01
        r = clbump.Renderer(renderer.rt)
        for k in range(6):
            img, _ = r.render(scene, height_map=a if k % 2 == 0 else b)
            assert img.tobytes() == (ref_a if k % 2 == 0 else ref_b).tobytes(), (method, k)
        assert sum(1 for key in r._textures if key[0] == "<array>") <= 4


def test_an_array_changed_in_place_is_uploaded_again(renderer):
    h = heightmaps.dimples(128, 128).astype(np.float32)
    scene = make_scene("plane.obj", "bricks.png", size=(24, 24), method="blinn")
    r = clbump.Renderer(renderer.rt)
    first, _ = r.render(scene, height_map=h)
    h *= 0.25  # same object, new content
    second, _ = r.render(scene, height_map=h)
    fresh, _ = clbump.Renderer(renderer.rt).render(scene, height_map=h.copy())
    assert second.tobytes() == fresh.tobytes() and np.abs(first - second).max() > 0.0
