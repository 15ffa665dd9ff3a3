"""Pinhole camera of ``SCENE.md``: world -> view -> homogeneous pixel coordinates.

Conventions (float64 here; the kernels get the products as float32):

- view basis: ``f`` = unit(target - eye), ``r`` = unit(f x up), ``u`` = r x f.
  A point p has view coordinates x = (p - eye).r, y = (p - eye).u and
  depth w = (p - eye).f (w > 0 in front of the eye).
- pixels: column x_pix = W/2 + fpix * x / w, row y_pix = H/2 - fpix * y / w with
  fpix = (H/2) / tan(fov_y/2); pixel (r, c) has its centre at (c + 0.5, r + 0.5).
- homogeneous pixel coordinates V = K (x, y, w) = (x_pix * w, y_pix * w, w). The
  rasterizer works on V directly (2D homogeneous rasterization, Olano and Greer
  1997), so triangles that cross the plane w = 0 need no geometric clipping: the
  near plane is a per-sample test w >= near, which is clipping done exactly.
"""

from __future__ import annotations

import math

import numpy as np

from .geometry import SQUARES_SAFE, power_of_two_scale

#: near-plane distance as a fraction of the mesh's bounding-sphere radius. The
#: contract allows up to 1 %; depth is compared as float32 u = d / w - 1, which near the
#: eye has 1/w's relative precision at every distance (raster.cl, at the top), so a small
#: near plane costs no depth precision,
#: and at 1e-5 a camera close to a huge mesh (1 unit from a plane 1e4 across)
#: still sees it. Below that the near clip's projected points (x/near) would
#: approach float32's range for scenes far from the eye.
NEAR_FRACTION = 1e-5


def cross3(a, b) -> np.ndarray:
    """a x b of two 3-vectors, (3,) float64: ``np.cross``'s products and differences, in its
    order, so the same bits, without its ~23 us of axis handling (two a frame:
    ``pixel_projection`` runs once per full frame)."""
    a0, a1, a2 = a.tolist() if isinstance(a, np.ndarray) else (float(x) for x in a)
    b0, b1, b2 = b.tolist() if isinstance(b, np.ndarray) else (float(x) for x in b)
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _normalise(v: np.ndarray) -> np.ndarray:
    """v /= |v| in place, (3,) float64, |v| as ``np.linalg.norm`` computes it (the square root
    of ``v.dot(v)``, so the same bits) without its dispatch: a full frame's Python runs
    with the caches full of the last frame's data, where each numpy call takes several times
    as long as in a loop. Where its squares would overflow or underflow, v is first divided by
    a power of two near its largest component (exact: the same direction)."""
    a, b, c = v.tolist()
    m = max(abs(a), abs(b), abs(c))
    if not 1.0 / SQUARES_SAFE < m < SQUARES_SAFE:
        v /= power_of_two_scale(m)
    v /= math.sqrt(v.dot(v))
    return v


def view_basis(eye, target, up) -> np.ndarray:
    """Rows r, u, f of the view rotation, (3, 3) float64."""
    eye = np.asarray(eye, dtype=np.float64)
    f = _normalise(np.asarray(target, dtype=np.float64) - eye)
    r = _normalise(cross3(f, up))
    u = cross3(r, f)
    return np.array([r, u, f])


def eye_in_view(R: np.ndarray, camera, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The eye's view coordinates from ``origin``, R (eye - origin), (3,) float64; R is the
    camera's ``view_basis``.

    Computed as R (target - origin) - (0, 0, f . (target - eye)): the basis makes R (eye - target)
    exactly that, but its product in float64 is not, by f's rounding (~1e-16) times the eye's
    distance from the target in x and y, and that moved every ray. Seen obliquely from 2e14 times
    a mesh's radius (a telephoto view, 64 x 48), the target had been 0.4 pixels from the image's
    centre, from 2e16 times 15 pixels. The basis's own rounding now turns the view about the
    target, by ~1e-16 radians."""
    (tx, ty, tz), (ex, ey, ez) = camera.target, camera.eye
    ox, oy, oz = (float(c) for c in origin)
    a, b, c = tx - ox, ty - oy, tz - oz
    (r0, r1, r2), (u0, u1, u2), (f0, f1, f2) = R.tolist()
    along = f0 * (tx - ex) + f1 * (ty - ey) + f2 * (tz - ez)  # |target - eye|, to an ulp or two
    # (Python's floats: numpy's products of three numbers took 5 us more a full frame)
    return np.array([r0 * a + r1 * b + r2 * c, u0 * a + u1 * b + u2 * c, (f0 * a + f1 * b + f2 * c) - along])


def focal_pixels(fov_y: float, height: int) -> float:
    """Focal length in pixels for a vertical field of view in degrees."""
    return (height / 2.0) / math.tan(math.radians(fov_y) / 2.0)


def intrinsics(fov_y: float, width: int, height: int) -> np.ndarray:
    """K, (3, 3) float64: view (x, y, w) -> homogeneous pixel coordinates."""
    fp = focal_pixels(fov_y, height)
    return np.array([[fp, 0.0, width / 2.0], [0.0, -fp, height / 2.0], [0.0, 0.0, 1.0]])


def pixel_projection(camera, origin=(0.0, 0.0, 0.0), unit: float = 1.0) -> np.ndarray:
    """(3, 4) float64 matrix taking points relative to ``origin``, in units of ``unit``, to
    V / ``unit`` (the same pixel coordinates: V is homogeneous).

    Parameters
    ----------
    camera : clbump.scene.Camera
    origin : (3,) array_like
        Where local coordinates are measured from (the mesh centre): the kernels
        get positions relative to it, so far-off meshes keep float32 precision.
    unit : float
        Their unit of length in world units (the mesh's, ``pipeline.length_unit``).
    """
    R = view_basis(camera.eye, camera.target, camera.up)
    K = intrinsics(camera.fov_y, camera.width, camera.height)
    M = np.empty((3, 4))
    M[:, :3] = K @ R
    M[:, 3] = K @ -eye_in_view(R, camera, origin) / unit
    return M


def frame_sphere(centre, radius: float, fov_y: float, width: int, height: int, direction=(0.0, 0.0, 1.0)):
    """Eye and target that frame a bounding sphere, with 5 % margin.

    The eye looks at ``centre`` from ``direction``, far enough that the sphere
    fits the narrower of the two fields of view.

    Returns
    -------
    eye, target : tuple of 3 floats
    """
    half_v = math.radians(fov_y) / 2.0
    half_h = math.atan(math.tan(half_v) * width / height)
    half = min(half_v, half_h)
    dist = (radius if radius > 0 else 1.0) / math.sin(half) * 1.05
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    c = np.asarray(centre, dtype=np.float64)
    return tuple(c + dist * d), tuple(c)
