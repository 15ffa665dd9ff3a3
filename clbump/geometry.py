"""Per-triangle surface derivatives, float64: the one place P_u and P_v are solved.

Both the OpenCL pipeline (which uploads them once per mesh) and the float64
reference use these, so the two agree on which triangles are UV-degenerate.
"""

from __future__ import annotations

import numpy as np

#: A triangle whose 2x2 UV edge matrix has |det| <= this has no P_u, P_v (SCENE.md).
UV_DET_EPS = 1e-12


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
        True where |det| of the UV edge matrix is <= ``UV_DET_EPS``.
    """
    p0, p1, p2 = (positions[faces[:, i]] for i in range(3))
    t0, t1, t2 = (uvs[faces[:, i]] for i in range(3))
    dp1, dp2 = p1 - p0, p2 - p0
    d1, d2 = t1 - t0, t2 - t0
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    degenerate = ~(np.abs(det) > UV_DET_EPS)
    inv = np.where(degenerate, 0.0, 1.0 / np.where(degenerate, 1.0, det))[:, None]
    pu = (dp1 * d2[:, 1:2] - dp2 * d1[:, 1:2]) * inv
    pv = (dp2 * d1[:, 0:1] - dp1 * d2[:, 0:1]) * inv
    return pu, pv, degenerate


def _regular_triangles(mesh, derivatives=None):
    """P_u, P_v and 3D area per triangle, the area zeroed on UV-degenerate triangles
    (``derivatives``: triangle_derivatives' result when the caller has it already)."""
    pu, pv, degenerate = derivatives or triangle_derivatives(mesh.positions, mesh.uvs, mesh.faces)
    p = mesh.positions[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    return pu, pv, np.where(degenerate, 0.0, area)


def mean_texel(mesh, width: int, height: int, derivatives=None) -> float:
    """The mesh's mean texel size in world units (SCENE.md, "Emboss", step 2): the
    area-weighted mean over triangles of sqrt(|P_u| / W * |P_v| / H)."""
    pu, pv, area = _regular_triangles(mesh, derivatives)
    texel = np.sqrt(np.linalg.norm(pu, axis=1) / width * np.linalg.norm(pv, axis=1) / height)
    return float((area * texel).sum() / area.sum()) if area.sum() > 0 else 0.0


def mean_derivative_lengths(mesh, derivatives=None) -> tuple[float, float]:
    """Area-weighted mean |P_u| and |P_v| over the UV-regular triangles."""
    pu, pv, area = _regular_triangles(mesh, derivatives)
    if area.sum() <= 0:
        return 1.0, 1.0
    return (float((area * np.linalg.norm(pu, axis=1)).sum() / area.sum()),
            float((area * np.linalg.norm(pv, axis=1)).sum() / area.sum()))
