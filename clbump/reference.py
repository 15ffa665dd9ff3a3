"""Float64 numpy reference of the contract (``SCENE.md``): slow, direct, for small images.

Read next to the contract: each function is one of its paragraphs. It shares
nothing with the OpenCL kernels but the camera conventions (``camera.py``) and
the definition of P_u, P_v (``geometry.py``); visibility is found by casting
the ray of each sample against every triangle, in float64.
"""

from __future__ import annotations

import numpy as np

from .camera import NEAR_FRACTION, focal_pixels, view_basis
from .geometry import triangle_derivatives
from .mesh import Mesh


# -- Texture coordinates ---------------------------------------------------------

def _wrap(i: np.ndarray, n: int, wrap: str) -> np.ndarray:
    return np.clip(i, 0, n - 1) if wrap == "clamp" else np.mod(i, n)


def sample_height(h: np.ndarray, u: np.ndarray, v: np.ndarray, wrap: str = "repeat") -> np.ndarray:
    """Bilinear height at (u, v); texel centres at x = u W - 0.5, y = (1 - v) H - 0.5."""
    H, W = h.shape
    x = np.asarray(u, dtype=np.float64) * W - 0.5
    y = (1.0 - np.asarray(v, dtype=np.float64)) * H - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xa, xb = _wrap(x0, W, wrap), _wrap(x0 + 1, W, wrap)
    ya, yb = _wrap(y0, H, wrap), _wrap(y0 + 1, H, wrap)
    h = h.astype(np.float64)
    top = h[ya, xa] * (1 - fx) + h[ya, xb] * fx
    bot = h[yb, xa] * (1 - fx) + h[yb, xb] * fx
    return top * (1 - fy) + bot * fy


def height_gradient(h: np.ndarray, u, v, wrap: str = "repeat"):
    """(dh/du, dh/dv): central differences one texel apart on the bilinear height."""
    H, W = h.shape
    dhdu = (sample_height(h, u + 1.0 / W, v, wrap) - sample_height(h, u - 1.0 / W, v, wrap)) * W / 2
    dhdv = (sample_height(h, u, v + 1.0 / H, wrap) - sample_height(h, u, v - 1.0 / H, wrap)) * H / 2
    return dhdu, dhdv


# -- Visibility --------------------------------------------------------------------

def sample_points(width: int, height: int, k: int) -> np.ndarray:
    """(k*k, H, W, 2) pixel-space sample positions (x, y) of SCENE.md's k x k grid."""
    r, c = np.mgrid[0:height, 0:width].astype(np.float64)
    pts = [np.stack([c + (i + 0.5) / k, r + (j + 0.5) / k], axis=-1) for j in range(k) for i in range(k)]
    return np.stack(pts)


def visibility(mesh: Mesh, camera, points: np.ndarray, chunk: int = 128):
    """Nearest triangle hit by the eye ray through each sample point.

    Parameters
    ----------
    mesh : Mesh
    camera : clbump.scene.Camera
    points : (..., 2) float64
        Pixel-space sample positions.

    Returns
    -------
    tri : (...) int64
        Triangle index, -1 where nothing is hit in front of the near plane.
    bary : (..., 3) float64
        Barycentrics of the hit point in its triangle.
    """
    shape = points.shape[:-1]
    pts = points.reshape(-1, 2)
    R = view_basis(camera.eye, camera.target, camera.up)
    fp = focal_pixels(camera.fov_y, camera.height)
    # Ray directions in view coordinates (x, y, w), scaled to depth 1.
    d = np.stack([(pts[:, 0] - camera.width / 2) / fp, -(pts[:, 1] - camera.height / 2) / fp,
                  np.ones(len(pts))], axis=1)
    Q = (mesh.positions - np.asarray(camera.eye, dtype=np.float64)) @ R.T  # view coords of vertices
    near = NEAR_FRACTION * max(mesh.bounding_sphere()[1], 1e-30)
    best_w = np.full(len(pts), np.inf)
    best_t = np.full(len(pts), -1, dtype=np.int64)
    best_b = np.zeros((len(pts), 3))
    F = mesh.faces
    for s in range(0, len(F), chunk):
        f = F[s : s + chunk]
        q0, q1, q2 = Q[f[:, 0]], Q[f[:, 1]], Q[f[:, 2]]
        # Signed volumes: d = sum_i c_i Q_i with c_i = det(Q_j, Q_k, d) / det(Q0, Q1, Q2).
        det = np.einsum("ij,ij->i", q0, np.cross(q1, q2))
        e = np.stack([np.cross(q1, q2), np.cross(q2, q0), np.cross(q0, q1)], axis=1)  # (n, 3, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            c = np.einsum("nij,pj->pni", e, d) / det[None, :, None]  # (P, n, 3)
            total = c.sum(axis=2)
            inside = np.all(c >= 0, axis=2) & (total > 0) & (det != 0)[None, :]
            w = 1.0 / total  # depth of the hit: the ray point t d with t = 1 / sum c has w = t
        hit = inside & (w >= near)
        w = np.where(hit, w, np.inf)
        j = np.argmin(w, axis=1)
        wj = w[np.arange(len(pts)), j]
        better = wj < best_w
        best_w[better] = wj[better]
        best_t[better] = s + j[better]
        cb = c[np.arange(len(pts)), j]
        with np.errstate(divide="ignore", invalid="ignore"):  # rows without a hit are not kept
            best_b[better] = (cb / cb.sum(axis=1, keepdims=True))[better]
    return best_t.reshape(shape), best_b.reshape(shape + (3,))


def front_facing(mesh: Mesh, eye) -> np.ndarray:
    """(F,) bool: the counter-clockwise geometric normal points toward the eye."""
    p0, p1, p2 = (mesh.positions[mesh.faces[:, i]] for i in range(3))
    n = np.cross(p1 - p0, p2 - p0)
    return np.einsum("ij,ij->i", n, np.asarray(eye, dtype=np.float64) - p0) > 0


# -- Shading -----------------------------------------------------------------------

def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def light_vectors(scene, P: np.ndarray) -> np.ndarray:
    """Unit vectors toward the light at points P (..., 3)."""
    if scene.light.type == "point":
        return _unit(np.asarray(scene.light.position, dtype=np.float64) - P)
    d = np.asarray(scene.light.to_light, dtype=np.float64)
    return np.broadcast_to(d / np.linalg.norm(d), P.shape)


def interpolate(attr: np.ndarray, faces: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Per-vertex attribute interpolated at hits (tri >= 0)."""
    corners = attr[faces[tri]]  # (..., 3, C)
    return np.einsum("...i,...ic->...c", bary, corners)


def blinn_normals(mesh: Mesh, tri, bary, h: np.ndarray | None, scale: float, wrap: str):
    """Blinn's perturbed unit normal n at each hit (front-face value)."""
    N = _unit(interpolate(mesh.normals, mesh.faces, tri, bary))
    if h is None:
        return N
    pu, pv, degenerate = triangle_derivatives(mesh.positions, mesh.uvs, mesh.faces)
    Pu, Pv = pu[tri], pv[tri]
    uv = interpolate(mesh.uvs, mesh.faces, tri, bary)
    dhdu, dhdv = height_gradient(h, uv[..., 0], uv[..., 1], wrap)
    Fu, Fv = (scale * dhdu)[..., None], (scale * dhdv)[..., None]
    C = np.cross(Pu, Pv)
    sigma = np.where(np.einsum("...i,...i->...", C, N) < 0, -1.0, 1.0)[..., None]
    Np = np.linalg.norm(C, axis=-1, keepdims=True) * N + sigma * (Fu * np.cross(N, Pv) + Fv * np.cross(Pu, N))
    return np.where(degenerate[tri][..., None], N, _unit(Np))


def shade(scene, ndotl: np.ndarray) -> np.ndarray:
    """albedo (ambient + intensity max(0, n.L)), clamped to [0, 1]."""
    v = scene.albedo * (scene.ambient + scene.light.intensity * np.maximum(0.0, ndotl))
    return np.clip(v, 0.0, 1.0)


def render_blinn(scene, mesh: Mesh, h: np.ndarray | None = None, return_hits: bool = False):
    """Reference Blinn image, (H, W) float64 (plus tri, bary of every sample if asked)."""
    cam = scene.camera
    k = scene.samples
    pts = sample_points(cam.width, cam.height, k)
    tri, bary = visibility(mesh, cam, pts)
    hit = tri >= 0
    t = np.where(hit, tri, 0)
    scale = scene.bump.scale if scene.bump is not None else 0.0
    wrap = scene.bump.wrap if scene.bump is not None else "repeat"
    n = blinn_normals(mesh, t, bary, h, scale, wrap)
    P = interpolate(mesh.positions, mesh.faces, t, bary)
    side = np.where(front_facing(mesh, cam.eye)[t], 1.0, -1.0)
    ndotl = np.einsum("...i,...i->...", n, light_vectors(scene, P)) * side
    value = np.where(hit, shade(scene, ndotl), scene.background)
    image = value.mean(axis=0)
    return (image, tri, bary) if return_hits else image
