"""The OpenCL pipeline: a few composable stages with array contracts.

::

    upload_mesh   Mesh -> DeviceMesh          once per mesh (positions relative to its centre, in its unit)
    setup         DeviceMesh, camera -> edges, local edges (with the faces), depth planes
                  (3 nf, 4 nf, nf, 4) float32, bbox (nf, 4), masks of the large triangles (nf / 8,) uint8, counts;
                  corners projected to homogeneous pixel coords (where triangles are
                  pixel-sized, it also draws the small ones into vis: Frame.small_in_setup)
    bin           masks, bbox, edges -> tile offsets, bins: large triangles by the 8x8 tiles they touch
    rasterize     edges, bins -> vis          (H W,) uint64 keys: depth_key(u) << 32 | triangle (raster.cl)
    shade_*       vis -> image / accumulation (H W,) float32, in image space

Every method reuses setup, bin and rasterize; only the image-space passes
differ (``shade_blinn``, gathered after the per-mesh ``corner_records``; ``emboss_passes``,
after the per-mesh ``tangent_frames``
and the per-frame ``shift_coords``; ``shade_normalmap``, after the per-frame
``tangent_lights``). Supersampling
(``samples = k``) runs rasterize and the passes once per sample offset and adds
the k^2 sub-images into an accumulation buffer. Nothing goes back to the host
inside a frame but the final image and four counters, read together at the end;
``Renderer`` skips setup, bin and rasterize when only the light changed (and keeps
the counters of the frame that drew the visibility, so it reads back only the image).
The stages record their commands in the frame's ``Events``, which enqueues them together.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import math

import numpy as np

from .camera import NEAR_FRACTION, pixel_projection
from .geometry import (FLOAT32_MAX, SQUARES_SAFE, mean_derivative_lengths, mean_texel, power_of_two_scale,
                       repeat_uv_shift, triangle_derivatives)
from .mesh import Mesh
from .runtime import Runtime, event_ms


@dataclass
class DeviceMesh:
    """A mesh in device memory. Positions are relative to ``centre`` (float32
    keeps its precision for meshes far from the origin) and measured in ``unit``, a power
    of two near ``radius`` (``length_unit``): every length the kernels see is in that unit."""

    mesh: Mesh
    centre: np.ndarray
    radius: float
    pos: object
    normals: object
    uvs: object
    faces: object
    derivatives: tuple = ()  # host float64 (P_u, P_v, degenerate) per triangle, in ``unit``, solved once
    uvs_repeat: object = None  # the UVs less an integer shift, for repeat (see upload_mesh)
    # (nf, 2, 4): P_u (w unused; faces.w flags UV-degenerate triangles), then P_v, w = |P_u x P_v|:
    # a triangle's two in one 32-byte half of a cache line
    tri_derivs: object | None = None
    degenerate_uv: int = 0
    vertex_order: np.ndarray | None = None  # device vertex i is mesh vertex vertex_order[i] (upload_mesh)
    extras: dict = field(default_factory=dict)  # per-method data, built on first use
    unit: float = 1.0  # the device's unit of length, in world units (length_unit)

    @property
    def n_vertices(self):
        return self.mesh.n_vertices

    def local_positions(self) -> np.ndarray:
        """The mesh's positions relative to ``centre``, in ``unit``: (V, 3) float64, the mesh's
        vertex order. What the host computes of the mesh for the kernels, it computes from these."""
        return device_positions(self.mesh.positions, self.centre, self.unit, np.float64)

    def uvs_for(self, scene):
        """The UV buffer for the scene's wrap mode."""
        return self.uvs_repeat if scene.bump is not None and scene.bump.wrap == "repeat" else self.uvs

    @property
    def n_faces(self):
        return self.mesh.n_faces


def length_unit(radius: float) -> float:
    """The unit of length the kernels measure a mesh in: the power of two 2^e with
    ``radius`` / 2^e in [0.5, 1) (1 where ``radius`` is 0 or not finite;
    ``geometry.power_of_two_scale``).

    A frame's float32 arithmetic raises lengths to the third power (setup's edge functions
    and determinant are products of three homogeneous coordinates, blinn's |N'|^2 is of
    degree four): in world units a mesh 1e12 across overflowed float32 and one 1e-15 across
    underflowed it, and their triangles were culled or shaded black. In this unit the
    device's positions lie within 1 of the centre whatever the mesh's size. Dividing by a
    power of two is exact, so each float of the frame is the world-unit one times a power of
    two, and where that did not overflow or underflow, the image is the same bits."""
    return power_of_two_scale(radius)


# The largest bump scale, in multiples of the mesh's bounding radius, that a render takes.
# Blinn's N' is of the order scale * (W / 2) * |P_u| in the mesh's unit, and |N'|^2 must stay
# within float32's range (3.4e38) for a texture up to 16384 texels wide and |P_u| up to 1e6; a
# height a million times the mesh's size is no bump, and a thousand times smaller its picture is
# already that of its slopes alone (the sphere of meshes/, radius 1.7, at 128 x 128: scales 1e3
# and 1e6 give emboss the same bits, blinn and normalmap 10-11 of 16,384 pixels more than 1/255
# apart). Larger ones are refused, not drawn wrong (float32 had drawn most of blinn's and
# normalmap's bumps black at a scale of 1e20 on that sphere, where 1e15 was right, and emboss's
# whole image black at 1e38).
MAX_BUMP_SCALE_RADII = 2.0 ** 20

# The largest texture coordinate, and emboss shift, the device holds (clbump.h's UV_LIMIT).
# From 2^24 float32 has no fraction left, so repeat reads a whole number whatever the value
# and clamp an edge: these and larger values give the same lookups, and a coordinate held
# to it stays finite through interpolation and shifting. Past float32's range (a mesh file's
# u = 1e300, an emboss shift over a vertex's |P_u| as small as 1e-40) the lookup's index had
# come from infinity or NaN, and a repeat fetch had read far outside the texture and crashed.
UV_LIMIT = 2.0 ** 24


def device_uvs(uvs: np.ndarray) -> np.ndarray:
    """(V, 2) float32 of (V, 2) float64 ``uvs`` as the kernels read them, within +-UV_LIMIT."""
    return np.clip(uvs, -UV_LIMIT, UV_LIMIT).astype(np.float32)


# The farthest an eye may be from the mesh's centre, in multiples of its bounding radius.
# raster.cl's depth u = d / w - 1 is then about radius / distance, and its slopes a pixel below
# that (projection's rows are divided by about the distance): from 2^126 (~1e38) they leave
# float32's normal range, and a device that flushes subnormals to zero would see every depth
# equal (PoCL here keeps them: a telephoto view of the sphere from 7e33 radii is still right,
# from 2e60 its far side shows). A mesh 1e33 times smaller than its distance is an invisible
# dot but through a field of view as narrow; such a camera is refused, not drawn wrong.
MAX_EYE_DISTANCE_RADII = 2.0 ** 110

# The most image pixels a mesh unit may span at the centre's depth (or at 1 unit from the eye,
# where the centre is nearer): projection's rows over d (Projection.zoom). Setup's determinants
# grow with its square; a field of view of 1e-15 degrees 4 units from the sphere (1.8e18) had
# culled 4 of the 16 triangles in view, 1e-20 degrees all of them, where 3e-15 degrees (6e17)
# drew every one. Narrower is refused, not drawn wrong: its pixels would be far finer than
# float32 resolves the mesh's positions anyway (2^-24 of its unit).
MAX_ZOOM = 2.0 ** 56


def device_positions(positions: np.ndarray, centre: np.ndarray, unit: float, dtype=np.float32) -> np.ndarray:
    """Positions as the kernels read them: relative to ``centre``, in ``unit`` (``length_unit``),
    ``dtype``. (V, 3) -> (V, 3)."""
    return ((positions - centre) / unit).astype(dtype)


def _f4(a3: np.ndarray, w=0.0) -> np.ndarray:
    out = np.empty((len(a3), 4), dtype=np.float32)
    out[:, :3] = a3
    out[:, 3] = w
    return out


def first_use_order(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Vertices in the order the faces first use them, then the unused ones.

    Parameters
    ----------
    faces : (nf, 3) int array
    n_vertices : int

    Returns
    -------
    order : (n_vertices,) int64
        A permutation: position i holds the vertex that comes i-th.
    """
    used, first = np.unique(np.asarray(faces).ravel(), return_index=True)
    unused = np.setdiff1d(np.arange(n_vertices), used, assume_unique=True)
    return np.concatenate([used[np.argsort(first, kind="stable")], unused]).astype(np.int64)


def upload_mesh(rt: Runtime, mesh: Mesh, need_derivatives: bool) -> DeviceMesh:
    """Copy a mesh to the device; with ``need_derivatives`` also P_u, P_v per triangle
    (``upload_derivatives`` adds them later to a mesh uploaded without).

    On the device the vertices are in the order the faces first use them
    (``DeviceMesh.vertex_order``), so a triangle's corners, and the triangles next to it,
    sit close together in every per-vertex buffer. Meshes from subdivision or from files
    often list them far apart: the corners of a triangle of the million-triangle torus were
    a median of 300,000 vertices apart, a cache miss each, in setup and in every pixel's
    shading. The order changes no result: every kernel reads a vertex through the faces,
    and per-vertex sums are order-independent (tangent.cl). Triangles keep their order
    and indices."""
    centre, radius = mesh.bounding_sphere()
    unit = length_unit(radius)
    order = first_use_order(mesh.faces, mesh.n_vertices)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))  # mesh vertex -> device vertex
    local = device_positions(mesh.positions, centre, unit, np.float64)
    pu, pv, degenerate = triangle_derivatives(local, mesh.uvs, mesh.faces)
    faces4 = np.zeros((mesh.n_faces, 4), dtype=np.int32)
    faces4[:, :3] = rank[mesh.faces]
    faces4[:, 3] = degenerate  # the UV-degenerate flag, read with the corners (Hit.f.w)
    dm = DeviceMesh(
        mesh, centre, radius,
        pos=rt.buffer(_f4(local[order]), write=False),
        normals=rt.buffer(_f4(mesh.normals[order]), write=False),
        uvs=rt.buffer(device_uvs(mesh.uvs[order]), write=False),
        faces=rt.buffer(faces4, write=False),
        derivatives=(pu, pv, degenerate),
        vertex_order=order,
        unit=unit,
    )
    dm.degenerate_uv = int(degenerate.sum())
    # For repeat the UVs go up less an integer shift (float64 here: geometry.repeat_uv_shift),
    # before the kernels could reduce them. Clamp keeps the UVs as they are: far outside
    # [0, 1] it clamps to the edge whatever the fraction.
    if mesh.n_vertices:
        k = repeat_uv_shift(mesh.uvs)
        dm.uvs_repeat = rt.buffer(device_uvs(mesh.uvs[order] - k), write=False) if k.any() else dm.uvs
    else:
        dm.uvs_repeat = dm.uvs
    if need_derivatives:
        upload_derivatives(rt, dm)
    return dm


def upload_derivatives(rt: Runtime, dm: DeviceMesh) -> DeviceMesh:
    """P_u, P_v per triangle on the device (blinn's perturbation), once per mesh, in its unit."""
    if dm.tri_derivs is None:
        pu, pv, degenerate = dm.derivatives
        with np.errstate(over="ignore"):  # (UVs 1e300 apart, a corrupted file)
            area = np.linalg.norm(np.cross(pu, pv), axis=1)
        # Blinn's N' = |P_u x P_v| N^ + sigma (F_u (N^ x P_v) + F_v (P_u x N^)) is normalised:
        # a triangle's P_u, P_v and |P_u x P_v| stored as c P_u, c P_v and c |P_u x P_v|, c > 0,
        # give c N' and the same n. Where UVs are dense (the texture repeated 1e12 times across
        # the mesh: |P_u x P_v| ~ 1e-24), N' . N' underflowed float32 and the picture went black;
        # c = 2^k near |P_u x P_v|^-3/4 puts N''s two terms at |P_u x P_v|^(1/4) and
        # F |P_u x P_v|^(-1/4), balanced about 1, and N' . N' in float32's range to about 1e33
        # repeats (tested to 2^110). A power of two is exact, and c = 1 (the same bits) wherever
        # |P_u x P_v| >= 2^-40.
        dense = (area > 0) & (area < 2.0**-40)
        if dense.any():
            c = np.ldexp(1.0, -np.round(0.75 * np.frexp(area[dense])[1]).astype(np.int32))
            pu, pv, area = pu.copy(), pv.copy(), area.copy()  # (dm.derivatives stay P_u, P_v)
            pu[dense] *= c[:, None]
            pv[dense] *= c[:, None]
            area[dense] *= c
        # held to float32's range, finite on the device (the positions, within 1 unit of the
        # centre, and the unit normals need no holding)
        pu, pv, area = (np.clip(a, -FLOAT32_MAX, FLOAT32_MAX) for a in (pu, pv, area))
        derivs = np.stack([_f4(pu), _f4(pv, area)], axis=1)
        dm.tri_derivs = rt.buffer(derivs, write=False)  # (the degenerate flag is faces.w)
    return dm


LOCAL_EDGE_FLOAT4S = 4  # a triangle's local edges and face, one cache line (clbump.h)


class Frame:
    """Per-image-size working buffers, reused across frames of the same size."""

    def __init__(self, rt: Runtime, n_faces: int, width: int, height: int,
                 lanes: int | None = None):
        self.width, self.height = width, height
        n = width * height
        self.edges = rt.buffer(3 * 16 * n_faces)
        self.local_edges = rt.buffer(16 * LOCAL_EDGE_FLOAT4S * n_faces)  # with the faces (clbump.h)
        self.depth_planes = rt.buffer(16 * n_faces)
        self.bbox = rt.buffer(16 * n_faces)
        self.counts = rt.buffer(16)  # drawn, clipped, culled; bins used
        self.large_masks = rt.buffer(-(-n_faces // TRIANGLES_PER_ITEM))  # a bit per large triangle, for bin_fill
        self.vis = rt.buffer(8 * n)
        # 8 x 8 tiles and their triangle bins (raster.cl); tile_counts starts at zero and
        # each frame's bin_fill counts it back to zero
        self.tiles_x, self.tiles_y = -(-width // 8), -(-height // 8)
        self.n_tiles = self.tiles_x * self.tiles_y
        self.tile_counts = rt.buffer(np.zeros(self.n_tiles, dtype=np.int32))
        self.tile_offsets = rt.buffer(4 * (self.n_tiles + 1))
        self.grow_bins(rt, 2 * n_faces + 8 * self.n_tiles)
        self.buffers = {}  # built when a frame needs them: accumulation buffers, the image's own
        # ("image": where the kernels cannot write the host's array, Renderer.render)
        self.visibility_of = None  # the camera whose pixel centres vis holds (one sample), or None
        self.visibility_counts = None  # the counts (drawn, clipped, culled, bins used) read with it
        self.light_plan = None  # the last light-only frame's commands (render.FramePlan), to record again
        self.full_plan = None  # the last full frame's (with setup, binning and rasterization), the same
        self.n_faces = n_faces
        # the shading kernels' build (a key of SHADING_BUILDS): forced, or by pixels per triangle
        self.shading_build = lanes or shading_build(width, height, n_faces, rt.fast_gathers)
        self.shading_defines = shading_defines(self.shading_build, n_faces)
        self.raster_defines = raster_defines(n_faces, width, height)  # of every raster.cl kernel: one build
        self.small_in_setup = self.raster_defines["SMALL_IN_SETUP"]  # setup can draw the small triangles

    def small_drawn_by_setup(self, samples: int) -> bool:
        """Whether setup draws the small triangles (at the one sample offset), so that
        rasterization leaves them out: a SMALL_IN_SETUP build, one sample per pixel."""
        return self.small_in_setup and samples == 1

    def grow_bins(self, rt: Runtime, capacity: int):
        """(Re)allocate the triangle bins for ``capacity`` (triangle, tile) pairs."""
        self.bin_capacity = int(capacity)
        self.bins = rt.buffer(4 * self.bin_capacity)
        self.bin_rows = rt.buffer(self.bin_capacity)  # a byte beside each entry: its rows, whether covered

    def get(self, rt: Runtime, name: str, nbytes: int):
        buf = self.buffers.get(name)
        if buf is None:
            buf = self.buffers[name] = rt.buffer(nbytes)
        return buf


ZEROS4 = np.zeros(4, dtype=np.int32)


def sample_offsets(k: int):
    """The k x k sample positions inside a pixel, (dx, dy) in [0, 1) (SCENE.md)."""
    return [((i + 0.5) / k, (j + 0.5) / k) for j in range(k) for i in range(k)]


class Events:
    """A frame's commands, by stage: recorded as the stages are called, enqueued together by
    ``submit``, and then their profiling events, summed into milliseconds at the end.

    Recorded first, so that a frame's commands can be kept and recorded again with other
    values in some arguments (``plan``, ``replay``: a light-only frame, ``Renderer``), and so
    that no Python runs between or after the enqueues: on a CPU the calling thread shares the
    cores with PoCL's workers, and Python there costs its time as it does before the first
    enqueue, and slows the kernels running beside it too (bench/RESULTS.md, fifteenth session).
    Each command's arguments are set just before it is enqueued: a kernel may be recorded more
    than once, with other arguments (supersampling's offsets).
    """

    def __init__(self, rt: Runtime):
        self.rt = rt
        self.by_stage: dict[str, list] = {}
        self._commands = []  # (stage, kernel, grid, args), or (stage, None, dest, src) for a copy

    def enqueue(self, stage: str, kernel, grid, *args):
        """Record ``kernel`` on ``grid`` ((global, local) sizes, ``Runtime.grid_*``) with ``args``."""
        self._commands.append((stage, kernel, grid, args))

    def launch(self, stage: str, kernel, n_items: int, *args):
        """Record a 1-D kernel over ``n_items`` (``Runtime.launch``)."""
        self.enqueue(stage, kernel, Runtime.grid_1d(n_items), *args)

    def launch_image(self, stage: str, kernel, width: int, height: int, *args):
        """Record an image-space kernel, one work-item a pixel (``Runtime.grid_image``)."""
        self.enqueue(stage, kernel, Runtime.grid_image(width, height), *args)

    def launch_runs(self, stage: str, kernel, cols: int, rows: int, width: int, height: int, *args):
        """Record an image-space kernel over runs of ``cols`` x ``rows`` pixels (``Runtime.grid_runs``)."""
        self.enqueue(stage, kernel, Runtime.grid_runs(cols, rows, width, height), *args)

    def copy(self, stage: str, dest, src):
        """Record a copy between a buffer and a host array (which must live until the frame is
        waited for), not blocking."""
        self._commands.append((stage, None, dest, src))

    def submit(self):
        """Enqueue the recorded commands in order; returns the last one's event (the queue is
        in order: when it is complete, so is every command of the frame)."""
        rt, event = self.rt, None
        for stage, kernel, a, b in self._commands:
            if kernel is None:
                event = rt.cl.enqueue_copy(rt.queue, a, b, is_blocking=False)
            else:
                event = rt.enqueue(kernel, a, *b)
            self.by_stage.setdefault(stage, []).append(event)
        self._commands.clear()
        return event

    def plan(self, bound: dict) -> "Plan | None":
        """The commands recorded so far, as a Plan whose slots are where the values of ``bound``
        (name -> value) are among their arguments, by identity; None where one of them is not."""
        slots = []
        for i, (_, kernel, _, args) in enumerate(self._commands):
            if kernel is None:  # a copy: (dest, src) stay
                continue
            here = [(j, name) for j, a in enumerate(args) for name, v in bound.items() if a is v]
            if here:
                slots.append((i, here))
        # a value bound to no argument (a frame that launched nothing it reaches) would stay the
        # recorded frame's in a replay: no plan then
        if set(bound) - {name for _, here in slots for _, name in here}:
            return None
        return Plan(list(self._commands), slots)

    def replay(self, plan: "Plan", values: dict):
        """Record a plan's commands again, with ``values`` (name -> value) in its slots."""
        commands = list(plan.commands)
        for i, here in plan.slots:
            stage, kernel, grid, args = commands[i]
            args = list(args)
            for j, name in here:
                args[j] = values[name]
            commands[i] = (stage, kernel, grid, args)
        self._commands.extend(commands)

    def milliseconds(self) -> dict[str, float]:
        return {k: sum(event_ms(e) for e in v) for k, v in self.by_stage.items()}


@dataclass
class Plan:
    """Recorded commands to record again (``Events.replay``), with the values named in ``slots``
    bound anew: [(command index, [(argument index, name)])]."""

    commands: list
    slots: list


def near_plane(dm: DeviceMesh) -> float:
    """The near plane's view depth, in the mesh's unit."""
    return float(NEAR_FRACTION * (dm.radius / dm.unit if dm.radius > 0 else 1.0))  # (a mesh of one point: any)


TRIANGLES_PER_ITEM = 8  # setup_triangles and rasterize_small: a triangle per float8 lane (raster.cl)


def triangle_items(dm: DeviceMesh) -> int:
    """Work-items of the per-triangle raster.cl kernels for this mesh."""
    return -(-dm.n_faces // TRIANGLES_PER_ITEM)


# From how many triangles setup's stores bypass the caches (-DSTREAM_STORES, raster.cl
# STORE_LANES): its 144 B per triangle no longer fit them. Full frames, the stores against
# streaming ones frame by frame (the eighth session; bench/RESULTS.md, optimisation log):
# setup 1.25x as long with them on a torus of 16,384 triangles, 0.87-0.90 on tori of 65,536
# to 1,048,576. Not where setup draws the small triangles (SMALL_IN_SETUP): it then writes 64 B
# a triangle, and each atomic of its drawing, a locked instruction, waits for the streaming
# stores to drain: without them setup took 0.91 of its time on the 1M torus at 1024 (the
# tenth session). Frames of several samples there, which write everything, lose them too:
# their setup is under 2 % of such a frame.
STREAM_STORES_MIN_TRIANGLES = 65536


# Up to how many image pixels per triangle setup draws the small triangles itself
# (-DSMALL_IN_SETUP, raster.cl): it then writes at most 64 B a triangle instead of 144, and
# rasterize_small does not run, but the visibility buffer must be cleared first and
# raster_tiles reads what it merges with. Full frames, the two builds alternating (the
# ninth session; bench/RESULTS.md, optimisation log), setup, binning and rasterization:
# at 1 pixel per triangle 0.85-0.90 (tori of 65,536 and 262,144 triangles, the 1M torus
# at 1024), at 4 0.85-0.94, at 16 0.98-1.02, at 64 and more 1.05-1.12.
SMALL_IN_SETUP_MAX_PIXELS_PER_TRIANGLE = 8


def raster_defines(n_faces: int, width: int, height: int) -> dict:
    """The -D options of raster.cl for a mesh of ``n_faces`` triangles drawn at ``width`` x
    ``height``: SMALL_IN_SETUP up to SMALL_IN_SETUP_MAX_PIXELS_PER_TRIANGLE image pixels per
    triangle, else STREAM_STORES from STREAM_STORES_MIN_TRIANGLES. Every raster.cl kernel
    of a frame takes the same options, so that the source is built once for them."""
    small_in_setup = width * height <= SMALL_IN_SETUP_MAX_PIXELS_PER_TRIANGLE * n_faces
    defines = {"STREAM_STORES": n_faces >= STREAM_STORES_MIN_TRIANGLES and not small_in_setup,
               "SMALL_IN_SETUP": small_in_setup}
    if small_in_setup:  # the back faces' clusters (CULL_BACK_CLUSTERS), in groups of eight
        defines["CLUSTER_GROUPS"] = CLUSTER_TRIANGLES // TRIANGLES_PER_ITEM
    return defines


CLEAR_KEYS = 8  # visibility keys a work-item of clear_visibility writes (raster.cl)


def clear_visibility(rt: Runtime, frame: Frame, ev: Events, stage: str):
    """vis = no surface, before the small triangles are drawn (SMALL_IN_SETUP builds); its
    time counts to ``stage``, the one that draws them."""
    n = frame.width * frame.height
    ev.launch(stage, rt.kernel("raster.cl", "clear_visibility", frame.raster_defines), -(-n // CLEAR_KEYS), frame.vis,
              np.int32(n))


class Projection(NamedTuple):
    """The camera's pixel projection as a frame's kernels take it: its three rows, each a (4,)
    float32 array; ``depth_ref``, the d of raster.cl's depth u = d / w - 1 (the mesh centre's
    view depth m2.w, or 1 mesh unit where that is less: the eye within a unit of the centre, or
    past it); ``near``, the near plane's w; and ``u_near``, where the near plane lies in u,
    float32 each. The rows, d and ``near`` are in units of a power of two near d (their w is
    about 1 at the centre): see :func:`projection`. They are the only arguments of a frame's
    commands that depend on where the camera is (Renderer._run_frame binds them anew in a
    recorded frame, by identity)."""

    m0: np.ndarray
    m1: np.ndarray
    m2: np.ndarray
    depth_ref: np.float32
    near: np.float32
    u_near: np.float32

    @property
    def rows(self) -> tuple:
        return self.m0, self.m1, self.m2

    @property
    def zoom(self) -> float:
        """Image pixels a mesh unit spans at the depth d (MAX_ZOOM): |m1.xyz| / d, the vertical
        focal length in pixels over d, and near it in x."""
        return math.hypot(*self.m1[:3].tolist()) / float(self.depth_ref)


def projection(camera, dm: DeviceMesh) -> Projection:
    """The camera's pixel projection of the mesh's centred positions in its unit
    (camera.pixel_projection) as setup and rasterization take it.

    The homogeneous coordinates (x, y, w) are divided by a power of two near the centre's depth,
    and the near plane with them: exact, so every key and image has the same bits, but setup's
    determinants (the cube of the corners' coordinates) no longer grow with the eye's distance.
    Unscaled they left float32's range from a few 1e12 mesh radii (a telephoto view, the field
    of view as narrow as the eye is far), and setup culled the mesh."""
    M = pixel_projection(camera, dm.centre, dm.unit)
    scale = power_of_two_scale(max(float(M[2, 3]), 1.0))
    M = (M / scale).astype(np.float32)
    # (of m2.w's float: where it is d, setup's offset w - d is 0 at the centre)
    d, near = max(float(M[2, 3]), 1.0 / scale), near_plane(dm) / scale
    # (u_near is about 1e5 times the eye's distance in radii: in float32's range up to MAX_EYE_DISTANCE_RADII)
    return Projection(M[0], M[1], M[2], np.float32(d), np.float32(near), np.float32(d / near - 1.0))


# Whether setup, where it draws the small triangles, draws their back faces after the front
# faces, and only where one may show (raster.cl, draw_deferred_back): the same keys and images,
# and on a closed mesh seen from outside nearly all of the back faces' drawing skipped. Full
# frames of the 1M torus, paired against drawing every triangle at once (bench/RESULTS.md,
# optimisation log, twenty-first session): at 1 and 4 image pixels a triangle (1024 and 2048)
# 0.90-0.91 and 0.87-0.88 of their time; at 0.25 (512) setup took 1.04x as long, the back faces'
# loops there too short to pay for testing their keys; so from DEFER_BACK_MIN_PIXELS_PER_TRIANGLE,
# unless clusters of them are left out too (CULL_BACK_CLUSTERS), which pays at any size.
# (Tests turn it off to compare.)
DEFER_BACK_FACES = True
DEFER_BACK_MIN_PIXELS_PER_TRIANGLE = 0.5

# Whether setup, where it defers the back faces, leaves out whole clusters of them, each
# CLUSTER_TRIANGLES consecutive triangles whose box and cone of normals show every one facing
# away (raster.cl, cull_clusters), for draw_deferred_back to set up only where a key of the
# cluster's box is not nearer than the box can be: the same keys, images and counts. On the
# 1M torus, setup's kernels in one process, the two ways alternating (bench/RESULTS.md,
# optimisation log, twenty-second session): 0.73 of their time at 256 and 0.74 at 512 (against
# no deferring there), 0.81 at 1024 and 2048; clusters of 16 or 64 triangles 0.86 and 0.82 at
# 1024. (Tests turn it off to compare.)
CULL_BACK_CLUSTERS = True
CLUSTER_TRIANGLES = 32  # raster.cl's CLUSTER_GROUPS groups of eight
# A triangle whose area is below this fraction of its longest edge's square (a sliver, or a
# degenerate one) keeps its cluster in setup: seen edge-on it could be culled there, and the
# depth plane of a sliver loses digits that the bound's margin would have to cover.
CLUSTER_MIN_SHAPE = 0.01


def cluster_bounds(positions: np.ndarray, faces: np.ndarray, centre, per: int, unit: float = 1.0) -> np.ndarray:
    """The clusters of raster.cl's cull_clusters: (n_clusters, 3, 4) float32.

    Cluster c is triangles ``per`` c .. ``per`` (c + 1) - 1 (``faces``, (n, 3) indices into
    ``positions``, (V, 3)). Its rows: the low and the high corner of the box of its corners,
    as setup reads them (float32, relative to ``centre``, in ``unit``: the box is exact); the cone of its
    unit normals, its axis a and the cosine of its half-angle (the smallest n.a, less a margin
    for float32), or (0, 0, 0, -1) where it has a sliver or a degenerate triangle
    (``CLUSTER_MIN_SHAPE``) or its normals span a half-space or more."""
    n_faces = len(faces)
    n_clusters = -(-n_faces // per)
    pad = n_clusters * per - n_faces  # the last cluster's missing triangles: its last one again
    if pad:
        faces = np.concatenate([faces, np.repeat(faces[-1:], pad, axis=0)])
    p32 = device_positions(positions, centre, unit)  # setup's corners
    q = [p32[faces[:, i]] for i in range(3)]  # (n, 3) each
    out = np.zeros((n_clusters, 3, 4), dtype=np.float32)
    out[:, 0, :3] = np.minimum(np.minimum(q[0], q[1]), q[2]).reshape(n_clusters, per, 3).min(axis=1)
    out[:, 1, :3] = np.maximum(np.maximum(q[0], q[1]), q[2]).reshape(n_clusters, per, 3).max(axis=1)
    p0, p1, p2 = (x.astype(np.float64) for x in q)
    a, b, c = p1 - p0, p2 - p0, p2 - p1
    normal = np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                       a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)  # (p1 - p0) x (p2 - p0), setup's facing
    length = np.sqrt(np.einsum("ij,ij->i", normal, normal))
    longest = np.maximum(np.maximum(np.einsum("ij,ij->i", a, a), np.einsum("ij,ij->i", b, b)),
                         np.einsum("ij,ij->i", c, c))
    with np.errstate(invalid="ignore", divide="ignore"):
        shaped = np.isfinite(length) & (length > 0) & (length >= CLUSTER_MIN_SHAPE * longest)
        unit = (normal / np.where(length > 0, length, 1.0)[:, None]).reshape(n_clusters, per, 3)
        axis = unit.sum(axis=1)
        axis /= np.sqrt(np.einsum("ij,ij->i", axis, axis))[:, None]
        cos_t = np.einsum("cij,cj->ci", unit, axis).min(axis=1) - 1e-5
    valid = shaped.reshape(n_clusters, per).all(axis=1) & np.isfinite(cos_t) & (cos_t > 0)
    out[:, 2, :3] = np.where(valid[:, None], axis, 0.0)
    out[:, 2, 3] = np.where(valid, cos_t, -1.0)
    return out


def back_clusters(rt: Runtime, dm: DeviceMesh, per: int) -> tuple:
    """(buffer, n_clusters) of :func:`cluster_bounds` for the mesh's clusters of ``per``
    triangles, built on first use."""
    key = ("back_clusters", per)
    got = dm.extras.get(key)
    if got is None:
        bounds = cluster_bounds(dm.mesh.positions, dm.mesh.faces, dm.centre, per, dm.unit)
        got = dm.extras[key] = (rt.buffer(bounds, write=False), len(bounds))
    return got


def _back_faces_can_wait(frame: Frame, samples: int) -> bool:
    """``DEFER_BACK_FACES``, where setup draws the small triangles (``frame.small_drawn_by_setup``)
    and the image is at least 8 pixels wide (draw_deferred_back's key tests read rows of 8)."""
    return DEFER_BACK_FACES and frame.small_drawn_by_setup(samples) and frame.width >= 8


def culls_back_clusters(frame: Frame, samples: int) -> bool:
    """Whether setup leaves out whole clusters of back faces (``CULL_BACK_CLUSTERS``), for
    draw_deferred_back: wherever the back faces can wait for it."""
    return CULL_BACK_CLUSTERS and _back_faces_can_wait(frame, samples)


def defers_back_faces(frame: Frame, samples: int) -> bool:
    """Whether setup draws the small back faces after the front faces (draw_deferred_back):
    where they can wait for it, and it leaves out clusters of them (``CULL_BACK_CLUSTERS``) or
    the image has DEFER_BACK_MIN_PIXELS_PER_TRIANGLE pixels or more a triangle."""
    return _back_faces_can_wait(frame, samples) and (
        CULL_BACK_CLUSTERS or frame.width * frame.height >= DEFER_BACK_MIN_PIXELS_PER_TRIANGLE * frame.n_faces)


def setup(rt: Runtime, dm: DeviceMesh, proj: Projection, frame: Frame, ev: Events, samples: int = 1):
    """Stages 1-2: corners to homogeneous pixel coordinates (``proj``, :func:`projection`), then
    per triangle edge functions, depth plane, bounding box, facing, drawn/clipped/culled
    counts, and the first binning step (marking the large triangles, counting the tiles each
    may touch). Where ``frame.small_drawn_by_setup(samples)``, it also draws the small
    triangles, at the one sample offset, into a cleared visibility buffer: the back faces
    after the front ones, where they may show (``DEFER_BACK_FACES``), and clusters of them
    looked at only there (``CULL_BACK_CLUSTERS``)."""
    ev.copy("setup", frame.counts, ZEROS4)  # not fill_buffer: PoCL compiles a kernel for it
    draw = frame.small_drawn_by_setup(samples)
    if draw:
        clear_visibility(rt, frame, ev, "setup")
    defer = defers_back_faces(frame, samples)
    (sx, sy), = sample_offsets(1)
    size = (np.int32(frame.width), np.int32(frame.height))
    rows = proj.rows
    corners = (dm.faces, dm.pos, *rows, np.int32(dm.n_faces), proj.near, proj.depth_ref, *size)
    at = (np.float32(sx), np.float32(sy), proj.u_near)
    # a record a group of triangles (raster.cl deferred_record), and one a cluster; without
    # defer (and culling) the kernels read none
    records = frame.get(rt, "deferred", 16 * triangle_items(dm)) if defer else frame.get(rt, "dummy", 16)
    clusters = culls_back_clusters(frame, samples)
    cluster_records = frame.get(rt, "dummy", 16)
    # the triangles of a cluster in the frame's build of raster.cl (any build that defers has them)
    per = frame.raster_defines.get("CLUSTER_GROUPS", 0) * TRIANGLES_PER_ITEM
    if clusters:
        bounds, n_clusters = back_clusters(rt, dm, per)
        cluster_records = frame.get(rt, "clusters", 16 * n_clusters)
        ev.launch("setup", rt.kernel("raster.cl", "cull_clusters", frame.raster_defines), -(-n_clusters // 8), bounds,
                  np.int32(n_clusters), *rows, proj.near, proj.depth_ref, *size, np.float32(sx), np.float32(sy),
                  cluster_records)
    group = (np.int32(frame.tiles_x), frame.edges, frame.local_edges, frame.depth_planes, frame.bbox, frame.counts,
             frame.tile_counts, frame.large_masks)
    k = rt.kernel("raster.cl", "setup_triangles", frame.raster_defines)
    ev.launch("setup", k, triangle_items(dm), *corners, *group, np.int32(draw), *at, frame.vis, np.int32(defer),
              records, np.int32(clusters), cluster_records)
    if defer:
        k = rt.kernel("raster.cl", "draw_deferred_back", frame.raster_defines)
        ev.launch("setup", k, -(-dm.n_faces // per), *corners, *group, *at, frame.vis, records,
                  np.int32(clusters), cluster_records)


def bin_triangles(rt: Runtime, dm: DeviceMesh, frame: Frame, ev: Events):
    """Stage 3a, once per frame: large triangles into the 8 x 8 tiles they may touch
    (setup counted them). counts[3] gets the number of (triangle, tile) pairs; where it
    exceeds the bins' capacity the frame is redone with larger bins (Renderer.render)."""
    common = (frame.bbox, frame.edges, frame.large_masks, np.int32(dm.n_faces), np.int32(frame.width),
              np.int32(frame.height), np.int32(frame.tiles_x))
    ev.enqueue("bin", rt.kernel("raster.cl", "bin_offsets", frame.raster_defines), ((1,), (1,)), frame.tile_counts,
               np.int32(frame.n_tiles), frame.tile_offsets, frame.counts)
    ev.launch("bin", rt.kernel("raster.cl", "bin_fill", frame.raster_defines), triangle_items(dm), *common,
              frame.tile_offsets, frame.tile_counts, np.int32(frame.bin_capacity), frame.bins, frame.bin_rows)


def rasterize(rt: Runtime, dm: DeviceMesh, frame: Frame, proj: Projection, offset, ev: Events, samples: int = 1):
    """Stage 3b: visibility buffer for samples at (c + dx, r + dy), one of the ``samples``
    x ``samples`` offsets, seen through ``proj`` (the one setup took): large triangles tile by
    tile, then small ones one by one, unless setup drew them (``frame.small_drawn_by_setup(samples)``)."""
    ox, oy, u_near = np.float32(offset[0]), np.float32(offset[1]), proj.u_near
    size = (np.int32(frame.width), np.int32(frame.height))
    small_drawn = frame.small_drawn_by_setup(samples)
    if frame.small_in_setup and not small_drawn:
        clear_visibility(rt, frame, ev, "rasterize")  # raster_tiles keeps what it finds there
    tiles = rt.kernel("raster.cl", "raster_tiles", frame.raster_defines)
    ev.launch("rasterize", tiles, frame.n_tiles, frame.edges, frame.local_edges, frame.depth_planes,
              frame.tile_offsets, frame.bins, frame.bin_rows, np.int32(frame.bin_capacity), *size,
              np.int32(frame.tiles_x), np.int32(frame.n_tiles), ox, oy, u_near, frame.vis)
    if small_drawn:
        return
    small = rt.kernel("raster.cl", "rasterize_small", frame.raster_defines)
    ev.launch("rasterize", small, triangle_items(dm), frame.edges, frame.local_edges, frame.depth_planes, frame.bbox,
              np.int32(dm.n_faces), *size, ox, oy, u_near, frame.vis)


# How far a point light may be from the mesh centre on the device, in the mesh's unit: the
# kernels square its distance from a surface point in float32 (whose squares end at 2^128). From
# farther, its direction from any point of the mesh (within 1 of the centre) is the direction
# from the centre to float32's precision and far beyond, so it is moved to this distance.
POINT_LIGHT_FARTHEST = 2.0 ** 40


def light_vector(scene, dm: DeviceMesh) -> np.ndarray:
    """float4 for the kernels: unit direction to the light, or its position relative
    to the mesh centre in the mesh's unit (w = 1 for a point light)."""
    L = scene.light  # in Python floats (float64): numpy's per-call cost is most of this on small arrays
    if L.type == "point":
        (px, py, pz), (cx, cy, cz), unit = L.position, dm.centre.tolist(), dm.unit
        x, y, z = (px - cx) / unit, (py - cy) / unit, (pz - cz) / unit
        far = max(abs(x), abs(y), abs(z))
        if far > POINT_LIGHT_FARTHEST:  # moved nearer along its direction (exactly, by a power of two)
            s = power_of_two_scale(far / POINT_LIGHT_FARTHEST)
            x, y, z = x / s, y / s, z / s
        return np.array((x, y, z, 1.0), dtype=np.float32)
    x, y, z = L.to_light
    x, y, z = float(x), float(y), float(z)  # (not a generator: 1.1 us of this function's 2.4)
    n = math.sqrt(x * x + y * y + z * z)
    if not 1.0 / SQUARES_SAFE < n < SQUARES_SAFE:  # its squares beyond float64's range: the same direction, scaled
        s = power_of_two_scale(max(abs(x), abs(y), abs(z)))
        x, y, z = x / s, y / s, z / s
        n = math.sqrt(x * x + y * y + z * z)
    return np.array((x / n, y / n, z / n, 0.0), dtype=np.float32)


def common_defines(scene, tex) -> dict:
    """The -D options every shading kernel of this scene (and its texture) is built with."""
    return {
        "LIGHT_POINT": scene.light.type == "point",
        "WRAP_CLAMP": scene.bump is not None and scene.bump.wrap == "clamp",
        "OUT_ACCUM": scene.samples > 1,
        "TAP_INDEX_IN_FLOAT": tap_index_in_float(tex),
    }


def tap_index_in_float(tex) -> bool:
    """Whether a bilinear fetch of ``tex`` may compute its texel index in float32
    (clbump.h, TAP_INDEX_LANES): exact where every index of the padded texture is
    below 2**24, i.e. up to about 4090 x 4090 texels. The same bits either way; the
    float index is 0.95 of the cylinder's blinn and normalmap passes at 1024 (an Intel
    Xeon; bench/RESULTS.md, optimisation log)."""
    return tex is not None and (tex.width + 2 * TEX_PAD) * (tex.height + 2 * TEX_PAD) <= 1 << 24


# Shading builds (clbump.h, "runs"): 1, one pixel per work-item; 8, a run of 4 x 2 pixels
# per work-item in float8 lanes, visiting one triangle's lanes at a time (where triangles
# are large on screen, most runs hold one); "gather", the same runs visited once, each
# lane loading its own triangle (where triangles are pixel-sized, a run holds several, and
# a visit each would cost a whole vector's work per triangle). Their -D options:
SHADING_BUILDS = {1: {"LANES": 1}, 8: {"LANES": 8}, "gather": {"LANES": 8, "GATHER": True}}
# A run's pixels (columns, rows) by LANES: RUN_COLS x RUN_ROWS in clbump.h
RUN_SHAPES = {1: (1, 1), 8: (4, 2)}


def launch_shading(rt, frame: Frame, ev: Events, stage: str, source: str, entry: str, defines: dict, *args,
                   wide_taps: bool = True, gather_taps: bool | None = None):
    """Record, as ``stage`` of ``ev``, the image-space kernel ``entry`` of ``source``, built for
    this frame's shading build (``Frame.shading_defines``), over the image's runs.

    ``gather_taps``: load the texture taps by gathers (``-DTAP_GATHER``, clbump.h); None, where
    they are fast for every pass (``runtime.fast_gathers``). ``wide_taps``: where taps are
    gathered, gather all 8 lanes' at once on a CPU with AVX-512 (``-DTAP_GATHER_512``) rather
    than 4 at a time: faster for a pass bound by its taps or its memory, slower for one bound
    by its arithmetic (``shade_blinn``)."""
    k = shading_kernel(rt, frame, source, entry, defines, wide_taps, gather_taps)
    ev.launch_runs(stage, k, *RUN_SHAPES[frame.shading_defines["LANES"]], frame.width, frame.height, *args)


def shading_kernel(rt, frame: Frame, source: str, entry: str, defines: dict, wide_taps: bool = True,
                   gather_taps: bool | None = None):
    """The kernel ``entry`` of ``source`` from the build that ``launch_shading`` launches this
    frame's image-space kernels of ``source`` from (one program for both)."""
    build = frame.shading_defines
    gathered = rt.fast_gathers if gather_taps is None else gather_taps
    if build["LANES"] == 8 and gathered:  # texture taps by gathers, where they are fast (clbump.h)
        build = dict(build, TAP_GATHER=True, TAP_GATHER_512=wide_taps)
    return rt.kernel(source, entry, dict(defines, **build))


# Where "gather" stops paying, in image pixels per triangle, for all three methods; it
# depends on how the taps are loaded, one load per lane or by gathers (runtime.fast_gathers),
# which both builds then use. Measured with bench/ab.py, the builds alternating frame by frame,
# device time, gather's time over the 4 x 2 lanes' (bench/RESULTS.md, optimisation log).
# The taps loaded (the AMD EPYC, Zen 3, the fourteenth session's kernels): at 16 pixels per
# triangle (the sphere and the torus at 256, the cylinder at 128) 0.69-0.80; at 24-33 (the
# sphere at 308 and 362, the torus at 314 and 362, the cylinder at 181) 0.73-0.87; at 45 (the
# sphere at 423, the torus at 429) 0.80-0.91; at 64-66 (the sphere and the torus at 512, the
# cylinder at 256) 0.87-1.04, the sphere's emboss and normalmap slower; at 128-132 0.94-1.08.
# So up to 48. (The eighth session, before later changes to both builds, had found 0.88-1.04
# at 32 and chosen 16; the seventh, with the gathered loads left rolled, 4.)
GATHER_MAX_PIXELS_PER_TRIANGLE = 48
# The taps gathered (the Intel Xeon, the thirteenth session): at 16 pixels per triangle
# 0.85-0.94, at 64 1.01-1.29; not measured in between, so 16, as the eighth session chose.
GATHER_MAX_PIXELS_TAPS_GATHERED = 16
# One pixel per work-item is not chosen: it was at most 3 % ahead of both anywhere in the
# seventh session's sweep, before gathering got cheaper.


def gather_max_pixels(taps_gathered: bool) -> int:
    """Up to how many image pixels per triangle the gathered build is chosen: where the taps
    are gathered (``runtime.fast_gathers``) or loaded one per lane."""
    return GATHER_MAX_PIXELS_TAPS_GATHERED if taps_gathered else GATHER_MAX_PIXELS_PER_TRIANGLE


def shading_build(width: int, height: int, n_faces: int, taps_gathered: bool = False):
    """The build (a key of SHADING_BUILDS) of the shading kernels for a frame of this size
    and mesh: "gather" where the image has at most ``gather_max_pixels`` pixels per
    triangle, else 8."""
    return "gather" if width * height <= gather_max_pixels(taps_gathered) * n_faces else 8


# From how many triangles the gathered build prefetches a later run's triangle data
# (-DPREFETCH_NEXT, clbump.h prefetch_ahead_triangles; measured with the next run's, before
# PREFETCH_RUNS_AHEAD was 2). Gathered shading, the old kernels
# against the prefetching ones frame by frame (the eighth session; bench/RESULTS.md,
# optimisation log): tori of 16,384 triangles (1.5 MB of per-triangle data) 0.97-1.02 at
# 1 and 4 pixels per triangle, of 65,536 0.79-0.98, of 262,144 0.72-0.89, of 1,048,576
# 0.71-0.84; the 4,096-triangle bench meshes at 128 x 128: blinn 1.02-1.15, the others
# 0.98-1.03 (their data is in the cache; the prefetches only cost instructions).
PREFETCH_MIN_TRIANGLES = 32768


def shading_defines(build, n_faces: int) -> dict:
    """The -D options of a shading build (a key of SHADING_BUILDS) for a mesh of
    ``n_faces`` triangles: the build's, and PREFETCH_NEXT where it gathers on a large mesh."""
    defines = dict(SHADING_BUILDS[build])
    if defines.get("GATHER") and n_faces >= PREFETCH_MIN_TRIANGLES:
        defines["PREFETCH_NEXT"] = True
    return defines


TEX_PAD = 3  # border texels on every side of a device texture (clbump.h)
# The most texels a padded device texture may have: the kernels' tap index is an int. (A file's
# height map stays below it: Pillow refuses images past 2 x 89.5 million pixels.)
MAX_TEXTURE_TEXELS = 2**31 - 1


class HeightTexture:
    """A height map on the device: (H, W) float32, row 0 = top (v = 1), stored with a
    TEX_PAD border per wrap mode (built on first use): wrapped copies for repeat,
    edge copies for clamp, so kernels index taps with no wrap logic."""

    def __init__(self, rt: Runtime, h: np.ndarray):
        self.height, self.width = h.shape
        self.data = np.ascontiguousarray(h, dtype=np.float32)
        self.rt = rt
        self._padded = {}

    def padded(self, wrap: str):
        """The heights, padded: (H + 2 TEX_PAD, W + 2 TEX_PAD) float32."""
        buf = self._padded.get(wrap)
        if buf is None:
            mode = "wrap" if wrap == "repeat" else "edge"
            buf = self._padded[wrap] = self.rt.buffer(np.pad(self.data, TEX_PAD, mode=mode), write=False)
        return buf

    def differences(self, wrap: str):
        """Central differences of h one texel apart, scaled to derivatives, padded:
        (H + 2 TEX_PAD, W + 2 TEX_PAD, 2) float32 of ((h[i+1] - h[i-1]) W/2, (h[j-1] - h[j+1]) H/2),
        computed in float64 from h padded by the wrap mode, pads included (why this is the
        contract's gradient: shade.cl)."""
        key = ("diff", wrap)
        buf = self._padded.get(key)
        if buf is None:
            mode = "wrap" if wrap == "repeat" else "edge"
            hp = np.pad(self.data.astype(np.float64), TEX_PAD + 1, mode=mode)
            d = np.empty(hp[1:-1, 1:-1].shape + (2,), dtype=np.float32)
            d[..., 0] = (hp[1:-1, 2:] - hp[1:-1, :-2]) * (self.width / 2.0)
            d[..., 1] = (hp[:-2, 1:-1] - hp[2:, 1:-1]) * (self.height / 2.0)
            buf = self._padded[key] = self.rt.buffer(d, write=False)
        return buf


def shade_blinn(rt, scene, dm: DeviceMesh, tex: HeightTexture | None, frame: Frame, light, offset, out, weight, ev):
    """Blinn pass: perturbed normal per pixel from the visibility buffer, lit by ``light``
    (``light_vector``)."""
    # where each lane gathers its own triangle, its corners from one record (shade.cl)
    gathered = bool(frame.shading_defines.get("GATHER"))
    defines = dict(common_defines(scene, tex), HAS_BUMP=tex is not None, CORNER_RECORDS=gathered)
    dummy = frame.get(rt, "dummy", 16)
    # Blinn's pass does more arithmetic per tap than the others: gathering 8 lanes' taps at once
    # slowed it (1.03-1.11) except where it waits on memory, on the meshes whose triangles'
    # data it prefetches (the 1M torus 0.89-0.94 of its time; bench/RESULTS.md, thirteenth session)
    wide_taps = bool(frame.shading_defines.get("PREFETCH_NEXT"))
    uvs = dm.uvs_for(scene)
    records = dummy
    if gathered:
        records = corner_records(rt, dm, uvs, lambda: shading_kernel(rt, frame, "shade.cl", "corner_records", defines,
                                                                     wide_taps))
    launch_shading(
        rt, frame, ev, "shade", "shade.cl", "shade_blinn", defines, frame.vis, frame.local_edges, dm.pos,
        dm.normals, uvs, records, dm.tri_derivs or dummy,
        tex.differences(scene.bump.wrap) if tex else dummy, np.int32(tex.width if tex else 1),
        np.int32(tex.height if tex else 1),
        np.float32(scene.bump.scale / dm.unit if tex else 0.0),  # F in the unit of P_u, P_v
        np.int32(frame.width), np.int32(frame.height), np.float32(offset[0]), np.float32(offset[1]),
        light, np.float32(scene.albedo), np.float32(scene.ambient),
        np.float32(scene.light.intensity), np.float32(scene.background), np.float32(weight), out,
        wide_taps=wide_taps)


CORNER_RECORD_BYTES = 64  # a triangle's corner record (shade.cl): its normals, UVs and bump flag


def corner_records(rt: Runtime, dm: DeviceMesh, uvs, make_kernel):
    """Build (once per UV buffer, ``DeviceMesh.uvs`` or ``uvs_repeat``) the mesh's corner
    records for blinn's gathered shading: (nf, 4) float4, one cache line per triangle
    (shade.cl). ``make_kernel()`` gives shade.cl's ``corner_records``, asked for only when the
    records are built. Cached on the DeviceMesh."""
    key = ("corner_records", "repeat" if uvs is dm.uvs_repeat else "plain")
    records = dm.extras.get(key)
    if records is None:
        records = dm.extras[key] = rt.buffer(CORNER_RECORD_BYTES * dm.n_faces)
        if dm.n_faces:
            rt.launch(make_kernel(), dm.n_faces, dm.faces, dm.normals, uvs, np.int32(dm.n_faces), records)
    return records


# -- tangent frames, shifts, emboss passes, normal map ---------------------------------

@dataclass
class TangentFrames:
    """Per-vertex tangent frames on the device (built once per mesh by tangent.cl)."""

    tangents: object    # (nv, 4) float32: T, w = handedness sign
    bitangents: object  # (nv, 4) float32: B = sign (N x T)
    lengths: object     # (nv, 2) float32: mean |P_u|, |P_v| of the vertex's triangles, in the mesh's unit
    frameless: int | None  # vertices given a frame from their normal alone (None: no frames built, emboss_frames)


FIXED_ONE = 2.0 ** 40  # fixed-point unit of tangent.cl


def tangent_defines(rt: Runtime) -> dict:
    """One build of tangent.cl serves all its kernels (each build costs 40 ms warm)."""
    return {"USE_FP64": rt.has_fp64}


def tangent_frames(rt: Runtime, dm: DeviceMesh) -> TangentFrames:
    """Build (once) the mesh's tangent frames: triangle sums by 64-bit atomics, then
    Gram-Schmidt per vertex. Cached on the DeviceMesh."""
    frames = dm.extras.get("frames")
    if frames is not None:
        return frames
    m = dm.mesh
    pu, pv, _ = dm.derivatives
    longest = float(max(np.linalg.norm(pu, axis=1).max(initial=0), np.linalg.norm(pv, axis=1).max(initial=0)))
    # (at most 2^127, float32's largest power of two: a mesh whose UVs are 2^90 times as dense
    # as its size, |P_u| < 2^-87, keeps fewer than 40 bits of its lengths, 17 at 2^-110)
    len_scale = np.float32(min(FIXED_ONE / longest, 2.0**127)) if longest > 0 else np.float32(1.0)
    nv = dm.n_vertices
    acc = rt.buffer(np.zeros(9 * nv, dtype=np.int64))
    counts = rt.buffer(np.zeros(1, dtype=np.int32))
    frames = TangentFrames(rt.buffer(16 * nv), rt.buffer(16 * nv), rt.buffer(8 * nv), 0)
    real = np.float64 if rt.has_fp64 else np.float32
    pos = rt.buffer(dm.local_positions()[dm.vertex_order].astype(real), write=False)  # for this kernel only
    uvs = rt.buffer(m.uvs[dm.vertex_order].astype(real), write=False)
    rt.launch(rt.kernel("tangent.cl", "triangle_tangents", tangent_defines(rt)),
              dm.n_faces, dm.faces, pos, uvs, np.int32(dm.n_faces), len_scale, acc)
    rt.launch(rt.kernel("tangent.cl", "vertex_frames", tangent_defines(rt)), nv, acc, dm.normals, np.int32(nv), len_scale,
              frames.tangents, frames.bitangents, frames.lengths, counts)
    n = np.empty(1, dtype=np.int32)
    rt.cl.enqueue_copy(rt.queue, n, counts, is_blocking=True)
    frames.frameless = int(n[0])
    dm.extras["frames"] = frames
    return frames


def emboss_frames(rt: Runtime, scene, dm: DeviceMesh, tex: HeightTexture | None) -> TangentFrames:
    """The frames emboss reads: the mesh's tangent frames (``tangent_frames``) where it bumps.
    Unbumped (no height map, or scale 0) it runs the Gouraud pass alone, which reads of each
    vertex's tangent-space light only L_z = N . L (``tangent_components_lanes``): T, B and the
    lengths do not enter the image, so no frames are built (two kernels and 40 bytes a vertex
    that the scene does not use). The normals stand in for T and B, zero lengths (no shift)
    for the lengths; frameless is None (no frames to count)."""
    if emboss_shift_length(scene, dm, tex) > 0:
        return tangent_frames(rt, dm)
    zeros = dm.extras.get("zero_lengths")
    if zeros is None:
        zeros = dm.extras["zero_lengths"] = rt.buffer(np.zeros((dm.n_vertices, 2), np.float32), write=False)
    return TangentFrames(dm.normals, dm.normals, zeros, None)


def read_frames(rt: Runtime, dm: DeviceMesh):
    """The mesh's tangent frames (T, sign, B, lengths) as numpy arrays in the mesh's vertex
    order, for tests: (nv, 3), (nv,), (nv, 3), (nv, 2) float32, the lengths in world units."""
    frames = tangent_frames(rt, dm)
    nv = dm.n_vertices
    T = np.empty((nv, 4), np.float32)
    B = np.empty((nv, 4), np.float32)
    L = np.empty((nv, 2), np.float32)
    for dst, src in ((T, frames.tangents), (B, frames.bitangents), (L, frames.lengths)):
        rt.cl.enqueue_copy(rt.queue, dst, src, is_blocking=True)
    back = np.empty_like(dm.vertex_order)
    back[dm.vertex_order] = np.arange(nv)  # mesh vertex -> device vertex
    T, B, L = T[back], B[back], L[back]
    return T[:, :3], T[:, 3], B[:, :3], L * np.float32(dm.unit)


def cached_mean_texel(dm: DeviceMesh, tex: HeightTexture) -> float:
    key = ("texel", tex.width, tex.height)
    if key not in dm.extras:
        dm.extras[key] = mean_texel(dm.mesh, tex.width, tex.height, dm.derivatives, dm.local_positions())
    return dm.extras[key]


def emboss_shift_length(scene, dm: DeviceMesh, tex: HeightTexture | None) -> float:
    """eps, the texture-coordinate shift of emboss (``shift`` mean texels, SCENE.md), in the
    mesh's unit; 0 without a bump (no height map, or scale 0): then only the Gouraud pass runs.
    At most float32's largest, as the kernels take it (a shift of 1e300 texels: the bump term
    F / eps is 0 either way, and the shifts are held to UV_LIMIT)."""
    if tex is None or scene.bump.scale == 0.0:
        return 0.0
    return min(scene.shift * cached_mean_texel(dm, tex), FLOAT32_MAX)


# From how many mesh vertices per image pixel the gathered shading of emboss and normalmap
# computes the per-vertex light at its visits' corners (-DLIGHT_AT_CORNERS, clbump.h) instead of
# reading it from a per-frame pass over every vertex (shift_coords, tangent_lights): that pass's
# cost grows with the mesh, the corners' with the image. The 1M torus (525,312 vertices), paired
# against the pass, light-only frames (the AMD EPYC, the twentieth session; bench/RESULTS.md):
# at 8 vertices a pixel (256 x 256) emboss 0.71-0.73 of its time, normalmap 0.66-0.75; at 4
# (362) 0.815 and 0.769; at 2 (512) 1.00-1.01 and 0.94-1.01; at 1.3 (640) 1.19 and 0.97; at 1
# (724) 1.18 and 1.01.
LIGHT_AT_CORNERS_MIN_VERTICES_PER_PIXEL = 3


def light_at_corners(frame: Frame, dm: DeviceMesh, samples: int, method: str, fused: bool = True) -> bool:
    """Whether a frame's emboss or normalmap shading computes the per-vertex light at its
    corners, so that no per-vertex pass runs: the gathered build, one sample a pixel (several
    would compute it once per offset), emboss's passes fused, and at least
    LIGHT_AT_CORNERS_MIN_VERTICES_PER_PIXEL vertices per pixel."""
    return (method in ("emboss", "normalmap") and frame.shading_build == "gather" and samples == 1 and fused
            and dm.n_vertices >= LIGHT_AT_CORNERS_MIN_VERTICES_PER_PIXEL * frame.width * frame.height)


def vertex_frame_args(dm: DeviceMesh, frames: TangentFrames) -> tuple:
    """What the shading kernels read of each corner with -DLIGHT_AT_CORNERS (passed in every
    build: one signature): positions, normals, tangents, bitangents."""
    return dm.pos, dm.normals, frames.tangents, frames.bitangents


def vertex_groups(dm: DeviceMesh) -> int:
    """Work-items of the per-frame vertex kernels (``shift_coords``, ``tangent_light``): eight
    vertices each, one per float8 lane (tangent.cl)."""
    return -(-dm.n_vertices // 8)


def shift_coords(rt, scene, dm: DeviceMesh, tex: HeightTexture | None, frame: Frame, light, ev: Events):
    """Per frame (not per sample offset: they do not depend on it), emboss's (ds, dt, L_z) per
    vertex for ``light`` (``light_vector``), (nv, 4) float32, in the frame's buffer, for
    ``emboss_passes``."""
    frames = emboss_frames(rt, scene, dm, tex)
    shifts = frame.get(rt, "shifts", 16 * dm.n_vertices)
    k = rt.kernel("tangent.cl", "shift_coords", tangent_defines(rt))
    ev.launch("shift", k, vertex_groups(dm), dm.pos, dm.normals, frames.tangents, frames.bitangents, frames.lengths,
              np.int32(dm.n_vertices), light, np.float32(emboss_shift_length(scene, dm, tex)), shifts)
    return shifts


def tangent_lights(rt, scene, dm: DeviceMesh, frame: Frame, light, ev: Events):
    """Per frame, normalmap's unit ``light`` (``light_vector``) in each vertex's tangent frame,
    (nv, 4) float32, in the frame's buffer, for ``shade_normalmap``."""
    frames = tangent_frames(rt, dm)
    lights = frame.get(rt, "tangent_lights", 16 * dm.n_vertices)
    ev.launch("light", rt.kernel("tangent.cl", "tangent_light", tangent_defines(rt)), vertex_groups(dm), dm.pos,
              dm.normals, frames.tangents, frames.bitangents, np.int32(dm.n_vertices), light, lights)
    return lights


def derived_map(rt, scene, dm: DeviceMesh, tex: HeightTexture, kind: str):
    """A texture derived from the height map once per (height map, mesh, scale, wrap),
    padded like it (normalmap.cl): ``"normal_map"``, the normal map's slopes
    (N'.x, N'.y), (H W, 2) float32; or ``"inverse_length"``, 1/|N'|, (H W,) float32."""
    mpu, mpv = dm.extras.get("mean_lengths") or mean_derivative_lengths(dm.mesh, dm.derivatives, dm.local_positions())
    dm.extras["mean_lengths"] = (mpu, mpv)
    # kept with the texture (it dies with it), keyed by every value it depends on
    key = (kind, mpu, mpv, scene.bump.scale, scene.bump.wrap)
    buf = tex._padded.get(key)
    if buf is None:
        n_padded = (tex.width + 2 * TEX_PAD) * (tex.height + 2 * TEX_PAD)
        buf = rt.buffer({"normal_map": 8, "inverse_length": 4}[kind] * n_padded)
        k = rt.kernel("normalmap.cl", "derive_" + kind, {"WRAP_CLAMP": scene.bump.wrap == "clamp"})
        rt.launch(k, n_padded, tex.padded(scene.bump.wrap), np.int32(tex.width), np.int32(tex.height),
                  np.float32(scene.bump.scale / dm.unit), np.float32(mpu), np.float32(mpv), buf)  # (all in the unit)
        tex._padded[key] = buf
    return buf


EMBOSS_PASSES = ["height F(s,t) [load]", "shifted F(s+ds,t+dt) [accum -]", "Gouraud diffuse L_z [accum +]",
                 "1/|N'| [mult]", "return"]


def emboss_passes(rt, scene, dm: DeviceMesh, tex: HeightTexture | None, frame: Frame, shifts, offset, out, weight,
                  ev: Events, fused: bool, light) -> list[str]:
    """The seed's recipe for one sample offset, with the frame's ``shifts`` (``shift_coords``),
    or, where ``shifts`` is None (``light_at_corners``), the shifts computed at the corners
    from ``light`` (``light_vector``); returns the names of the passes run.

    ``fused`` runs the passes in one kernel with the accumulator in a register
    (the same floats, in the same order: the same bits as separate passes);
    otherwise one kernel per pass into the accumulation buffer, glAccum-style.
    Without a height map (or with scale 0) only the Gouraud pass runs: the bump
    passes would add exactly zero.
    """
    defines = common_defines(scene, tex)
    n = frame.width * frame.height
    eps = emboss_shift_length(scene, dm, tex)
    bumped = eps > 0
    normalize = bumped and scene.normalize
    frames = emboss_frames(rt, scene, dm, tex)
    wh = (frame.width, frame.height)
    common = (frame.vis, frame.local_edges, dm.uvs_for(scene), np.int32(frame.width),
              np.int32(frame.height), np.float32(offset[0]), np.float32(offset[1]))
    dummy = frame.get(rt, "dummy", 16)
    hmap = tex.padded(scene.bump.wrap) if bumped else dummy
    hw, hh = np.int32(tex.width if bumped else 1), np.int32(tex.height if bumped else 1)
    inverse_length = derived_map(rt, scene, dm, tex, "inverse_length") if normalize else dummy
    w = np.float32(scene.bump.scale / dm.unit / eps if bumped else 0.0)  # F / eps, both in the unit
    shading = (np.float32(scene.albedo), np.float32(scene.ambient), np.float32(scene.light.intensity),
               np.float32(scene.background), np.float32(weight), out)
    passes = (EMBOSS_PASSES[:2] if bumped else []) + [EMBOSS_PASSES[2]] + ([EMBOSS_PASSES[3]] if normalize else [])
    if fused:
        # its taps are single floats: gathered where every pass's are, and in the runs of one
        # triangle where only single floats gather fast (runtime.float_tap_gathers)
        gather_taps = rt.fast_gathers or (rt.float_tap_gathers and frame.shading_build == 8)
        at_corners = shifts is None  # (light_at_corners: the gathered build only, emboss.cl)
        if at_corners and frame.shading_build != "gather":
            raise RuntimeError("internal: emboss's shifts at the corners need the gathered build")
        launch_shading(rt, frame, ev, "passes (fused)", "emboss.cl", "emboss_fused",
                       dict(defines, BUMP=bumped, NORMALIZE=normalize, LIGHT_AT_CORNERS=at_corners), *common,
                       dummy if at_corners else shifts, hmap, inverse_length, hw, hh, w, *shading,
                       *vertex_frame_args(dm, frames), frames.lengths, light, np.float32(eps),
                       gather_taps=gather_taps)
        return [p + " (fused)" for p in passes] + ["return (fused)"]
    acc = frame.get(rt, "accum", 4 * n)
    one = dict(defines, LANES=1)  # the separate passes: one pixel per work-item (emboss.cl)
    if bumped:
        ev.launch_image("pass1 height", rt.kernel("emboss.cl", "emboss_height", one), *wh, *common, hmap, hw, hh, w,
                        acc)
        ev.launch_image("pass2 shifted", rt.kernel("emboss.cl", "emboss_shifted", one), *wh, *common, shifts, hmap,
                        hw, hh, -w, acc)
    else:
        ev.launch("accum", rt.kernel("accum.cl", "accum_clear"), n, acc, np.int32(n))
    ev.launch_image("pass3 diffuse", rt.kernel("emboss.cl", "emboss_diffuse", one), *wh, *common, shifts, acc)
    if normalize:
        ev.launch_image("pass4 normalize", rt.kernel("emboss.cl", "emboss_normalize", one), *wh, *common,
                        inverse_length, hw, hh, acc)
    ev.launch("return", rt.kernel("emboss.cl", "emboss_return", defines), n, frame.vis, acc, np.int32(n), *shading)
    return passes + ["return"]


def shade_normalmap(rt, scene, dm: DeviceMesh, tex: HeightTexture | None, frame: Frame, lights, offset, out,
                    weight, ev: Events, light) -> list[str]:
    """Normal map: one pass, the interpolated tangent-space light (the frame's ``lights``,
    ``tangent_lights``, or where ``lights`` is None, ``light_at_corners``, computed at the
    corners from ``light``) dotted with the fetched normal. Without a height map the normal is
    (0, 0, 1): Lambert of L_z."""
    if tex is not None:
        nm, hw, hh = derived_map(rt, scene, dm, tex, "normal_map"), tex.width, tex.height
    else:  # a flat normal map: slopes 0, n = (0, 0, 1), everywhere (padded: 1 + 2 TEX_PAD texels a side)
        nm = frame.buffers.get("flat_normal")
        if nm is None:
            nm = frame.buffers["flat_normal"] = rt.buffer(np.zeros((1 + 2 * TEX_PAD, 1 + 2 * TEX_PAD, 2), np.float32))
        hw = hh = 1
    at_corners = lights is None  # (light_at_corners: the gathered build only, normalmap.cl)
    if at_corners and frame.shading_build != "gather":
        raise RuntimeError("internal: normalmap's light at the corners needs the gathered build")
    launch_shading(rt, frame, ev, "shade", "normalmap.cl", "shade_normalmap",
                   dict(common_defines(scene, tex), LIGHT_AT_CORNERS=at_corners), frame.vis,
                   frame.local_edges, dm.uvs_for(scene), frame.get(rt, "dummy", 16) if at_corners else lights,
                   nm, np.int32(hw), np.int32(hh),
                   np.int32(frame.width), np.int32(frame.height), np.float32(offset[0]), np.float32(offset[1]),
                   np.float32(scene.albedo), np.float32(scene.ambient), np.float32(scene.light.intensity),
                   np.float32(scene.background), np.float32(weight), out,
                   *vertex_frame_args(dm, tangent_frames(rt, dm)), light)
    return ["normal map"]
