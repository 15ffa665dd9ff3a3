"""A vectorised numpy float32 renderer of the same contract (``SCENE.md``): blinn and emboss.

The benchmark's first baseline: bump mapping the way a Python user would write it
without OpenCL. It shares no code with clbump's kernels or with ``clbump.reference``;
it only reads clbump's inputs (``Scene``, ``Mesh``, height maps as arrays).

Per frame, all in float32:

1. vertices -> view coordinates (x, y, w) -> pixel coordinates (divided by w);
2. triangle setup, vectorised over triangles: edge functions measured from each
   triangle's bounding-box corner, a plane for 1/w (perspective), facing;
3. rasterization in chunks of triangles: every (triangle, pixel of its bounding box)
   pair is generated with ``np.repeat``, the three edge functions are evaluated at
   once, and the nearest hit per pixel wins through ``np.minimum.at`` on a 64-bit
   key (depth bits, triangle) -- a z-buffer as a visibility buffer;
4. deferred shading, vectorised over the covered pixels: perspective-correct
   barycentrics, then Blinn's perturbed normal or emboss's shifted-height
   difference plus Gouraud ``L_z``.

Per-mesh work (``P_u``, ``P_v``, tangent frames, mean texel) is done once, in
float64, when the renderer is made, as a Python user would cache it; steps 1-3 are
kept for the last camera (like ``clbump.Renderer(reuse_visibility=True)``), so a
frame that only moves the light costs step 4 alone, unless ``reuse_visibility=False``.

Limits (none matters for the benchmark's scenes): triangles that cross the near
plane are dropped instead of clipped; no supersampling (``samples`` must be 1); no
``normalize`` pass; no normal map.
"""

from __future__ import annotations

import math

import numpy as np

from clbump.camera import NEAR_FRACTION  # the near plane: this fraction of the bounding-sphere radius
from clbump.reference import frame_from_normal

METHODS = ("blinn", "emboss")
UV_DET_EPS = 1e-12          # a triangle with |UV det| <= this has no P_u, P_v (SCENE.md)
PAIRS_PER_CHUNK = 1 << 21   # (triangle, pixel) candidates evaluated at once


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
    return v / np.where(n > 0, n, 1)


class NumpyRenderer:
    """Renders one mesh with one height map at any camera, light and size.

    Parameters
    ----------
    mesh : clbump.Mesh
    height : (H, W) array_like or None
        Heights in [0, 1], row 0 = top of the image (v = 1).
    bump_scale : float
    wrap : "repeat" or "clamp"
    """

    def __init__(self, mesh, height=None, bump_scale: float = 0.02, wrap: str = "repeat",
                 reuse_visibility: bool = True):
        self.reuse_visibility = reuse_visibility  # as clbump.Renderer: a light-only frame shades the last visibility
        self._vis_cache = None
        P = np.asarray(mesh.positions, dtype=np.float64)
        F = np.asarray(mesh.faces, dtype=np.int64)
        UV = np.asarray(mesh.uvs, dtype=np.float64)
        N = np.asarray(mesh.normals, dtype=np.float64)
        lo, hi = P.min(axis=0), P.max(axis=0)
        self.centre = (lo + hi) / 2
        self.radius = float(np.linalg.norm(hi - lo) / 2)
        self.faces = F
        self.local = (P - self.centre)                       # float64, converted per frame
        self.normals = N.astype(np.float32)
        self.uvs = UV.astype(np.float32)
        self.h = None if height is None else np.ascontiguousarray(height, dtype=np.float32)
        self.scale = float(bump_scale)
        self.wrap = wrap

        # P_u, P_v per triangle: [p1 - p0, p2 - p0] = [P_u, P_v] [[du1, du2], [dv1, dv2]]
        p0, p1, p2 = P[F[:, 0]], P[F[:, 1]], P[F[:, 2]]
        t0, t1, t2 = UV[F[:, 0]], UV[F[:, 1]], UV[F[:, 2]]
        e1, e2, d1, d2 = p1 - p0, p2 - p0, t1 - t0, t2 - t0
        det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
        self.degenerate = ~(np.abs(det) > UV_DET_EPS)
        inv = np.where(self.degenerate, 0.0, 1.0 / np.where(self.degenerate, 1.0, det))[:, None]
        pu = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * inv
        pv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * inv
        self.pu, self.pv = pu.astype(np.float32), pv.astype(np.float32)
        self.cross_len = np.linalg.norm(np.cross(pu, pv), axis=1).astype(np.float32)
        self._pu64, self._pv64 = pu, pv
        self._area = np.where(self.degenerate, 0.0, 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1))
        self._frames = None

    # -- per-mesh data for emboss ---------------------------------------------------
    def _tangent_frames(self):
        """T, B, (mean |P_u|, mean |P_v|) per vertex (SCENE.md, "Emboss", step 1)."""
        if self._frames is None:
            pu, pv, F = self._pu64, self._pv64, self.faces
            lu, lv = np.linalg.norm(pu, axis=1), np.linalg.norm(pv, axis=1)
            ok = ~self.degenerate & (lu > 0) & (lv > 0)
            nv = len(self.local)
            sums = np.zeros((nv, 9))
            rows = np.concatenate([pu / np.where(ok, lu, 1)[:, None], pv / np.where(ok, lv, 1)[:, None],
                                   lu[:, None], lv[:, None], np.ones((len(F), 1))], axis=1)[ok]
            for k in range(3):
                np.add.at(sums, F[ok, k], rows)
            N = self.normals.astype(np.float64)
            T = sums[:, 0:3] - N * np.einsum("ij,ij->i", N, sums[:, 0:3])[:, None]
            tlen = np.linalg.norm(T, axis=1)
            count = sums[:, 8]
            framed = (count > 0) & (tlen > 1e-4 * count)
            T = T / np.where(framed, tlen, 1)[:, None]
            B = np.cross(N, T)
            B *= np.where(np.einsum("ij,ij->i", B, sums[:, 3:6]) < 0, -1.0, 1.0)[:, None]
            # a vertex whose tangents cancel: any orthonormal frame around N (Duff et al. 2017)
            T0, B0 = frame_from_normal(N)
            T = np.where(framed[:, None], T, T0)
            B = np.where(framed[:, None], B, B0)
            lengths = sums[:, 6:8] / np.where(count > 0, count, 1)[:, None]
            self._frames = (T.astype(np.float32), B.astype(np.float32), lengths.astype(np.float32))
        return self._frames

    def mean_texel(self) -> float:
        """Area-weighted mean over triangles of sqrt(|P_u| / W * |P_v| / H), world units."""
        H, W = self.h.shape
        t = np.sqrt(np.linalg.norm(self._pu64, axis=1) / W * np.linalg.norm(self._pv64, axis=1) / H)
        return float((self._area * t).sum() / self._area.sum()) if self._area.sum() > 0 else 0.0

    # -- texture lookups --------------------------------------------------------------
    def _wrap_index(self, i, n):
        return np.clip(i, 0, n - 1) if self.wrap == "clamp" else np.mod(i, n)

    def _bilinear(self, x, y):
        """Bilinear height at texel-space (x, y) (x along columns, y down the rows)."""
        H, W = self.h.shape
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0
        x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
        xa, xb = self._wrap_index(x0, W), self._wrap_index(x0 + 1, W)
        ya, yb = self._wrap_index(y0, H) * W, self._wrap_index(y0 + 1, H) * W
        h = self.h.reshape(-1)
        top = h[ya + xa] * (1 - fx) + h[ya + xb] * fx
        bot = h[yb + xa] * (1 - fx) + h[yb + xb] * fx
        return top * (1 - fy) + bot * fy

    def _texel_xy(self, uv):
        H, W = self.h.shape
        u, v = uv[:, 0], uv[:, 1]
        if self.wrap != "clamp":  # keep the fraction in float32 for far-off UVs
            u, v = u - np.floor(u), v - np.floor(v)
        return u * np.float32(W) - np.float32(0.5), (1 - v) * np.float32(H) - np.float32(0.5)

    def height_at(self, uv):
        return self._bilinear(*self._texel_xy(uv))

    def gradient_at(self, uv):
        """(dh/du, dh/dv): central differences one texel apart on the bilinear height."""
        H, W = self.h.shape
        x, y = self._texel_xy(uv)
        dhdu = (self._bilinear(x + 1, y) - self._bilinear(x - 1, y)) * np.float32(W / 2)
        dhdv = (self._bilinear(x, y - 1) - self._bilinear(x, y + 1)) * np.float32(H / 2)  # up in v = up the image
        return dhdu, dhdv

    # -- the frame --------------------------------------------------------------------
    def _visibility(self, cam):
        """Steps 1-3 for a camera: what the shading of step 4 needs. Cached for the last
        camera (with ``reuse_visibility``): a frame that only moves the light reuses it."""
        cam_key = (cam, self.reuse_visibility)
        if self.reuse_visibility and self._vis_cache is not None and self._vis_cache[0] == cam_key:
            return self._vis_cache[1]
        W, H = cam.width, cam.height
        f32 = np.float32
        # 1. view and pixel coordinates, float32
        eye = np.asarray(cam.eye, dtype=np.float64)
        fwd = np.asarray(cam.target, dtype=np.float64) - eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, cam.up)
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        R = np.stack([right, up, fwd]).astype(np.float32)
        q = (self.local.astype(np.float32) - (eye - self.centre).astype(np.float32)) @ R.T  # (nv, 3) view coords
        fp = f32((H / 2) / math.tan(math.radians(cam.fov_y) / 2))
        w = q[:, 2]
        near = f32(NEAR_FRACTION * max(self.radius, 1e-30))
        in_front = w >= near
        safe_w = np.where(in_front, w, f32(1))
        sx = f32(W / 2) + fp * q[:, 0] / safe_w
        sy = f32(H / 2) - fp * q[:, 1] / safe_w

        # 2. triangle setup
        F = self.faces
        x0, x1, x2 = sx[F[:, 0]], sx[F[:, 1]], sx[F[:, 2]]
        y0, y1, y2 = sy[F[:, 0]], sy[F[:, 1]], sy[F[:, 2]]
        iw = 1 / safe_w
        iw0, iw1, iw2 = iw[F[:, 0]], iw[F[:, 1]], iw[F[:, 2]]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        c0 = np.maximum(np.ceil(np.minimum(np.minimum(x0, x1), x2) - f32(0.5)), 0)
        c1 = np.minimum(np.floor(np.maximum(np.maximum(x0, x1), x2) - f32(0.5)), W - 1)
        r0 = np.maximum(np.ceil(np.minimum(np.minimum(y0, y1), y2) - f32(0.5)), 0)
        r1 = np.minimum(np.floor(np.maximum(np.maximum(y0, y1), y2) - f32(0.5)), H - 1)
        keep = (in_front[F].all(axis=1) & (area != 0) & np.isfinite(area) & (c0 <= c1) & (r0 <= r1))
        tri = np.nonzero(keep)[0]
        # Edge functions E_i(p) = A_i px + B_i py + C_i, measured from the box corner
        # (c0 + 0.5, r0 + 0.5) so px, py are small; signed so inside is E >= 0.
        sgn = np.where(area > 0, f32(1), f32(-1))[tri]
        ox, oy = (c0[tri] + f32(0.5)), (r0[tri] + f32(0.5))
        X = np.stack([x0[tri] - ox, x1[tri] - ox, x2[tri] - ox])  # (3, n)
        Y = np.stack([y0[tri] - oy, y1[tri] - oy, y2[tri] - oy])
        A, B, C = [], [], []
        for i in range(3):  # edge opposite vertex i, from vertex j to vertex k
            j, k = (i + 1) % 3, (i + 2) % 3
            A.append(-(Y[k] - Y[j]) * sgn)
            B.append((X[k] - X[j]) * sgn)
            C.append(((X[k] - X[j]) * (-Y[j]) - (Y[k] - Y[j]) * (-X[j])) * sgn)
        A, B, C = np.stack(A, 1), np.stack(B, 1), np.stack(C, 1)  # (n, 3)
        absarea = np.abs(area[tri])
        # 1/w is linear in screen space: 1/w = sum_i E_i / |area| / w_i
        IW = np.stack([iw0[tri], iw1[tri], iw2[tri]], 1) / absarea[:, None]
        DA, DB, DC = (A * IW).sum(1), (B * IW).sum(1), (C * IW).sum(1)
        bw = (c1[tri] - c0[tri] + 1).astype(np.int64)
        bh = (r1[tri] - r0[tri] + 1).astype(np.int64)
        ci0, ri0 = c0[tri].astype(np.int64), r0[tri].astype(np.int64)

        # 3. rasterize into a visibility buffer of (depth bits << 32 | triangle index in tri)
        vis = np.full(W * H, np.iinfo(np.uint64).max, dtype=np.uint64)
        counts = bw * bh
        ends = np.cumsum(counts)
        start = 0
        while start < len(tri):
            limit = (ends[start - 1] if start else 0) + PAIRS_PER_CHUNK
            stop = max(start + 1, int(np.searchsorted(ends, limit, side="right")))
            n = counts[start:stop]
            t = np.repeat(np.arange(start, stop), n)
            local = np.arange(len(t), dtype=np.int64) - np.repeat(np.cumsum(n) - n, n)
            lc, lr = local % bw[t], local // bw[t]
            px, py = lc.astype(np.float32), lr.astype(np.float32)
            inside = np.ones(len(t), dtype=bool)
            for i in range(3):
                inside &= A[t, i] * px + B[t, i] * py + C[t, i] >= 0
            sel = np.nonzero(inside)[0]
            t, px, py = t[sel], px[sel], py[sel]
            depth = 1 / (DA[t] * px + DB[t] * py + DC[t])
            ok = np.nonzero(depth >= near)[0]  # also drops 1/w <= 0 and NaN
            t, depth, sel = t[ok], depth[ok].astype(np.float32), sel[ok]
            pix = (ri0[t] + lr[sel]) * W + ci0[t] + lc[sel]
            key = (depth.view(np.uint32).astype(np.uint64) << np.uint64(32)) | t.astype(np.uint64)
            np.minimum.at(vis, pix, key)
            start = stop

        out = (q, tri, A, B, C, IW, ci0, ri0, vis)
        self._vis_cache = (cam_key, out)
        return out

    def render(self, scene) -> np.ndarray:
        """The scene's image, (height, width) float32, for method blinn or emboss."""
        if scene.method not in METHODS:
            raise ValueError(f"the numpy baseline renders {' and '.join(METHODS)}, not {scene.method}")
        if scene.samples != 1 or scene.normalize:
            raise ValueError("the numpy baseline renders samples = 1 without normalize only")
        cam = scene.camera
        W, H = cam.width, cam.height
        f32 = np.float32

        q, tri, A, B, C, IW, ci0, ri0, vis = self._visibility(cam)
        F = self.faces

        # 4. deferred shading of the covered pixels
        image = np.full(W * H, scene.background, dtype=np.float32)
        pix = np.nonzero(vis != np.iinfo(np.uint64).max)[0]
        if len(pix) == 0:
            return image.reshape(H, W)
        t = (vis[pix] & np.uint64(0xFFFFFFFF)).astype(np.int64)
        px = (pix % W - ci0[t]).astype(np.float32)
        py = (pix // W - ri0[t]).astype(np.float32)
        E = A[t] * px[:, None] + B[t] * py[:, None] + C[t]          # (n, 3) screen barycentrics x area
        Ew = E * IW[t]                                              # perspective: divide by w_i
        bary = Ew / Ew.sum(axis=1, keepdims=True)
        face = tri[t]
        corners = F[face]                                           # (n, 3) vertex indices

        def interp(attr):
            return np.einsum("ni,nic->nc", bary, attr[corners])

        # facing: the counter-clockwise geometric normal against the eye (the view origin).
        # The view basis (right, up, forward) is left-handed, so a cross product of view
        # coordinates is the world one negated: front faces have cross . (eye - a) < 0 here.
        qa, qb, qc = q[F[face, 0]], q[F[face, 1]], q[F[face, 2]]
        side = np.where(np.einsum("ij,ij->i", np.cross(qb - qa, qc - qa), qa) > 0, f32(1), f32(-1))
        if scene.light.type == "point":
            lp = (np.asarray(scene.light.position) - self.centre).astype(np.float32)
        else:
            d = np.asarray(scene.light.to_light, dtype=np.float64)
            ldir = (d / np.linalg.norm(d)).astype(np.float32)

        if scene.method == "blinn":
            Nn = _unit(interp(self.normals))
            n = Nn
            if self.h is not None:
                dhdu, dhdv = self.gradient_at(interp(self.uvs))
                Fu, Fv = (f32(self.scale) * dhdu)[:, None], (f32(self.scale) * dhdv)[:, None]
                Pu, Pv = self.pu[face], self.pv[face]
                sigma = np.where(np.einsum("ij,ij->i", np.cross(Pu, Pv), Nn) < 0, f32(-1), f32(1))[:, None]
                Np = self.cross_len[face][:, None] * Nn + sigma * (Fu * np.cross(Nn, Pv) + Fv * np.cross(Pu, Nn))
                n = np.where(self.degenerate[face][:, None], Nn, _unit(Np))
            if scene.light.type == "point":
                L = _unit(lp - interp(self.local.astype(np.float32)))
            else:
                L = ldir
            ndotl = (n * L).sum(axis=1) * side
        else:  # emboss: shift per vertex toward the light, subtract, add Gouraud L_z
            T, Bt, lengths = self._tangent_frames()
            if scene.light.type == "point":
                Lv = _unit(lp - self.local.astype(np.float32))
            else:
                Lv = np.broadcast_to(ldir, T.shape)
            Lt = np.stack([(Lv * T).sum(1), (Lv * Bt).sum(1), (Lv * self.normals).sum(1)], axis=1)
            ndotl = side * (bary * Lt[corners, 2]).sum(axis=1)      # pass 3, Gouraud
            if self.h is not None and self.scale != 0:
                eps = f32(scene.shift * self.mean_texel())
                with np.errstate(divide="ignore", invalid="ignore"):
                    shift = np.where(lengths > 0, eps * Lt[:, :2] / lengths, f32(0))
                # no shift where the light is below the visible side at that corner
                visible = Lt[corners, 2] * side[:, None] > 0
                ds = np.where(visible[..., None], shift[corners], f32(0))
                st = interp(self.uvs)
                dst = np.einsum("ni,nic->nc", bary, ds)
                F1 = self.height_at(st)                            # pass 1
                F2 = self.height_at(st + dst)                      # pass 2
                bump = side * f32(self.scale / eps) * (F1 - F2)
                ndotl = ndotl + np.where(self.degenerate[face], f32(0), bump)
        value = scene.albedo * (scene.ambient + scene.light.intensity * np.maximum(ndotl, 0))
        image[pix] = np.clip(value, 0, 1)
        return image.reshape(H, W)
