"""Property-based tests (hypothesis): random small meshes, cameras, lights and height maps.

For every example: the picture is finite and within [0, 1]; the counts add up; blinn
matches the float64 reference (max |diff| <= 1e-3 on pixels where both see the same
triangle, coverage differing on <= 0.5 % of the covered pixels); and rendering twice (the
same renderer, and a fresh one) gives the same bits.

The examples are derandomised (the same ones every run, so CI is repeatable) and few
(25 per test). ``HYPOTHESIS_PROFILE=explore`` runs 500 random ones instead.

What the generator avoids, and why (each is a measure-zero set where the contract itself is
discontinuous, so float32 and float64 may differ without either being wrong): vertex
normals that cancel when interpolated (the kernel falls back to the geometric normal, the
reference to a zero vector), UV triangles whose area is within a factor 1e3 of the
degenerate threshold (P_u, P_v jump to zero across it), and triangles seen within 3 degrees
of edge-on (their barycentrics are ill-conditioned in any precision). Exactly degenerate UV
triangles are generated on purpose.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import clbump
from clbump.geometry import UV_DET_EPS, triangle_derivatives
from clbump.mesh import Mesh
from conftest import compare_with_reference, make_scene

settings.register_profile("ci", max_examples=25, deadline=None, derandomize=True, database=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
settings.register_profile("explore", max_examples=500, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")

SIZE = (24, 20)


@st.composite
def meshes(draw):
    """A few random triangles in [-1, 1]^3, each with its own three vertices, random UVs (some
    exactly degenerate), and vertex normals within ~50 degrees of the triangle's own."""
    n = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    P = rng.uniform(-1.0, 1.0, (3 * n, 3))
    faces = np.arange(3 * n).reshape(-1, 3)
    g = np.cross(P[faces[:, 1]] - P[faces[:, 0]], P[faces[:, 2]] - P[faces[:, 0]])
    area = np.linalg.norm(g, axis=1)
    assume(area.min() > 1e-3)
    g /= area[:, None]
    N = np.repeat(g, 3, axis=0) + 0.5 * rng.uniform(-1, 1, (3 * n, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    assume((np.einsum("ij,ij->i", N, np.repeat(g, 3, axis=0)) > 0.5).all())
    UV = rng.uniform(-0.5, 1.5, (3 * n, 2))
    degenerate = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    for t, d in enumerate(degenerate):
        if d:  # all three corners on one UV point, or on a line
            UV[3 * t + 1] = UV[3 * t] if t % 2 else 2 * UV[3 * t] - UV[3 * t + 2]
    mesh = Mesh(P, N, UV, faces, source="<hypothesis>")
    _, _, deg = triangle_derivatives(mesh.positions, mesh.uvs, mesh.faces)
    d1 = UV[faces[:, 1]] - UV[faces[:, 0]]
    d2 = UV[faces[:, 2]] - UV[faces[:, 0]]
    det = np.abs(d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1])
    assume(((det == 0) | (det > 1e3 * UV_DET_EPS)).all())
    return mesh, int(deg.sum())


@st.composite
def views(draw):
    """Camera on a sphere of radius 2.5-6 around a target near the origin, and a light."""
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    d = rng.standard_normal(3)
    d /= np.linalg.norm(d)
    target = rng.uniform(-0.3, 0.3, 3)
    eye = target + d * rng.uniform(2.5, 6.0)
    up = rng.standard_normal(3)
    assume(np.linalg.norm(np.cross(up / np.linalg.norm(up), d)) > 0.2)
    cam = {"eye": eye.tolist(), "target": target.tolist(), "up": up.tolist(),
           "fov_y": float(rng.uniform(25.0, 80.0)), "width": SIZE[0], "height": SIZE[1]}
    if draw(st.booleans()):
        light = {"type": "point", "position": (rng.uniform(-3, 3, 3)).tolist()}
    else:
        light = {"type": "directional", "to_light": rng.standard_normal(3).tolist()}
    material = {"albedo": float(rng.uniform(0.2, 1.0)), "ambient": float(rng.uniform(0.0, 0.3))}
    bump = {"scale": float(rng.choice([0.0, rng.uniform(-0.1, 0.1), rng.uniform(0.1, 0.5)])),
            "wrap": str(rng.choice(["repeat", "clamp"]))}
    heights = rng.random((int(rng.integers(1, 24)), int(rng.integers(1, 24)))).astype(np.float32)
    return cam, light, material, bump, heights


def edge_on(mesh: Mesh, eye) -> bool:
    p = mesh.positions[mesh.faces]
    g = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    v = np.asarray(eye) - p.mean(axis=1)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return bool((np.abs(np.einsum("ij,ij->i", g, v)) < np.sin(np.radians(3.0))).any())


def refused(scene, mesh, n_degenerate, renderer, h) -> bool:
    """A bump map on a mesh whose every triangle has zero UV area is refused (README)."""
    if n_degenerate == mesh.n_faces and scene.bump.scale != 0:
        with pytest.raises(clbump.InputError, match="zero UV area"):
            renderer.render(scene, mesh=mesh, height_map=h)
        return True
    return False


def scene_of(view, method="blinn"):
    cam, light, material, bump, _ = view
    return make_scene("plane.obj", "dimples.png", size=SIZE, method=method, camera=cam, light=light,
                      material=material, bump=bump)


@settings(settings.get_profile(PROFILE))
@given(mesh=meshes(), view=views())
def test_random_blinn_matches_the_float64_reference(renderer, mesh, view):
    mesh, n_degenerate = mesh
    scene = scene_of(view)
    assume(not edge_on(mesh, scene.camera.eye))
    h = view[4]
    if refused(scene, mesh, n_degenerate, renderer, h):
        return
    img, ref, report, max_diff, differ = compare_with_reference(renderer, scene, mesh=mesh, h=h)
    assert np.all(np.isfinite(img)) and img.min() >= 0.0 and img.max() <= 1.0
    assert report.drawn + report.clipped + report.culled == report.triangles == mesh.n_faces
    assert report.degenerate_uv == n_degenerate
    assert max_diff <= 1e-3, max_diff
    ids = renderer.triangle_ids(scene, mesh=mesh)
    covered = int(((ids >= 0) | (np.abs(ref - scene.background) > 0)).sum())
    assert differ <= 0.005 or differ * covered <= 1, (differ, covered)


@settings(settings.get_profile(PROFILE))
@given(mesh=meshes(), view=views(), method=st.sampled_from(["blinn", "emboss", "normalmap"]),
       samples=st.integers(1, 2))
def test_random_scenes_are_finite_and_repeatable(renderer, mesh, view, method, samples):
    mesh, n_degenerate = mesh
    scene = scene_of(view, method).with_(samples=samples)
    h = view[4]
    if refused(scene, mesh, n_degenerate, renderer, h):
        return
    a, report = renderer.render(scene, mesh=mesh, height_map=h)
    b, _ = renderer.render(scene, mesh=mesh, height_map=h)
    c, _ = clbump.Renderer(renderer.rt).render(scene, mesh=mesh, height_map=h)
    assert np.all(np.isfinite(a)) and a.min() >= 0.0 and a.max() <= 1.0
    assert a.shape == (SIZE[1], SIZE[0])
    assert a.tobytes() == b.tobytes() == c.tobytes()
    assert report.drawn + report.clipped + report.culled == report.triangles
    assert report.degenerate_uv == n_degenerate
    framed = method == "normalmap" or (method == "emboss" and scene.bump.scale != 0)  # (emboss_frames)
    assert (report.frameless_vertices is not None) == framed
    if framed:
        assert 0 <= report.frameless_vertices <= mesh.n_vertices


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=200, deadline=None, derandomize=PROFILE == "ci", database=None)
@given(a=st.tuples(finite, finite, finite), b=st.tuples(finite, finite, finite))
def test_camera_cross_has_numpys_bits(a, b):
    """camera.cross3 (the view basis's cross products, without np.cross's overhead) is np.cross
    bit for bit, so the projection matrix, and every image, stays the same."""
    from clbump.camera import cross3

    assert cross3(a, b).tobytes() == np.cross(np.array(a), np.array(b)).tobytes()
    assert cross3(np.array(a), b).dtype == np.float64
