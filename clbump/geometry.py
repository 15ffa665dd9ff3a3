"""Per-triangle surface derivatives, float64: the one place P_u and P_v are solved.

Both the OpenCL pipeline (which uploads them once per mesh) and the float64
reference use these, so the two agree on which triangles are UV-degenerate.
"""

from __future__ import annotations

import math

import numpy as np

#: A triangle whose 2x2 UV edge matrix has |det| <= this has no P_u, P_v (SCENE.md).
UV_DET_EPS = 1e-12


#: Magnitudes within (1 / SQUARES_SAFE, SQUARES_SAFE) have squares, and sums of three squares,
#: well inside float64's normal range: the hot paths that normalise a 3-vector (the view basis,
#: the light's direction) scale it first (``power_of_two_scale``) only outside it.
SQUARES_SAFE = 1e140

#: float32's largest value: what the kernels take as a float must not exceed it.
FLOAT32_MAX = float(np.finfo(np.float32).max)
#: float32's smallest normal value, 2^-126.
FLOAT32_TINY = float(np.finfo(np.float32).tiny)


def power_of_two_scale(x: float) -> float:
    """2^e with ``x`` / 2^e in [0.5, 1) for a finite ``x`` > 0, else 1.

    Dividing by it is exact, so a length, or a vector's components, divided by it are the
    same numbers times a power of two, near 1 instead of anywhere in float64's or float32's
    range: what overflows or underflows there as its square or cube does not."""
    if not (x > 0 and math.isfinite(x)):
        return 1.0
    return math.ldexp(1.0, math.frexp(x)[1])


def norm3(v) -> float:
    """|v| of a 3-vector, float64, computed on v divided by a power of two near its largest
    component (``power_of_two_scale``): ``np.linalg.norm``'s bits wherever its squares neither
    overflow nor underflow, and the norm where they would."""
    v = np.asarray(v, dtype=np.float64)
    s = power_of_two_scale(float(np.abs(v).max()))
    return s * float(np.linalg.norm(v / s))


def normalize_rows(v: np.ndarray) -> np.ndarray:
    """Rows of ``v``, (n, 3) float64, scaled to unit length; a zero row stays zero. Each row is
    divided by a power of two near its largest component first (``power_of_two_scale``), which
    changes no bit of the result but keeps its squares from overflowing or underflowing."""
    v = np.asarray(v, dtype=np.float64)
    m = np.abs(v).max(axis=1, initial=0.0)
    ok = (m > 0) & np.isfinite(m)
    scale = np.where(ok, np.ldexp(1.0, np.frexp(np.where(ok, m, 1.0))[1]), 1.0)
    w = v / scale[:, None]
    length = np.linalg.norm(w, axis=1, keepdims=True)
    return np.where(length > 0, w / np.where(length > 0, length, 1.0), 0.0)


def repeat_uv_shift(uvs: np.ndarray) -> np.ndarray:
    """(2,) float64: the integer part of the median of (V, 2) ``uvs``. A repeat lookup does not
    see an integer shift, and uvs less it, exact in float64, lie near [0, 1]: interpolated
    (float32 on the device, float64 in the reference) far from it, they keep less of their
    fraction (float32 ~6e-5 of it near u = 1000, float64 2^-12 near 2^40). The median, not the
    centre of their box: one vertex at u = 1e300 (a corrupted file) would have moved the centre,
    and every other UV with it to where float64 holds no fraction."""
    if not len(uvs):
        return np.zeros(2)
    return np.floor(np.median(uvs, axis=0))


def triangle_derivatives(positions: np.ndarray, uvs: np.ndarray, faces: np.ndarray):
    """Partial derivatives of position with respect to u and v, per triangle.

    Solves ``[p1 - p0, p2 - p0] = [P_u, P_v] [[du1, du2], [dv1, dv2]]``.

    Parameters
    ----------
    positions : (V, 3) float64
    uvs : (V, 2) float64
    faces : (F, 3) int

    Returns
    -------
    pu, pv : (F, 3) float64
        Zero on UV-degenerate triangles.
    degenerate : (F,) bool
        True where |det| of the UV edge matrix is <= ``UV_DET_EPS``, and where det, P_u or P_v
        is not finite in float64 (UV edges near 1e300: no P_u, P_v to use either).
    """
    p0, p1, p2 = (positions[faces[:, i]] for i in range(3))
    t0, t1, t2 = (uvs[faces[:, i]] for i in range(3))
    dp1, dp2 = p1 - p0, p2 - p0
    d1, d2 = t1 - t0, t2 - t0
    with np.errstate(over="ignore", invalid="ignore"):  # (UV edges past float64's square root)
        det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
        degenerate = ~(np.abs(det) > UV_DET_EPS) | ~np.isfinite(det)
        inv = np.where(degenerate, 0.0, 1.0 / np.where(degenerate, 1.0, det))[:, None]
        pu = (dp1 * d2[:, 1:2] - dp2 * d1[:, 1:2]) * inv
        pv = (dp2 * d1[:, 0:1] - dp1 * d2[:, 0:1]) * inv
    unusable = ~(np.isfinite(pu).all(axis=1) & np.isfinite(pv).all(axis=1))
    if unusable.any():
        degenerate = degenerate | unusable
        pu[unusable] = pv[unusable] = 0.0
    return pu, pv, degenerate


def _regular_triangles(mesh, derivatives=None, positions=None):
    """P_u, P_v and 3D area per triangle, the area zeroed on UV-degenerate triangles
    (``derivatives``: triangle_derivatives' result when the caller has it already; ``positions``:
    the mesh's positions in another origin and unit, where the caller measures in those)."""
    positions = mesh.positions if positions is None else positions
    pu, pv, degenerate = derivatives or triangle_derivatives(positions, mesh.uvs, mesh.faces)
    p = positions[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    return pu, pv, np.where(degenerate, 0.0, area)


def mean_texel(mesh, width: int, height: int, derivatives=None, positions=None) -> float:
    """The mesh's mean texel size in world units, or in the unit of ``positions`` (SCENE.md,
    "Emboss", step 2): the area-weighted mean over triangles of sqrt(|P_u| / W * |P_v| / H)."""
    pu, pv, area = _regular_triangles(mesh, derivatives, positions)
    texel = np.sqrt(np.linalg.norm(pu, axis=1) / width * np.linalg.norm(pv, axis=1) / height)
    return float((area * texel).sum() / area.sum()) if area.sum() > 0 else 0.0


def mean_derivative_lengths(mesh, derivatives=None, positions=None) -> tuple[float, float]:
    """Area-weighted mean |P_u| and |P_v| over the UV-regular triangles (in world units, or in
    the unit of ``positions``)."""
    pu, pv, area = _regular_triangles(mesh, derivatives, positions)
    if area.sum() <= 0:
        return 1.0, 1.0
    return (float((area * np.linalg.norm(pu, axis=1)).sum() / area.sum()),
            float((area * np.linalg.norm(pv, axis=1)).sum() / area.sum()))
