"""Refuse, before it starts, a render that needs more memory than the machine has.

PoCL runs on the CPU: its "device memory" is the machine's memory, shared with the
host arrays. A render at 16384 x 16384 allocates gigabytes of image-sized buffers, and
running out midway either raises an OpenCL error after seconds of work or gets the
process killed; neither tells the user what was wrong with the scene. So the CLI (and
``Renderer.render``) estimate the bytes a render needs from the scene and the sizes of
its mesh and height map, and compare with the memory available now.

The estimate is deliberately simple and a little generous (it is a guard, not an
allocator), in bytes:

- per pixel: visibility buffer 8, image 4, accumulation buffer 4 (emboss; also the
  supersampling buffer when ``samples > 1``: 4 more), and the host copy of the image 4;
- per triangle: 9 float4 of setup data (edge functions, local edges with the face,
  depth plane, bounding box) = 144 and its bit in the masks of large triangles (1, rounded up), plus
  P_u, P_v (32) and the face indices (16) on the device and 12 on the host, and 2 initial
  tile-bin entries (a triangle 4 and its rows 1: 10), and for blinn its corner record (64,
  read by the gathered shading; counted whatever the build);
- per 8 x 8 tile: its count and offset (8) and 8 initial bin entries (40);
- per vertex: about 100 on the device (position, normal, UV, transformed position, tangent
  frame, shifts) and 64 on the host (float64 positions, normals, UVs);
- per height-map texel: the height (4, padded), and, by method, the height-difference
  texture of blinn (8), the derived normal map of normalmap (8) or the 1/|N'| texture of
  emboss ``normalize`` (4);
  and the float64 host copy made while loading (8).
"""

from __future__ import annotations

import os

from .errors import InputError

__all__ = ["estimate_render_bytes", "available_bytes", "check_memory"]

PER_PIXEL_VISIBILITY = 8
PER_PIXEL_IMAGE = 4
PER_TRIANGLE = 9 * 16 + 1 + 32 + 16 + 12 + 2 * 5
PER_TRIANGLE_BLINN = 64  # the corner record (pipeline.CORNER_RECORD_BYTES)
PER_VERTEX = 100 + 64
TEX_PAD = 3  # border texels on every side of a device texture (pipeline.TEX_PAD)
PER_TILE = 8 + 8 * 5  # tile count and offset, and the bins' initial 8 entries per tile (pipeline.Frame)


def estimate_render_bytes(scene, n_vertices: int, n_faces: int, tex_shape=None) -> int:
    """Bytes of memory (device and host together) a render of ``scene`` needs.

    Parameters
    ----------
    scene : clbump.scene.Scene
        Its camera size, method, samples and ``normalize`` count.
    n_vertices, n_faces : int
        Size of the mesh.
    tex_shape : (int, int) or None
        (height, width) of the height map, None without one.

    Returns
    -------
    int
    """
    pixels = int(scene.camera.width) * int(scene.camera.height)
    per_pixel = PER_PIXEL_VISIBILITY + 2 * PER_PIXEL_IMAGE  # visibility, device image, host image
    if scene.method == "emboss":
        per_pixel += 4  # accumulation buffer
    if scene.samples > 1:
        per_pixel += 4  # supersampling accumulation
    tiles = -(-int(scene.camera.width) // 8) * -(-int(scene.camera.height) // 8)
    per_triangle = PER_TRIANGLE + (PER_TRIANGLE_BLINN if scene.method == "blinn" else 0)
    total = (pixels * per_pixel + tiles * PER_TILE + int(n_faces) * per_triangle
             + int(n_vertices) * PER_VERTEX)
    if tex_shape is not None:
        h, w = (int(x) for x in tex_shape)
        texels = h * w
        padded = (h + 2 * TEX_PAD) * (w + 2 * TEX_PAD)
        per_padded = 4
        if scene.method in ("blinn", "normalmap"):
            per_padded += 8
        elif scene.normalize:
            per_padded += 4
        total += padded * per_padded + texels * 8
    return int(total)


def available_bytes() -> int | None:
    """Memory available to a new allocation now: ``MemAvailable`` of /proc/meminfo where
    there is one (Linux), else the physical memory; None if neither can be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _gib(n: int) -> str:
    return f"{n / 2**30:.2f} GiB"


def check_memory(scene, n_vertices: int, n_faces: int, tex_shape=None, available: int | None = None) -> int:
    """Raise :class:`InputError` naming the scene file if the render would not fit in memory.

    Parameters
    ----------
    scene : clbump.scene.Scene
    n_vertices, n_faces : int
    tex_shape : (int, int) or None
        (height, width) of the height map.
    available : int, optional
        Bytes available (default: :func:`available_bytes`, read now).

    Returns
    -------
    int
        The estimate, in bytes, when it fits (or when the available memory is unknown).
    """
    need = estimate_render_bytes(scene, n_vertices, n_faces, tex_shape)
    if available is None:
        available = available_bytes()
    if available is not None and need > available:
        cam = scene.camera
        tex = "" if tex_shape is None else f", a {tex_shape[1]}x{tex_shape[0]} height map"
        raise InputError(scene.source, f"a {cam.width}x{cam.height} {scene.method} render of {n_faces} "
                                       f"triangles{tex} needs about {_gib(need)} of memory, but only "
                                       f"{_gib(available)} is available; make the image smaller")
    return need
