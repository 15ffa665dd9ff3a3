"""normalmap against blinn: the one-pass tangent-space normal texture."""

from __future__ import annotations

import numpy as np
import pytest

import clbump
from clbump import pipeline, reference
from clbump.compare import compare_images
from conftest import make_scene


@pytest.mark.parametrize("texture", ["bricks.png", "dimples.png"])
def test_on_the_plane_normalmap_matches_blinn(renderer, texture):
    """Uniform parameterization: the mean |P_u|, |P_v| are every triangle's, and the map's
    slopes filter as Blinn's height differences do, so the images agree to float32 rounding
    (the issue asked <= 1e-2 mean; a map of unit normals, filtered then renormalised, was
    0.054 off at most on bricks)."""
    for light in ((1.0, 1.0, 1.0), (-0.7, 0.2, 0.6)):
        scene = make_scene("plane16.obj", texture, size=(256, 256), method="normalmap",
                           camera={"eye": [0.4, -0.3, 3.0]}, light={"to_light": list(light)})
        nm, report = renderer.render(scene)
        blinn, _ = renderer.render(scene.with_(method="blinn"))
        m = compare_images(nm, blinn)
        assert m["max_abs"] <= 1e-5, (texture, light, m)
        assert m["ssim"] >= 0.9999
        assert report.passes == ["normal map"]


@pytest.mark.parametrize("mesh", ["cylinder.obj", "sphere.obj", "torus.obj"])
def test_normalmap_is_close_to_blinn_on_curved_meshes(renderer, mesh):
    """Non-uniform |P_u|, |P_v| (the sphere's shrink toward the poles) is the method's error:
    the benchmark measured SSIM 0.9956-1.0000; here >= 0.99 and a bump that is really there."""
    scene = make_scene(mesh, "bricks.png", size=(192, 192), method="normalmap", camera={"eye": [0.5, 2.0, 3.5]})
    nm, _ = renderer.render(scene)
    blinn, _ = renderer.render(scene.with_(method="blinn"))
    flat, _ = renderer.render(scene.with_(bump=None, method="blinn"))
    assert compare_images(nm, blinn)["ssim"] >= 0.99
    assert np.abs(nm - flat).mean() > 5 * np.abs(nm - blinn).mean()


@pytest.mark.parametrize("wrap", ["repeat", "clamp"])
def test_derived_textures_hold_blinns_tangent_normal(renderer, wrap):
    """The normal map holds N' = (-F_u/|P_u|, -F_v/|P_v|, 1) by its slopes (N'.x, N'.y), and
    emboss normalize's texture 1/|N'|, texel for texel, pads included (the float64
    reference's values, to float32 rounding)."""
    scene = make_scene("torus.obj", "bricks.png", size=(16, 16), method="normalmap",
                       bump={"wrap": wrap, "scale": 0.05})
    r = clbump.Renderer(renderer.rt)
    r.render(scene)
    (dm,) = r._meshes.values()
    (tex,) = r._textures.values()
    h = clbump.load_height_map(scene.bump.path)
    N = reference.tangent_normals(h, clbump.load_mesh(scene.mesh_path), scene.bump.scale, wrap)
    pad = pipeline.TEX_PAD
    N = np.pad(N, ((pad, pad), (pad, pad), (0, 0)), mode="wrap" if wrap == "repeat" else "edge")
    for kind, want in (("normal_map", N[..., :2]), ("inverse_length", 1.0 / np.linalg.norm(N, axis=-1))):
        got = np.empty(want.shape, np.float32)
        renderer.rt.cl.enqueue_copy(renderer.rt.queue, got, pipeline.derived_map(renderer.rt, scene, dm, tex, kind),
                                    is_blocking=True)
        assert np.abs(got - want).max() <= 1e-5 * max(1.0, np.abs(want).max()), kind
    assert np.abs(N[..., :2]).max() > 1.0  # real slopes, not a flat map
