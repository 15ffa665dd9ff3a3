"""``render(scene)``: the public entry point, and the report every render returns."""

from __future__ import annotations

import os
import time
import weakref
from dataclasses import dataclass, field, fields
from operator import attrgetter
from typing import Callable, NamedTuple

import numpy as np

from . import pipeline as P
from .errors import InputError
from .geometry import FLOAT32_TINY, norm3
from .memory import check_memory
from .mesh import Mesh, load_mesh
from .runtime import Runtime, get_runtime
from .scene import Light, Scene
from .textures import load_height_map


@dataclass
class RenderReport:
    """What a render did (``SCENE.md``, "What a renderer reports").

    Attributes
    ----------
    method : str
    passes : list of str
        Image-space passes run per sample, in order.
    stage_ms : dict of str to float
        Device time per pipeline stage from profiling events (``setup``, which
        includes the vertex transform, ``bin``, ``rasterize``, the passes, ``readback``) and host time of the
        host-side stages (``load`` of files and upload, ``build`` of kernels), ms. Read from the
        events when first asked for: reading them costs ~25 us, a twentieth of a 256 x 256 frame.
    events : pipeline.Events
        The frame's profiling events, by stage.
    host_ms : dict of str to float
        The host-side stages' times (``load``, ``build``), ms.
    wall_ms : float
        Host wall time of the frame, from the first launch to the image in
        numpy (kernel builds excluded).
    triangles : int
        Triangles in the mesh.
    drawn, clipped, culled : int
        Triangles fully in front of the near plane and on screen; crossing the
        near plane (partly drawn); not drawn at all (zero area on screen, wholly
        before the near plane, or off-screen). drawn + clipped + culled = triangles.
    degenerate_uv : int
        Triangles with (near) zero UV area, shaded without bump.
    frameless_vertices : int or None
        Vertices left with no tangent (emboss/normalmap), given a valid frame; None where no
        frames were built (blinn, and emboss without a bump: its Gouraud pass needs none).
    width, height, samples : int
    device : str
    tile_pairs : int
        (triangle, 8x8 tile) pairs binned for the tiled rasterizer this frame.
    reused_visibility : bool
        The frame shaded the previous frame's visibility buffer (same mesh, size and
        camera): no setup, binning or rasterization ran.
    image_in_place : bool
        The kernels wrote the image into the returned array, and it was not read back
        (``runtime.images_in_host_memory``).
    """

    method: str
    passes: list
    events: P.Events = field(repr=False, compare=False)
    host_ms: dict
    triangles: int
    drawn: int
    clipped: int
    culled: int
    degenerate_uv: int
    frameless_vertices: int | None
    width: int
    height: int
    samples: int
    device: str
    wall_ms: float = 0.0
    tile_pairs: int = 0
    reused_visibility: bool = False
    image_in_place: bool = False
    notes: list = field(default_factory=list)
    _stage_ms: dict | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def stage_ms(self) -> dict:
        """Device and host time per stage, ms (see the class's attributes)."""
        if self._stage_ms is None:
            self._stage_ms = {**self.events.milliseconds(), **self.host_ms}
        return self._stage_ms

    @property
    def frame_ms(self) -> float:
        """Device time of the per-frame stages, the readback included."""
        return sum(v for k, v in self.stage_ms.items() if k not in ("load", "build"))

    def summary(self) -> str:
        lines = [
            f"method {self.method}, {self.width}x{self.height}, samples {self.samples}, passes: {', '.join(self.passes)}",
            f"triangles {self.triangles}: drawn {self.drawn}, clipped {self.clipped}, culled {self.culled}; "
            f"degenerate-UV {self.degenerate_uv}"
            + ("" if self.frameless_vertices is None else f"; frameless vertices {self.frameless_vertices}"),
            "stages (ms): " + ", ".join(f"{k} {v:.2f}" for k, v in self.stage_ms.items())
            + (" (visibility of the previous frame: same camera)" if self.reused_visibility else ""),
            f"frame: {self.frame_ms:.2f} ms of kernels and readback, {self.wall_ms:.2f} ms wall, on {self.device}",
        ]
        return "\n".join(lines + self.notes)


class Renderer:
    """Holds device state across renders: meshes, textures, frames, kernels.

    A second render of the same mesh at the same size uploads nothing but the
    light and camera (kernel arguments) and allocates nothing.

    Parameters
    ----------
    runtime : Runtime, optional
    fused : bool
        emboss runs its passes in one kernel, the accumulator in a register
        (default), or one kernel per pass into an accumulation buffer with atomic
        adds, as glAccum does. Both give the same bits.
    reuse_visibility : bool
        A frame whose mesh, size and camera are those of the frame before (one
        sample per pixel) skips setup, binning and rasterization and shades the
        visibility buffer it already has: an animated light costs only the shading.
        Where such a frame's scene differs from the last one's only in the light's
        direction or position, it also enqueues that frame's kernels and arguments
        again, with the new light bound in. The image is the same bits either way.
    lanes : {None, 1, 8, "gather"}
        How the shading kernels are built (``pipeline.SHADING_BUILDS``): one pixel per
        work-item; 8 pixels (4 x 2) in float8 lanes, one triangle's lanes at a time; or
        "gather", those 8 at once, each lane loading its own triangle. None (default)
        chooses per frame (``pipeline.shading_build``: 8 where triangles cover more than
        48 image pixels each, 16 where the taps are gathered, "gather" where they are
        smaller). The image is the same bits either way.

    Notes
    -----
    A scene's mesh and height-map files are uploaded once per version of the file: its
    modification time, size and inode (``_file_stamp``), so a file rewritten or replaced
    between renders is read again. A file this renderer has seen is not looked at before the
    frame's commands are enqueued but while they run: if it changed, the frame is drawn again
    from the new file before ``render`` returns. Either way the image is that of the files as
    they were during the call; the two ``stat`` calls before the first enqueue had cost a
    light-only frame at 256 x 256 18-29 us of its 0.44-0.49 ms, after it 0-11 us
    (bench/RESULTS.md, thirty-first session).
    """

    def __init__(self, runtime: Runtime | None = None, fused: bool = True, reuse_visibility: bool = True,
                 lanes: int | None = None):
        if lanes not in (None, *P.SHADING_BUILDS):
            raise ValueError(f"lanes must be None, 1, 8 or 'gather', got {lanes!r}")
        self.rt = runtime or get_runtime()
        self.fused = fused  # emboss: all passes in one kernel (same bits as separate passes)
        self.lanes = lanes
        self.reuse_visibility = reuse_visibility
        self._meshes: dict = {}          # by (path, version, transform) (_upload_key), or ("<array>", id)
        self._textures: dict = {}        # of height-map files, by (path, version)
        self._array_textures: list = []  # (heights, texture) of height arrays, the newest last
        self._images = ImagePool(align=self.rt.base_align)
        self._host_images_checked = False  # the first frame written into its array is checked (render)

    # -- inputs -------------------------------------------------------------
    def mesh_for(self, scene: Scene, need_derivatives: bool, assumed: list | None = None) -> P.DeviceMesh:
        """The device mesh of ``scene.mesh_path`` (and transform), uploaded once per version of
        the file (``assumed``: see ``_upload_key``)."""
        key = _upload_key(self._meshes, scene.mesh_path, (scene.transform,), assumed)
        dm = self._meshes.get(key)
        if dm is None:
            mesh = load_mesh(scene.mesh_path, need_uvs=scene.bump is not None)
            if scene.transform is not None:
                mesh = mesh.transformed(np.array(scene.transform))
            _make_room(self._meshes, key)
            dm = self._meshes[key] = P.upload_mesh(self.rt, mesh, need_derivatives)
        elif need_derivatives:
            P.upload_derivatives(self.rt, dm)  # on the mesh already there: its frames and buffers stay
        return dm

    def device_mesh(self, mesh: Mesh, need_derivatives: bool = True) -> P.DeviceMesh:
        """Upload (once) a Mesh given as arrays."""
        key = ("<array>", id(mesh))
        dm = self._meshes.get(key)
        if dm is None or dm.mesh is not mesh:
            _bound(self._meshes)
            dm = self._meshes[key] = P.upload_mesh(self.rt, mesh, need_derivatives)
        elif need_derivatives:
            P.upload_derivatives(self.rt, dm)
        return dm

    def texture_for(self, path: str, assumed: list | None = None) -> P.HeightTexture:
        """The device texture of the height-map file ``path``, uploaded once per version of the
        file (``assumed``: see ``_upload_key``)."""
        key = _upload_key(self._textures, path, (), assumed)
        tex = self._textures.get(key)
        if tex is None:
            heights = load_height_map(path)
            _make_room(self._textures, key)
            tex = self._textures[key] = P.HeightTexture(self.rt, heights)
        return tex

    def texture_from_array(self, h) -> P.HeightTexture:
        """The device texture of a height array, uploaded once per content.

        An array equal bit for bit to one of the last few given reuses its texture, so an
        array changed in place is uploaded again. The texture keeps its own copy of the
        heights to compare with (and to pad and derive maps from later), not the caller's
        array. Comparing costs ~0.05 ms a frame for a 320 x 1024 map; hashing it, as
        before, took ~1.8 ms.
        """
        shape = np.shape(h)
        if len(shape) == 2 and (shape[0] + 2 * P.TEX_PAD) * (shape[1] + 2 * P.TEX_PAD) > P.MAX_TEXTURE_TEXELS:
            raise ValueError(f"height_map of shape {shape} is too large: the kernels index a texture's texels, "
                             f"its border included, in 32 bits (at most {P.MAX_TEXTURE_TEXELS})")
        a = np.ascontiguousarray(h, dtype=np.float32)
        for heights, tex in reversed(self._array_textures):
            if heights.shape == a.shape and np.array_equal(heights.view(np.uint32), a.view(np.uint32)):
                return tex
        if a.ndim != 2 or a.size == 0 or not np.isfinite(a).all():
            raise ValueError(f"height_map must be a finite, non-empty 2-D array, got shape {a.shape}")
        if a.min() < 0.0 or a.max() > 1.0:
            # (an 8-bit image's array as it is, 0-255, had drawn bumps 255 times as high, without a word)
            raise ValueError(f"height_map values must lie in [0, 1] (SCENE.md), got {np.min(h):g} to {np.max(h):g}"
                             + (f" in a {np.asarray(h).dtype} array: divide it by {np.iinfo(np.asarray(h).dtype).max}"
                                if np.issubdtype(np.asarray(h).dtype, np.integer) else ""))
        tex = P.HeightTexture(self.rt, a.copy())
        self._array_textures = self._array_textures[-3:] + [(tex.data, tex)]  # the last few arrays' textures
        return tex

    def frame_for(self, dm: P.DeviceMesh, width: int, height: int) -> P.Frame:
        """Working buffers for this mesh at this size, kept with the mesh (so they live
        and die with it) and reused by every frame of that size."""
        frames = dm.extras.setdefault("frame_buffers", {})
        fr = frames.get((width, height))
        if fr is None:
            if len(frames) >= 4:
                frames.clear()
            fr = frames[width, height] = P.Frame(self.rt, dm.n_faces, width, height, self.lanes)
        return fr

    # -- the render ---------------------------------------------------------
    def render(self, scene: Scene, mesh: Mesh | None = None, height_map: np.ndarray | None = None,
               announce: Callable[[], None] | None = None):
        """Render a scene; see :func:`clbump.render`. ``announce``, if given, is called once every
        input is read, uploaded and checked (the camera's view too), before any kernel is built or
        enqueued: whatever it says comes after every :class:`InputError` this render can raise."""
        return self._render(scene, mesh, height_map, [], announce)

    def _render(self, scene: Scene, mesh: Mesh | None, height_map: np.ndarray | None, assumed: list | None,
                announce: Callable[[], None] | None = None):
        """``render``; ``assumed``, a list, takes the files uploaded before to be as they were,
        and looks at them once the frame is enqueued (``_upload_key``); None looks at them first."""
        host = {}
        t0 = time.perf_counter()
        dm, tex = self._inputs(scene, mesh, height_map, assumed)
        host["load"] = (time.perf_counter() - t0) * 1e3
        if announce is not None:
            _projection(scene, dm)  # the view's checks, which a frame makes once it records its setup
            announce()

        build0 = self.rt.build_seconds
        t_frame = time.perf_counter()
        frame = self.frame_for(dm, scene.camera.width, scene.camera.height)
        image = self._images.take(frame.height, frame.width)
        # One sample a pixel: where the device's memory is the host's, the shading kernels
        # write this array itself, and no readback command runs (runtime.images_in_host_memory).
        # The first such frame starts with every pixel unwritten and must end with none.
        direct = scene.samples == 1 and self.rt.host_images
        check = direct and not self._host_images_checked
        if check:
            image.view(np.uint32).fill(UNWRITTEN)
        while True:
            ev = P.Events(self.rt)
            target, kept = self._images.device_buffer(image, self.rt.host_buffer) if direct else (None, False)
            image_buf, passes, frameless, reused = self._run_frame(scene, dm, tex, frame, ev, target)
            if reused:  # no setup ran: the counts are those the visibility was drawn with
                counts = frame.visibility_counts
            else:
                counts = np.empty(4, dtype=np.int32)
                ev.copy("readback", counts, frame.counts)
            if not direct:
                ev.copy("readback", image, image_buf)
            last = ev.submit()  # the frame's commands, enqueued together
            changed = bool(assumed) and _changed(assumed)  # while they run
            assumed = None
            # while they run too, where its counts are known (the visibility's): the report
            report = None
            if reused:
                report = self._report(scene, dm, frame, ev, host, passes, frameless, counts, reused, direct)
            last.wait()  # and every one done
            if target is not None and not kept:
                target.release()
            if changed:  # a file is not the one the frame was drawn from: draw it again, from the file as it is
                del image  # (its memory free for the frame drawn again)
                return self._render(scene, mesh, height_map, None)
            if counts[3] <= frame.bin_capacity:
                break
            # more (triangle, tile) pairs than bins: grow them and draw the frame again
            frame.grow_bins(self.rt, int(counts[3] * 1.25) + 1024)
        if check:
            if np.any(image.view(np.uint32) == UNWRITTEN):  # the device kept the buffer elsewhere
                self.rt.host_images = False
                return self.render(scene, mesh, height_map)
            self._host_images_checked = True
        if scene.samples == 1:  # the buffer holds this camera's pixel centres: a light-only frame reuses it
            frame.visibility_of, frame.visibility_counts = scene.camera, counts
        if report is None:  # the counts were read back with the image
            report = self._report(scene, dm, frame, ev, host, passes, frameless, counts, reused, direct)
        wall_ms = (time.perf_counter() - t_frame) * 1e3
        build = (self.rt.build_seconds - build0) * 1e3
        if build > 0:
            host["build"] = build  # (the report's host_ms: its stage_ms are read on first use)
        report.wall_ms = wall_ms - build
        return image, report

    def _report(self, scene, dm, frame, ev, host, passes, frameless, counts, reused, direct) -> RenderReport:
        """The frame's RenderReport, but for its wall time. Made while a light-only frame's
        kernels run (its counts are those the visibility was drawn with), not after them: the
        report took 3-6 us of the Python after a 256 x 256 frame's wait (bench/RESULTS.md,
        thirty-second session)."""
        return RenderReport(
            method=scene.method, passes=passes, events=ev, host_ms=host, triangles=dm.n_faces,
            drawn=dm.n_faces - int(counts[1]) - int(counts[2]), clipped=int(counts[1]), culled=int(counts[2]),
            degenerate_uv=dm.degenerate_uv, frameless_vertices=frameless,
            width=frame.width, height=frame.height, samples=scene.samples, device=self.rt.describe(),
            tile_pairs=int(counts[3]), reused_visibility=reused, image_in_place=direct,
            notes=list(dm.mesh.notes),
        )

    def _inputs(self, scene: Scene, mesh: Mesh | None, height_map: np.ndarray | None, assumed: list | None = None):
        """The scene's device mesh and height texture (None without a bump), uploaded once and
        checked: (DeviceMesh, HeightTexture or None). ``assumed``: see ``_upload_key``."""
        # P_u, P_v per triangle: only blinn's perturbation needs them on the device
        bumped = (scene.bump is not None or height_map is not None) and scene.method == "blinn"
        dm = self.device_mesh(mesh, bumped) if mesh is not None else self.mesh_for(scene, bumped, assumed)
        tex = None
        if height_map is not None:
            tex = self.texture_from_array(height_map)
        elif scene.bump is not None:
            tex = self.texture_for(scene.bump.path, assumed)
        if tex is not None and scene.bump is None:
            raise ValueError("a height_map needs scene.bump (its scale and wrap)")
        if (scene.camera.width, scene.camera.height) not in dm.extras.get("frame_buffers", {}):
            # before this size's buffers are allocated; a frame that reuses them needs no more
            check_memory(scene, dm.n_vertices, dm.n_faces, None if tex is None else (tex.height, tex.width))
        if tex is not None and abs(scene.bump.scale) > P.MAX_BUMP_SCALE_RADII * dm.radius > 0:
            raise InputError(scene.source, f"bump scale {scene.bump.scale:g} is more than 2^20 (about 1e6) times the "
                                           f"mesh's bounding radius {dm.radius:.6g}: too large to render in float32")
        if tex is not None and dm.n_faces and dm.degenerate_uv == dm.n_faces and scene.bump.scale != 0:
            raise InputError(dm.mesh.source, f"all {dm.n_faces} triangles have zero UV area (or UV edges past "
                                             "float64's range); bump mapping needs a UV parameterization")
        # (once per texture, shift and scale on this mesh, not every frame: it took 1.2 us of each)
        if tex is not None and scene.method == "emboss" and \
                dm.extras.get("shift_checked") != (tex, scene.shift, scene.bump.scale):
            if 0 < P.emboss_shift_length(scene, dm, tex) < FLOAT32_TINY:
                # emboss's bump term is (F(s, t) - F(s + ds, t + dt)) / eps in float32: 1/eps overflows
                texel = P.cached_mean_texel(dm, tex) / (dm.radius / dm.unit)  # (in bounding radii)
                raise InputError(dm.mesh.source, f"the mean texel is {texel:.3g} of the mesh's bounding radius (its "
                                                 f"UVs repeat the height map that densely): emboss's shift of "
                                                 f"{scene.shift:g} texels is too short for float32 (blinn and "
                                                 "normalmap render it)")
            dm.extras["shift_checked"] = (tex, scene.shift, scene.bump.scale)
        return dm, tex

    def record(self, scene: Scene, mesh: Mesh | None = None, height_map: np.ndarray | None = None) -> P.Events:
        """The commands of a first frame of ``render(scene, mesh, height_map)``, recorded in a
        ``pipeline.Events`` and not enqueued; the mesh's own work (its tangent frames, derived
        textures) is launched as ``render`` launches it. For ``warmup.kernel_launches``, whose
        runtime builds and runs none of them."""
        dm, tex = self._inputs(scene, mesh, height_map)
        frame = self.frame_for(dm, scene.camera.width, scene.camera.height)
        ev = P.Events(self.rt)
        self._run_frame(scene, dm, tex, frame, ev)
        return ev

    def triangle_ids(self, scene: Scene, mesh: Mesh | None = None) -> np.ndarray:
        """Visible triangle per pixel centre, (H, W) int64, -1 for background.

        Runs the setup, bin and rasterize stages only: what the shading
        passes see, for tests and debugging.
        """
        dm = self.device_mesh(mesh, False) if mesh is not None else self.mesh_for(scene, False)
        frame = self.frame_for(dm, scene.camera.width, scene.camera.height)
        ev = P.Events(self.rt)
        counts = np.empty(4, dtype=np.int32)
        while True:
            proj = _projection(scene, dm)
            P.setup(self.rt, dm, proj, frame, ev)
            P.bin_triangles(self.rt, dm, frame, ev)
            P.rasterize(self.rt, dm, frame, proj, P.sample_offsets(1)[0], ev)
            ev.copy("readback", counts, frame.counts)
            ev.submit().wait()
            if counts[3] <= frame.bin_capacity:
                break
            frame.grow_bins(self.rt, int(counts[3] * 1.25) + 1024)
        frame.visibility_of, frame.visibility_counts = scene.camera, counts
        keys = np.empty(frame.width * frame.height, dtype=np.uint64)
        self.rt.cl.enqueue_copy(self.rt.queue, keys, frame.vis, is_blocking=True)
        ids = (keys & np.uint64(0xFFFFFFFF)).astype(np.int64)
        ids[keys == np.uint64(0xFFFFFFFFFFFFFFFF)] = -1
        return ids.reshape(frame.height, frame.width)

    def _run_frame(self, scene, dm, tex, frame, ev, target=None):
        """Record one frame's stages in ``ev``, the image into ``target`` (a buffer around the host
        array, one sample a pixel) or the frame's own buffer; returns (image buffer, passes,
        frameless vertices, whether it shaded the visibility buffer it had)."""
        rt = self.rt
        k = scene.samples
        # Visibility depends on the mesh, the camera and the sample grid, not on the light:
        # when only the light moved since the last frame (one sample per pixel), the
        # visibility buffer and the setup data it points into are still right. The caller
        # marks the buffer valid again once the frame has fitted its bins.
        reuse = self.reuse_visibility and k == 1 and frame.visibility_of == scene.camera
        frame.visibility_of = None
        n = frame.width * frame.height
        if k > 1:
            out = frame.get(rt, "supersample", 4 * n)
        else:
            out = frame.get(rt, "image", 4 * n) if target is None else target
        light = P.light_vector(scene, dm)
        # A frame whose scene is the last frame's of its kind (light-only, or full) but for the
        # light's direction or position and, in a full frame, the camera's pose would record
        # that frame's commands but for the light vector, the image and the projection (P.Projection):
        # it records those again with these bound in (Frame.light_plan, Frame.full_plan), and
        # the kernels and their arguments are not chosen anew. The Python of a 256 x 256 frame
        # of the sphere's emboss took 40 us so, 90 us before (light-only, its enqueues stubbed
        # out; the AMD EPYC).
        bound = {"light": light, "out": out}
        if not reuse:
            proj = _projection(scene, dm)
            bound.update(proj._asdict())  # its rows "m0"-"m2", "depth_ref", "near" and "u_near"
        key = self._plan_key(scene, target is None, frame.bin_capacity)
        kept = frame.light_plan if reuse else frame.full_plan
        if kept is not None and kept.key == key and kept.mesh is dm and kept.texture is tex:
            ev.replay(kept.plan, bound)
            return out, list(kept.passes), kept.frameless, reuse
        if not reuse:
            P.setup(rt, dm, proj, frame, ev, k)
            P.bin_triangles(rt, dm, frame, ev)
        if k > 1:
            ev.launch("accum", rt.kernel("accum.cl", "accum_clear"), n, out, np.int32(n))
        passes, frameless = [], None
        # the per-vertex light (emboss's shifts, normalmap's tangent-space light): once a frame,
        # whatever the sample offset
        # (blinn has none; where it is computed at the shading's corners, no pass: P.light_at_corners)
        vertex_light = None
        at_corners = P.light_at_corners(frame, dm, k, scene.method, self.fused)
        if scene.method == "emboss" and not at_corners:
            vertex_light = P.shift_coords(rt, scene, dm, tex, frame, light, ev)
        elif scene.method == "normalmap" and not at_corners:
            vertex_light = P.tangent_lights(rt, scene, dm, frame, light, ev)
        for offset in P.sample_offsets(k):
            if not reuse:
                P.rasterize(rt, dm, frame, proj, offset, ev, k)
            if scene.method == "blinn":
                P.shade_blinn(rt, scene, dm, tex, frame, light, offset, out, 1.0 / (k * k), ev)
                passes = ["blinn"]
            elif scene.method == "emboss":
                passes = P.emboss_passes(rt, scene, dm, tex, frame, vertex_light, offset, out, 1.0 / (k * k), ev,
                                         self.fused, light)
            else:
                passes = P.shade_normalmap(rt, scene, dm, tex, frame, vertex_light, offset, out, 1.0 / (k * k), ev,
                                           light)
        if scene.method == "emboss":
            frameless = P.emboss_frames(rt, scene, dm, tex).frameless
        elif scene.method == "normalmap":
            frameless = P.tangent_frames(rt, dm).frameless
        recorded = ev.plan(bound)
        plan = FramePlan(key, dm, tex, recorded, passes, frameless) if recorded is not None else None
        if reuse:
            frame.light_plan = plan
        else:
            frame.full_plan = plan
        return out, passes, frameless, reuse

    def _plan_key(self, scene, image_copied: bool, bin_capacity: int) -> tuple:
        """What a frame's commands depend on, but for the light vector, the image they write
        into and (a full frame) the projection (P.Projection): every field of the scene but the light's
        direction and position and the camera (whose size is the Frame's own, which keeps the
        plans, and whose pose reaches only the projection), how this renderer runs its
        passes, and the bins' capacity (Frame.grow_bins makes new bins)."""
        return (_SCENE_BUT_LIGHT_AND_CAMERA(scene), _LIGHT_BUT_WHERE(scene.light), self.fused, self.lanes,
                image_copied, bin_capacity)


def _projection(scene: Scene, dm: P.DeviceMesh) -> P.Projection:
    """``P.projection`` of the scene's camera, once the eye is found near enough the mesh
    (``P.MAX_EYE_DISTANCE_RADII``) and the view wide enough (``P.MAX_ZOOM``); :class:`InputError`
    naming the scene where it is not."""
    (x, y, z), (cx, cy, cz) = scene.camera.eye, dm.centre.tolist()
    # (its largest coordinate from the centre, not its norm: 6 us less a full frame)
    if max(abs(x - cx), abs(y - cy), abs(z - cz)) > P.MAX_EYE_DISTANCE_RADII * dm.radius > 0:
        far = norm3(np.subtract(scene.camera.eye, dm.centre)) / dm.radius
        raise InputError(scene.source, f"camera.eye is {far:.3g} times the mesh's bounding radius from its centre, "
                                       "more than 2^110 (about 1e33): too far to render in float32")
    proj = P.projection(scene.camera, dm)
    if proj.zoom > P.MAX_ZOOM:
        per_radius = dm.radius / dm.unit  # (the zoom is in pixels per mesh unit)
        raise InputError(scene.source, f"camera.fov_y {scene.camera.fov_y:g} magnifies the mesh to "
                                       f"{proj.zoom * per_radius:.3g} pixels per bounding radius at its centre, more "
                                       f"than {P.MAX_ZOOM * per_radius:.2g}: too narrow to rasterize in float32")
    return proj


# the fields of a frame's key (_plan_key), as tuples (attrgetter of two names or more)
_SCENE_BUT_LIGHT_AND_CAMERA = attrgetter(*(f.name for f in fields(Scene) if f.name not in ("light", "camera")))
_LIGHT_BUT_WHERE = attrgetter(*(f.name for f in fields(Light) if f.name not in ("to_light", "position")))


class FramePlan(NamedTuple):
    """A frame's commands (``Frame.light_plan``, ``Frame.full_plan``), for the next frame of
    its kind of the same ``key`` (``Renderer._plan_key``), mesh and texture (held, not only
    compared, so that no other object can take their ids) to record again."""

    key: tuple
    mesh: P.DeviceMesh
    texture: P.HeightTexture | None
    plan: P.Plan  # the commands, "light", "out" (and a full frame's P.Projection) in its slots
    passes: list
    frameless: int | None


UNWRITTEN = np.uint32(0x7FC0DEAD)  # a NaN: no shading kernel writes one


def aligned_empty(shape: tuple[int, int], align: int) -> np.ndarray:
    """An uninitialised float32 array of ``shape`` whose data starts on a multiple of
    ``align`` bytes (a device buffer made from it needs the device's base alignment; numpy
    aligns to 16)."""
    n = 4 * shape[0] * shape[1]
    raw = np.empty(n + align, dtype=np.uint8)
    start = -raw.__array_interface__["data"][0] % align  # (``ctypes.data`` takes 3 us)
    return raw[start:start + n].view(np.float32).reshape(shape)


class ImagePool:
    """The host arrays that ``render`` returns its images in, their memory reused once no
    array made from it is left, and with each kept memory the device buffer around it.

    A large new array comes from the system as fresh pages, which the OS zeroes when the
    image copy first writes them: into a new 4096 x 4096 array (64 MB) the copy took 8.9 ms,
    into one written before 4.1 ms, and 0.98 against 0.87 ms at 2048 x 2048 (at 1024 x 1024,
    0.153 and 0.146: malloc reuses its own memory there). And where the kernels write the
    image into the array itself, a frame wraps it in a device buffer: kept with the memory,
    that buffer is made once, not each frame, and a new array's slicing goes too (light-only
    frames at 256 x 256 took 0.97-0.99 of their wall time: bench/RESULTS.md, nineteenth
    session). So images of ``min_bytes`` or more (all, by default) come from kept memory,
    ``per_shape`` arrays' worth for each of the last ``shapes`` shapes: two, so that ``image =
    render(...)`` in a loop, which still holds the last image while the next is drawn,
    alternates between them.

    Each image handed out is made from a ``_Lease`` of the memory: the image, and every view
    of it (numpy keeps the lease as their ``base``), hold the lease, and the memory is reused
    only when the lease is gone. So an image once returned never changes, and the test does
    not depend on reference counts, which interpreters count differently.
    """

    def __init__(self, min_bytes: int = 0, per_shape: int = 2, shapes: int = 2, align: int = 128):
        self.min_bytes, self.per_shape, self.shapes, self.align = min_bytes, per_shape, shapes, align
        self._kept: dict[tuple[int, int], list[_Kept]] = {}  # by shape, the most recent shape last

    def take(self, height: int, width: int) -> np.ndarray:
        """A (height, width) float32 array that nothing else uses (its values undefined)."""
        if 4 * height * width < self.min_bytes:
            return aligned_empty((height, width), self.align)
        shape = (height, width)
        kept = self._kept.pop(shape, [])
        self._kept[shape] = kept  # now the most recent
        while len(self._kept) > self.shapes:  # the oldest shape's memory goes with its last image
            self._kept.pop(next(iter(self._kept)))
        for entry in kept:
            if entry.lease() is None:
                return entry.lend()
        entry = _Kept(aligned_empty(shape, self.align))
        if len(kept) < self.per_shape:
            kept.append(entry)
        return entry.lend()

    def device_buffer(self, image: np.ndarray, make) -> tuple:
        """(buffer, kept): the device buffer around ``image``'s memory, ``make(array)``. For
        kept memory made once and kept with it (``kept`` True); for any other image made anew,
        the caller's to release."""
        memory = image.base.memory if isinstance(image.base, _Lease) else None
        for entry in self._kept.get(image.shape, ()):
            if entry.memory is memory:
                if entry.buffer is None:
                    entry.buffer = make(memory)
                return entry.buffer, True
        return make(image), False


class _Kept:
    """An ImagePool's memory for one image at a time: the array, a weak reference to the
    ``_Lease`` of the image made from it last (None before the first), the device buffer
    around it (None until a frame asks for one) and its ``__array_interface__``, kept: numpy
    builds a new dict (~3 us) each time it is asked."""

    __slots__ = ("memory", "lease", "buffer", "interface")

    def __init__(self, memory: np.ndarray):
        self.memory, self.lease, self.buffer, self.interface = memory, None, None, memory.__array_interface__

    def lend(self) -> np.ndarray:
        """A new image of this memory (whose lease this entry now follows)."""
        lease = _Lease(self.memory, self.interface)
        self.lease = weakref.ref(lease)
        return np.asarray(lease)


class _Lease:
    """An array's memory as lent to one image: the image and its views keep it (as their
    ``base``), and with it the memory, alive."""

    __slots__ = ("memory", "__array_interface__", "__weakref__")

    def __init__(self, memory: np.ndarray, interface: dict):
        self.memory = memory
        self.__array_interface__ = interface  # memory's (_Kept.interface)


def _upload_key(cache: dict, path: str, rest: tuple, assumed: list | None) -> tuple:
    """The key ``(path, version, *rest)`` of the file ``path``'s upload in ``cache``. A cache
    holds one version of a file (``_make_room``), the one its renderer saw last:
    with a list ``assumed`` and an upload of ``path`` there, that version, and ``(path,
    version)`` appended to the list, to be looked at once the frame is enqueued (``_changed``);
    else the file's version now (``_file_stamp``)."""
    if assumed is not None:
        for key in cache:
            if key[0] == path and key[2:] == rest:
                assumed.append((path, key[1]))
                return key
    return (path, _file_stamp(path), *rest)


def _changed(assumed: list) -> bool:
    """Whether a file taken to be a version (``_upload_key``) is another one now."""
    return any(_file_stamp(path) != version for path, version in assumed)


def _bound(cache: dict, keep: int = 8) -> None:
    """Forget a cache's oldest uploads (and their device buffers), so that one more leaves
    ``keep``."""
    while len(cache) >= keep:
        cache.pop(next(iter(cache)))


def _make_room(cache: dict, key: tuple) -> None:
    """Before a file's upload under ``key`` (``(path, version, ...)``) is made: drop the uploads
    of the file's other versions (a file rewritten while a renderer runs is not kept on the
    device once per version), then the cache's oldest (``_bound``), so that their device memory
    is free first."""
    for old in [k for k in cache if k[0] == key[0] and k[1] != key[1]]:
        del cache[old]
    _bound(cache)


def _file_stamp(path: str) -> tuple | None:
    """A version of the file at ``path``: (modification time in ns, size, inode), None where it
    cannot be stat-ed (the load then says why). The size and inode also tell a file rewritten
    within one tick of the file system's clock, or replaced by a rename."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size, st.st_ino


_default_renderer: Renderer | None = None


def default_renderer() -> Renderer:
    global _default_renderer
    if _default_renderer is None:
        _default_renderer = Renderer()
    return _default_renderer


def render(scene: Scene, mesh: Mesh | None = None, height_map: np.ndarray | None = None):
    """Render a scene with its method.

    Parameters
    ----------
    scene : Scene
        From :func:`clbump.load_scene` (or :func:`clbump.scene_from_dict`).
    mesh : Mesh, optional
        Use these arrays instead of loading ``scene.mesh_path`` (as they are:
        ``scene.transform`` applies to the loaded file only; use ``Mesh.transformed``).
    height_map : (H, W) array_like, optional
        Use these heights in [0, 1] instead of loading ``scene.bump.path``
        (``scene.bump`` still gives scale and wrap); ValueError outside [0, 1].

    Returns
    -------
    image : (height, width) float32
        Values in [0, 1] (``SCENE.md``, "Image"), row 0 at the top. The caller's own: no
        later render writes into it while anything refers to it (an image's memory is
        reused once let go: ``ImagePool``).
    report : RenderReport

    Raises
    ------
    InputError
        A file named by the scene is missing or bad.
    """
    return default_renderer().render(scene, mesh, height_map)
