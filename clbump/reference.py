"""Float64 numpy reference of the contract (``SCENE.md``): slow, direct, for small images.

Read next to the contract: each function is one of its paragraphs. It shares
nothing with the OpenCL kernels but the camera conventions (``camera.py``) and
the definitions of P_u, P_v and of repeat's integer UV shift (``geometry.py``);
visibility is found by casting the ray of each sample against every triangle,
in float64.
"""

from __future__ import annotations

import numpy as np

from .camera import NEAR_FRACTION, eye_in_view, focal_pixels, view_basis
from .geometry import mean_derivative_lengths, mean_texel, repeat_uv_shift, triangle_derivatives
from .mesh import Mesh


# -- Texture coordinates ---------------------------------------------------------

def _wrap(i: np.ndarray, n: int, wrap: str) -> np.ndarray:
    return np.clip(i, 0, n - 1) if wrap == "clamp" else np.mod(i, n)


def sample_height(h: np.ndarray, u: np.ndarray, v: np.ndarray, wrap: str = "repeat") -> np.ndarray:
    """Bilinear value of texture h (H, W) or (H, W, C) at (u, v); texel centres at
    x = u W - 0.5, y = (1 - v) H - 0.5. (Repeat first reduces u and v to [0, 1), clamp holds x
    and y within a texel of the map: the same lookups, with an index that fits an integer
    whatever the coordinate, such as an emboss shift of 1e300 texels.)"""
    H, W = h.shape[:2]
    u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
    if wrap == "repeat":
        u, v = u - np.floor(u), v - np.floor(v)
    x, y = u * W - 0.5, (1.0 - v) * H - 0.5
    if wrap == "clamp":
        x, y = np.clip(x, -1.0, W), np.clip(y, -1.0, H)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    if h.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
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
    # View coordinates from the mesh's centre (Qc) and the eye's (eye_v); from the eye, Q = Qc - eye_v.
    # (positions - eye, rounded in world coordinates, would move each vertex by up to half an
    # ulp of the eye's distance: 2.4e-4 at 4e12 units.)
    centre, radius = mesh.bounding_sphere()
    Qc = (mesh.positions - centre) @ R.T
    eye_v = eye_in_view(R, camera, centre)
    Q = Qc - eye_v
    # Depth is compared as w - D, D the centre's depth, from where the ray meets the plane w = D
    # (g, whose w from the centre is 0): w itself rounds by half an ulp of D, 4 units at 4e16,
    # where the sphere's front and back lie 2 apart.
    D = -eye_v[2]
    g = eye_v[None, :2] + D * d[:, :2]  # (P, 2)
    near_from_centre = NEAR_FRACTION * max(radius, 1e-30) - D
    best_w = np.full(len(pts), np.inf)
    best_t = np.full(len(pts), -1, dtype=np.int64)
    best_b = np.zeros((len(pts), 3))
    F = mesh.faces
    for s in range(0, len(F), chunk):
        f = F[s : s + chunk]
        q0, q1, q2 = Q[f[:, 0]], Q[f[:, 1]], Q[f[:, 2]]
        qc0, qc1, qc2 = Qc[f[:, 0]], Qc[f[:, 1]], Qc[f[:, 2]]
        # Signed volumes: d = sum_i c_i Q_i with c_i = det(Q_j, Q_k, d) / det(Q0, Q1, Q2).
        # det(Q0, Q1, Q2) = N . Q0 and sum_i det(Q_j, Q_k, d) = N . d, with N = (Q1 - Q0) x (Q2 - Q0)
        # taken from the centred corners: as sums of the e_i, whose terms cancel where the eye is
        # far, the depths had been 0.6 units off at 4e12 units, more than the sphere's front and
        # back lie apart near its silhouette.
        normal = np.cross(qc1 - qc0, qc2 - qc0)
        det = np.einsum("ij,ij->i", normal, q0)
        e = np.stack([np.cross(q1, q2), np.cross(q2, q0), np.cross(q0, q1)], axis=1)  # (n, 3, 3)
        nd = d @ normal.T  # (P, n)
        with np.errstate(divide="ignore", invalid="ignore"):
            c = np.einsum("nij,pj->pni", e, d) / det[None, :, None]  # (P, n, 3)
            inside = np.all(c >= 0, axis=2) & (nd / det[None, :] > 0) & (det != 0)[None, :]
            # the hit is the ray point t d, at depth w = t = N . Q0 / N . d; from the centre's depth,
            # N . (Qc0 - (g, 0)) / N . d
            w = (np.einsum("ij,ij->i", normal, qc0)[None, :] - g @ normal[:, :2].T) / nd
        hit = inside & (w >= near_from_centre)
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


def texture_coords(mesh: Mesh, tri: np.ndarray, bary: np.ndarray, wrap: str) -> np.ndarray:
    """(u, v) interpolated at hits, as a height lookup with ``wrap`` sees them: for repeat the
    mesh's less an integer shift (``geometry.repeat_uv_shift``), exact. Interpolated as they are
    near u = 2^40 they had kept only 2^-12 of their fraction, an eighth of a texel of a map 512
    wide."""
    uvs = mesh.uvs - repeat_uv_shift(mesh.uvs) if wrap == "repeat" else mesh.uvs
    return interpolate(uvs, mesh.faces, tri, bary)


def blinn_normals(mesh: Mesh, tri, bary, h: np.ndarray | None, scale: float, wrap: str):
    """Blinn's perturbed unit normal n at each hit (front-face value)."""
    N = _unit(interpolate(mesh.normals, mesh.faces, tri, bary))
    if h is None:
        return N
    pu, pv, degenerate = triangle_derivatives(mesh.positions, mesh.uvs, mesh.faces)
    Pu, Pv = pu[tri], pv[tri]
    uv = texture_coords(mesh, tri, bary, wrap)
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


def visible_samples(scene, mesh: Mesh):
    """Every sample of the scene's k x k grid: (tri, bary, hit, t, side), with t = tri where
    hit and 0 elsewhere, and side = +1 on front faces, -1 on back faces (SCENE.md, "Image")."""
    cam = scene.camera
    tri, bary = visibility(mesh, cam, sample_points(cam.width, cam.height, scene.samples))
    hit = tri >= 0
    t = np.where(hit, tri, 0)
    side = np.where(front_facing(mesh, cam.eye)[t], 1.0, -1.0)
    return tri, bary, hit, t, side


def render_blinn(scene, mesh: Mesh, h: np.ndarray | None = None, return_hits: bool = False):
    """Reference Blinn image, (H, W) float64 (plus tri, bary of every sample if asked)."""
    tri, bary, hit, t, side = visible_samples(scene, mesh)
    scale = scene.bump.scale if scene.bump is not None else 0.0
    wrap = scene.bump.wrap if scene.bump is not None else "repeat"
    n = blinn_normals(mesh, t, bary, h, scale, wrap)
    P = interpolate(mesh.positions, mesh.faces, t, bary)
    ndotl = np.einsum("...i,...i->...", n, light_vectors(scene, P)) * side
    value = np.where(hit, shade(scene, ndotl), scene.background)
    image = value.mean(axis=0)
    return (image, tri, bary) if return_hits else image


# -- Emboss --------------------------------------------------------------------------

def frame_from_normal(N: np.ndarray):
    """A right-handed orthonormal (T, B) for unit normals N (V, 3) alone (Duff et al. 2017):
    the frame of a vertex whose triangles gave no usable tangent."""
    s = np.where(N[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (s + N[:, 2])
    b = N[:, 0] * N[:, 1] * a
    T = np.stack([1 + s * N[:, 0] ** 2 * a, s * b, -s * N[:, 0]], axis=1)
    B = np.stack([b, s + N[:, 1] ** 2 * a, -N[:, 1]], axis=1)
    return T, B


def tangent_frames(mesh: Mesh):
    """Per-vertex tangent frames (SCENE.md, "Emboss", step 1), float64.

    Each UV-regular triangle adds unit P_u, unit P_v and their lengths into its
    vertices; T is Gram-Schmidt of the P_u sum against N, B = sign (N x T) with
    sign = +1 when B agrees with the P_v sum, -1 where UVs are mirrored.

    Returns
    -------
    T, B : (V, 3) float64
    sign : (V,) float64
    lengths : (V, 2) float64
        Mean |P_u|, |P_v| over the vertex's triangles (0 where it has none).
    frameless : (V,) bool
        No usable tangent: the frame comes from N alone (Duff et al. 2017).
    """
    pu, pv, degenerate = triangle_derivatives(mesh.positions, mesh.uvs, mesh.faces)
    lu, lv = np.linalg.norm(pu, axis=1), np.linalg.norm(pv, axis=1)
    ok = ~degenerate & (lu > 0) & (lv > 0)
    nv = mesh.n_vertices
    sums = np.zeros((nv, 9))
    contrib = np.concatenate([pu / np.where(ok, lu, 1)[:, None], pv / np.where(ok, lv, 1)[:, None],
                              lu[:, None], lv[:, None], np.ones((len(pu), 1))], axis=1)[ok]
    for k in range(3):
        np.add.at(sums, mesh.faces[ok, k], contrib)
    N = mesh.normals
    Ts, Bs, count = sums[:, 0:3], sums[:, 3:6], sums[:, 8]
    T = Ts - N * np.einsum("ij,ij->i", N, Ts)[:, None]
    tlen = np.linalg.norm(T, axis=1)
    framed = (count > 0) & (tlen > 1e-4 * count)
    T = T / np.where(framed, tlen, 1.0)[:, None]
    B = np.cross(N, T)
    sign = np.where(np.einsum("ij,ij->i", B, Bs) < 0, -1.0, 1.0)
    sign = np.where(framed, sign, 1.0)
    B = B * sign[:, None]
    T0, B0 = frame_from_normal(N)
    T = np.where(framed[:, None], T, T0)
    B = np.where(framed[:, None], B, B0)
    lengths = sums[:, 6:8] / np.where(count > 0, count, 1.0)[:, None]
    return T, B, sign, lengths, ~framed


def tangent_space_light(scene, mesh: Mesh, T, B) -> np.ndarray:
    """(V, 3): the unit light vector at each vertex in its frame, (L.T, L.B, L.N)."""
    L = light_vectors(scene, mesh.positions)
    return np.stack([np.einsum("ij,ij->i", L, T), np.einsum("ij,ij->i", L, B),
                     np.einsum("ij,ij->i", L, mesh.normals)], axis=1)


def tangent_normals(h: np.ndarray, mesh: Mesh, scale: float, wrap: str) -> np.ndarray:
    """(H, W, 3): Blinn's N' = (-F_u/|P_u|, -F_v/|P_v|, 1) in the tangent frame at texel
    centres, with the mesh's mean |P_u|, |P_v| (SCENE.md, "Normal map"). The normal map
    stores its first two components (the slopes; normalmap.cl), emboss ``normalize`` 1/|N'|."""
    H, W = h.shape
    y, x = np.mgrid[0:H, 0:W]
    h = h.astype(np.float64)
    Fu = (h[y, _wrap(x + 1, W, wrap)] - h[y, _wrap(x - 1, W, wrap)]) * W / 2 * scale
    Fv = (h[_wrap(y - 1, H, wrap), x] - h[_wrap(y + 1, H, wrap), x]) * H / 2 * scale
    mpu, mpv = mean_derivative_lengths(mesh)
    return np.stack([-Fu / mpu, -Fv / mpv, np.ones_like(Fu)], axis=-1)


def render_emboss(scene, mesh: Mesh, h: np.ndarray | None = None) -> np.ndarray:
    """Reference emboss image (SCENE.md, "Emboss", steps 1-5), (H, W) float64."""
    tri, bary, hit, t, side = visible_samples(scene, mesh)
    T, B, _, lengths, _ = tangent_frames(mesh)
    Lt = tangent_space_light(scene, mesh, T, B)
    Lz = interpolate(Lt[:, 2:3], mesh.faces, t, bary)[..., 0]
    ndotl = side * Lz  # pass 3, Gouraud
    if h is not None and scene.bump.scale != 0:
        eps = scene.shift * mean_texel(mesh, h.shape[1], h.shape[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            shift = np.where(lengths > 0, eps * Lt[:, :2] / lengths, 0.0)  # (ds, dt) per vertex
        # the shift of each corner as seen from this sample's side: zero where the light is below
        corner_Lz = Lt[:, 2][mesh.faces[t]]  # (..., 3)
        visible = (corner_Lz * side[..., None]) > 0
        corner_shift = np.where(visible[..., None], shift[mesh.faces[t]], 0.0)
        st = texture_coords(mesh, t, bary, scene.bump.wrap)
        dst = np.einsum("...i,...ic->...c", bary, corner_shift)
        F1 = scene.bump.scale * sample_height(h, st[..., 0], st[..., 1], scene.bump.wrap)
        F2 = scene.bump.scale * sample_height(h, st[..., 0] + dst[..., 0], st[..., 1] + dst[..., 1], scene.bump.wrap)
        _, _, degenerate = triangle_derivatives(mesh.positions, mesh.uvs, mesh.faces)
        bump = np.where(degenerate[t], 0.0, side * (F1 - F2) / eps)
        ndotl = ndotl + bump
        if scene.normalize:
            inv_length = 1.0 / np.linalg.norm(tangent_normals(h, mesh, scene.bump.scale, scene.bump.wrap), axis=-1)
            inv_norm = sample_height(inv_length, st[..., 0], st[..., 1], scene.bump.wrap)
            ndotl = np.where(degenerate[t], ndotl, ndotl * inv_norm)
    value = np.where(hit, shade(scene, ndotl), scene.background)
    return value.mean(axis=0)


def render_normalmap(scene, mesh: Mesh, h: np.ndarray | None = None) -> np.ndarray:
    """Reference normal-map image (SCENE.md, "Normal map"), (H, W) float64."""
    tri, bary, hit, t, side = visible_samples(scene, mesh)
    T, B, _, _, _ = tangent_frames(mesh)
    L = _unit(interpolate(tangent_space_light(scene, mesh, T, B), mesh.faces, t, bary))
    n = np.zeros(L.shape)
    n[..., 2] = 1.0
    if h is not None:
        slopes = tangent_normals(h, mesh, scene.bump.scale, scene.bump.wrap)[..., :2]
        st = texture_coords(mesh, t, bary, scene.bump.wrap)
        s = sample_height(slopes, st[..., 0], st[..., 1], scene.bump.wrap)
        fetched = _unit(np.concatenate([s, np.ones(s.shape[:-1] + (1,))], axis=-1))
        _, _, degenerate = triangle_derivatives(mesh.positions, mesh.uvs, mesh.faces)
        n = np.where(degenerate[t][..., None], n, fetched)
    ndotl = side * np.einsum("...i,...i->...", n, L)
    return np.where(hit, shade(scene, ndotl), scene.background).mean(axis=0)


def render(scene, mesh: Mesh, h: np.ndarray | None = None) -> np.ndarray:
    """The reference image of the scene's method."""
    return {"blinn": render_blinn, "emboss": render_emboss, "normalmap": render_normalmap}[scene.method](scene, mesh, h)
