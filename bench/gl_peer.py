"""The seed's own recipe in legacy OpenGL, on Mesa's CPU rasterizer through OSMesa.

The benchmark's second baseline: emboss bump mapping exactly as the exercise does it
(Peercy et al. 1997; OpenGL advanced course notes 1998), with fixed-function passes
and a real accumulation buffer:

``shiftcoords``
    per vertex, on the host (numpy): the light in the vertex's tangent frame
    (T, B, N), and texture coordinates shifted toward the light,
    ``(ds, dt) = eps (L_x / |P_u|, L_y / |P_v|)``, zero where ``L_z <= 0``
    (SCENE.md, "Emboss", steps 1, 2, 4);
``redrawbump``
    1. the height map, textured, unlit (``GL_REPLACE``)     -> ``glAccum(GL_LOAD,  1/2)``
    2. the height map at the shifted coordinates            -> ``glAccum(GL_ACCUM, -1/2)``
       ``glAccum(GL_MULT, scale / eps)``: the difference in units of ``n . L``
    3. smooth shaded, lighting on, texturing off (Gouraud)  -> ``glAccum(GL_ACCUM, 1/2)``
    4. ``glAccum(GL_RETURN, 2 albedo intensity)``, then ``glReadPixels`` into numpy.

The halves keep the sums inside the accumulation buffer's [-1, 1] (Mesa's is 16-bit
signed normalized). GL's lighting clamps ``N . L`` at each vertex before Gouraud
interpolation (the contract interpolates it unclamped), and the colour buffer is the
seed's 8-bit RGBA, so each height pass is quantised to 1/255 before it is accumulated:
both are part of the recipe as the seed ran it, and show in its error.

Needs PyOpenGL (``pip install .[peers]``) and Mesa's OSMesa library (Debian:
``apt-get install -y libosmesa6``); :func:`unavailable` says what is missing.
Front faces only (the seed's cylinder seen from outside has no visible back faces);
ambient and background must be 0, as in the seed.
"""

from __future__ import annotations

import math
import os

import numpy as np

_GL = None  # (GL, osmesa, arrays) once imported


def _import_gl():
    """Import PyOpenGL on the OSMesa platform; raises ImportError/OSError with a reason."""
    global _GL
    if _GL is None:
        platform = os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        if platform != "osmesa":
            raise ImportError(f"PYOPENGL_PLATFORM is {platform!r}; the GL peer needs 'osmesa'")
        try:
            import OpenGL  # noqa: F401
        except ImportError:
            raise ImportError("PyOpenGL is not installed (pip install '.[peers]')") from None
        try:
            from OpenGL import GL, arrays, osmesa
            osmesa.OSMesaCreateContextExt  # resolves the library
        except Exception as exc:  # PyOpenGL raises many kinds when libOSMesa is absent
            raise ImportError("Mesa's OSMesa library was not found (Debian: apt-get install -y libosmesa6): "
                              f"{type(exc).__name__}: {exc}") from None
        _GL = (GL, osmesa, arrays)
    return _GL


def unavailable() -> str | None:
    """Why the GL peer cannot run here, or None when it can."""
    try:
        GL, osmesa, arrays = _import_gl()
        ctx = osmesa.OSMesaCreateContextExt(osmesa.OSMESA_RGBA, 24, 0, 16, None)
        if not ctx:
            return "OSMesaCreateContextExt(OSMESA_RGBA, depth 24, stencil 0, accum 16) failed"
        buf = arrays.GLubyteArray.zeros((4, 4, 4))
        try:
            if not osmesa.OSMesaMakeCurrent(ctx, buf, GL.GL_UNSIGNED_BYTE, 4, 4):
                return "OSMesaMakeCurrent failed"
            bits = int(GL.glGetIntegerv(GL.GL_ACCUM_RED_BITS))
            if bits < 16:
                return f"OSMesa gave an accumulation buffer of {bits} bits per channel, not 16"
        finally:
            osmesa.OSMesaDestroyContext(ctx)
    except (ImportError, OSError) as exc:
        return str(exc)
    except Exception as exc:  # a GL error from a broken installation
        return f"OSMesa/GL failed: {type(exc).__name__}: {exc}"
    return None


def _perspective(fov_y: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / math.tan(math.radians(fov_y) / 2)
    return np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]])


def _look_at(eye, target, up) -> np.ndarray:
    """gluLookAt's matrix, from clbump's view basis (rows r, u, f; GL looks down -f)."""
    from clbump.camera import view_basis

    m = np.eye(4)
    m[:3, :3] = view_basis(eye, target, up) * np.array([[1.0], [1.0], [-1.0]])
    m[:3, 3] = -m[:3, :3] @ np.asarray(eye, dtype=np.float64)
    return m


class GLPeer:
    """An OSMesa context of one size holding one mesh and height map.

    Parameters
    ----------
    mesh : clbump.Mesh
    height : (H, W) array_like
        Heights in [0, 1], row 0 = top of the image (v = 1).
    width, height_px : int
        Image size.
    """

    def __init__(self, mesh, height, width: int, height_px: int):
        GL, osmesa, arrays = _import_gl()
        self.GL, self.osmesa = GL, osmesa
        self.width, self.height = width, height_px
        self.ctx = osmesa.OSMesaCreateContextExt(osmesa.OSMESA_RGBA, 24, 0, 16, None)
        if not self.ctx:
            raise RuntimeError("OSMesaCreateContextExt(OSMESA_RGBA, 24, 0, 16) failed")
        self.buf = arrays.GLubyteArray.zeros((height_px, width, 4))
        if not osmesa.OSMesaMakeCurrent(self.ctx, self.buf, GL.GL_UNSIGNED_BYTE, width, height_px):
            raise RuntimeError("OSMesaMakeCurrent failed")
        self.accum_bits = int(GL.glGetIntegerv(GL.GL_ACCUM_RED_BITS))
        if self.accum_bits < 16:
            raise RuntimeError(f"no 16-bit accumulation buffer (got {self.accum_bits} bits)")
        self.renderer = GL.glGetString(GL.GL_RENDERER).decode()
        self.version = GL.glGetString(GL.GL_VERSION).decode()

        P = np.asarray(mesh.positions, dtype=np.float64)
        F = np.asarray(mesh.faces, dtype=np.int64)
        UV = np.asarray(mesh.uvs, dtype=np.float64)
        N = np.asarray(mesh.normals, dtype=np.float64)
        self.mesh = mesh
        self.positions = np.ascontiguousarray(P, dtype=np.float32)
        self.normals = np.ascontiguousarray(N, dtype=np.float32)
        self.uvs = np.ascontiguousarray(UV, dtype=np.float32)
        self.indices = np.ascontiguousarray(F.reshape(-1), dtype=np.uint32)
        lo, hi = P.min(axis=0), P.max(axis=0)
        self.centre, self.radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
        self._frames(P, F, UV, N, np.asarray(height).shape)

        h = np.ascontiguousarray(np.flipud(np.asarray(height, dtype=np.float32)))  # GL rows go up
        self.tex = GL.glGenTextures(1)
        GL.glBindTexture(GL.GL_TEXTURE_2D, self.tex)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
        GL.glTexImage2D(GL.GL_TEXTURE_2D, 0, GL.GL_LUMINANCE16, h.shape[1], h.shape[0], 0,
                        GL.GL_LUMINANCE, GL.GL_FLOAT, h)
        for p, v in ((GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR), (GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR),
                     (GL.GL_TEXTURE_WRAP_S, GL.GL_REPEAT), (GL.GL_TEXTURE_WRAP_T, GL.GL_REPEAT)):
            GL.glTexParameteri(GL.GL_TEXTURE_2D, p, v)
        GL.glTexEnvi(GL.GL_TEXTURE_ENV, GL.GL_TEXTURE_ENV_MODE, GL.GL_REPLACE)
        GL.glShadeModel(GL.GL_SMOOTH)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDisable(GL.GL_CULL_FACE)
        GL.glLightModelfv(GL.GL_LIGHT_MODEL_AMBIENT, (0.0, 0.0, 0.0, 1.0))
        GL.glLightfv(GL.GL_LIGHT0, GL.GL_AMBIENT, (0.0, 0.0, 0.0, 1.0))
        GL.glLightfv(GL.GL_LIGHT0, GL.GL_DIFFUSE, (1.0, 1.0, 1.0, 1.0))
        GL.glLightfv(GL.GL_LIGHT0, GL.GL_SPECULAR, (0.0, 0.0, 0.0, 1.0))
        GL.glMaterialfv(GL.GL_FRONT_AND_BACK, GL.GL_AMBIENT, (0.0, 0.0, 0.0, 1.0))
        GL.glMaterialfv(GL.GL_FRONT_AND_BACK, GL.GL_DIFFUSE, (1.0, 1.0, 1.0, 1.0))
        GL.glMaterialfv(GL.GL_FRONT_AND_BACK, GL.GL_SPECULAR, (0.0, 0.0, 0.0, 1.0))
        GL.glClearColor(0.0, 0.0, 0.0, 0.0)
        GL.glEnableClientState(GL.GL_VERTEX_ARRAY)
        GL.glVertexPointer(3, GL.GL_FLOAT, 0, self.positions)
        GL.glNormalPointer(GL.GL_FLOAT, 0, self.normals)
        GL.glViewport(0, 0, width, height_px)

    def _frames(self, P, F, UV, N, hshape):
        """Per-vertex tangent frames, mean |P_u|, |P_v| and the mean texel (once per mesh)."""
        p0, p1, p2 = P[F[:, 0]], P[F[:, 1]], P[F[:, 2]]
        t0, t1, t2 = UV[F[:, 0]], UV[F[:, 1]], UV[F[:, 2]]
        e1, e2, d1, d2 = p1 - p0, p2 - p0, t1 - t0, t2 - t0
        det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
        pu = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * inv
        pv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * inv
        lu, lv = np.linalg.norm(pu, axis=1), np.linalg.norm(pv, axis=1)
        ok &= (lu > 0) & (lv > 0)
        sums = np.zeros((len(P), 9))
        rows = np.concatenate([pu / np.where(ok, lu, 1)[:, None], pv / np.where(ok, lv, 1)[:, None],
                               lu[:, None], lv[:, None], np.ones((len(F), 1))], axis=1)[ok]
        for k in range(3):
            np.add.at(sums, F[ok, k], rows)
        T = sums[:, 0:3] - N * np.einsum("ij,ij->i", N, sums[:, 0:3])[:, None]
        T /= np.maximum(np.linalg.norm(T, axis=1), 1e-30)[:, None]
        B = np.cross(N, T)
        B *= np.where(np.einsum("ij,ij->i", B, sums[:, 3:6]) < 0, -1.0, 1.0)[:, None]
        count = np.maximum(sums[:, 8], 1)
        self.T, self.B = T.astype(np.float32), B.astype(np.float32)
        self.lengths = (sums[:, 6:8] / count[:, None]).astype(np.float32)
        area = np.where(ok, 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1), 0.0)
        H, W = hshape
        texel = np.sqrt(lu / W * lv / H)
        self.texel = float((area * texel).sum() / area.sum())

    def shiftcoords(self, scene) -> np.ndarray:
        """Texture coordinates shifted toward the light, (V, 2) float32 (the seed's shiftcoords)."""
        d = np.asarray(scene.light.to_light, dtype=np.float64)
        L = (d / np.linalg.norm(d)).astype(np.float32)
        Lx, Ly, Lz = self.T @ L, self.B @ L, self.normals @ L
        eps = np.float32(scene.shift * self.texel)
        with np.errstate(divide="ignore", invalid="ignore"):
            ds = np.where((Lz > 0) & (self.lengths[:, 0] > 0), eps * Lx / self.lengths[:, 0], 0)
            dt = np.where((Lz > 0) & (self.lengths[:, 1] > 0), eps * Ly / self.lengths[:, 1], 0)
        return np.ascontiguousarray(self.uvs + np.stack([ds, dt], axis=1), dtype=np.float32)

    def _draw(self):
        GL = self.GL
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
        GL.glDrawElements(GL.GL_TRIANGLES, len(self.indices), GL.GL_UNSIGNED_INT, self.indices)

    def render(self, scene) -> np.ndarray:
        """One frame of the recipe for ``scene`` (its camera, light, shift, albedo), (H, W) float32."""
        GL = self.GL
        if (scene.camera.width, scene.camera.height) != (self.width, self.height):
            raise ValueError("the GL peer's context has another size")
        if scene.ambient != 0 or scene.background != 0 or scene.light.type != "directional" or scene.samples != 1:
            raise ValueError("the GL peer renders directional light, ambient 0, background 0, samples 1")
        osmesa_ok = self.osmesa.OSMesaMakeCurrent(self.ctx, self.buf, GL.GL_UNSIGNED_BYTE, self.width, self.height)
        if not osmesa_ok:
            raise RuntimeError("OSMesaMakeCurrent failed")
        cam = scene.camera
        dist = float(np.linalg.norm(np.asarray(cam.eye) - self.centre))
        near = max(dist - 1.5 * self.radius, 1e-3 * self.radius)
        far = dist + 1.5 * self.radius
        GL.glMatrixMode(GL.GL_PROJECTION)
        GL.glLoadMatrixf(_perspective(cam.fov_y, cam.width / cam.height, near, far).T.astype(np.float32))
        GL.glMatrixMode(GL.GL_MODELVIEW)
        GL.glLoadMatrixf(_look_at(cam.eye, cam.target, cam.up).T.astype(np.float32))
        shifted = self.shiftcoords(scene)
        weight = scene.bump.scale / (scene.shift * self.texel)

        # passes 1 and 2: render the bump map, shift, re-render, subtract
        GL.glDisable(GL.GL_LIGHTING)
        GL.glEnable(GL.GL_TEXTURE_2D)
        GL.glEnableClientState(GL.GL_TEXTURE_COORD_ARRAY)
        GL.glDisableClientState(GL.GL_NORMAL_ARRAY)
        GL.glTexCoordPointer(2, GL.GL_FLOAT, 0, self.uvs)
        self._draw()
        GL.glAccum(GL.GL_LOAD, 0.5)
        GL.glTexCoordPointer(2, GL.GL_FLOAT, 0, shifted)
        self._draw()
        GL.glAccum(GL.GL_ACCUM, -0.5)
        GL.glAccum(GL.GL_MULT, float(weight))
        # pass 3: smooth shaded, lighting on, texturing off, add it
        GL.glDisable(GL.GL_TEXTURE_2D)
        GL.glDisableClientState(GL.GL_TEXTURE_COORD_ARRAY)
        GL.glEnableClientState(GL.GL_NORMAL_ARRAY)
        GL.glEnable(GL.GL_LIGHTING)
        GL.glEnable(GL.GL_LIGHT0)
        d = np.asarray(scene.light.to_light, dtype=np.float64)
        d /= np.linalg.norm(d)
        GL.glLightfv(GL.GL_LIGHT0, GL.GL_POSITION, (float(d[0]), float(d[1]), float(d[2]), 0.0))  # world, via view
        self._draw()
        GL.glAccum(GL.GL_ACCUM, 0.5)
        GL.glAccum(GL.GL_RETURN, float(2.0 * scene.albedo * scene.light.intensity))
        out = GL.glReadPixels(0, 0, self.width, self.height, GL.GL_RED, GL.GL_FLOAT)
        img = np.frombuffer(out, dtype=np.float32).reshape(self.height, self.width)
        return np.ascontiguousarray(img[::-1])

    def close(self):
        if self.ctx:
            self.osmesa.OSMesaDestroyContext(self.ctx)
            self.ctx = None


# -- the worker side: the peer runs in a spawned process of its own --------------------
#
# Mesa's llvmpipe and PoCL each carry an LLVM; loaded into one process they abort
# ("Option '...' registered more than once!"). The benchmark therefore drives the peer
# in a separate process (multiprocessing "spawn") through the two functions below.

_peers: dict = {}


def probe():
    """(reason it cannot run or None, {"renderer", "version", "accum_bits"})."""
    reason = unavailable()
    if reason is not None:
        return reason, {}
    GL, osmesa, arrays = _import_gl()
    ctx = osmesa.OSMesaCreateContextExt(osmesa.OSMESA_RGBA, 24, 0, 16, None)
    buf = arrays.GLubyteArray.zeros((4, 4, 4))
    osmesa.OSMesaMakeCurrent(ctx, buf, GL.GL_UNSIGNED_BYTE, 4, 4)
    info = {"renderer": GL.glGetString(GL.GL_RENDERER).decode(), "version": GL.glGetString(GL.GL_VERSION).decode(),
            "accum_bits": int(GL.glGetIntegerv(GL.GL_ACCUM_RED_BITS)),
            "pyopengl": __import__("OpenGL").__version__,
            "lp_num_threads": os.environ.get("LP_NUM_THREADS", f"unset (llvmpipe uses {os.cpu_count()} threads)")}
    osmesa.OSMesaDestroyContext(ctx)
    return None, info


def frame(scene):
    """Render one frame of ``scene`` (made current, mesh and texture loaded on first use).

    Returns (wall ms of the frame, (H, W) uint8): the colour buffer is 8-bit, so
    ``image / 255`` is exactly what ``glReadPixels`` gave as floats.
    """
    import time

    import clbump

    key = (scene.mesh_path, scene.transform, scene.bump.path, scene.camera.width, scene.camera.height)
    peer = _peers.get(key)
    if peer is None:
        for old in _peers.values():
            old.close()
        _peers.clear()
        mesh = clbump.load_mesh(scene.mesh_path)
        if scene.transform is not None:
            mesh = mesh.transformed(np.array(scene.transform))
        peer = _peers[key] = GLPeer(mesh, clbump.load_height_map(scene.bump.path),
                                    scene.camera.width, scene.camera.height)
    t0 = time.perf_counter()
    img = peer.render(scene)
    ms = (time.perf_counter() - t0) * 1e3
    return ms, np.round(img * 255).astype(np.uint8)
