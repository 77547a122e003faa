"""Grasp matrix and its weighted generalised inverse.

Conventions: every vector is in world axes. A wrench is (force [N], torque [N*m]),
force first. Arm i grasps the object at r_i, the vector from the object's centre
of mass to the grasp point [m]. The torque of a wrench is taken about its own
point of application, so the wrench F_i applied by arm i at its grasp point acts
on the object's COM as G_i F_i with G_i = [[I, 0], [S(r_i), I]].
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dposv as _dposv


def skew(v: np.ndarray) -> np.ndarray:
    """S(v) with S(v) @ u == cross(v, u)."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def grasp_block(r: np.ndarray) -> np.ndarray:
    """G_i (6x6): maps arm i's wrench at its grasp point r [m] to the COM."""
    g = np.eye(6)
    g[3:, :3] = skew(r)
    return g


def grasp_matrix(grasps: np.ndarray) -> np.ndarray:
    """G = [G_1 ... G_K] (6 x 6K) for grasp points ``grasps`` (K x 3, m)."""
    grasps = np.asarray(grasps, dtype=float).reshape(-1, 3)
    k = grasps.shape[0]
    g = np.zeros((6, 6 * k))
    for i, r in enumerate(grasps):
        g[:3, 6 * i : 6 * i + 3] = np.eye(3)
        g[3:, 6 * i : 6 * i + 3] = skew(r)
        g[3:, 6 * i + 3 : 6 * i + 6] = np.eye(3)
    return g


def share_weights(mass_shares: np.ndarray, inertia_shares: np.ndarray) -> np.ndarray:
    """Diagonal of W = blockdiag(m_i I3, j_i I3), a vector of length 6K."""
    m = np.asarray(mass_shares, dtype=float)
    j = np.asarray(inertia_shares, dtype=float)
    return np.column_stack([m, m, m, j, j, j]).ravel()


def weighted_inverse(g: np.ndarray, w_diag: np.ndarray | None = None) -> np.ndarray:
    """G^W = W G^T (G W G^T)^-1, a right inverse of G (G G^W = I). Shape (6K, 6).

    With W = I this is the Moore-Penrose pseudo-inverse G^+ that the paper uses.
    With load-share weights (m_i, j_i) it is the non-squeezing inverse of
    Erhart & Hirche (2015): a larger share gives that arm more of the load.
    G W G^T is symmetric positive definite, so one Cholesky solve (LAPACK dposv)
    gives it. Raises LinAlgError when G W G^T is singular.
    """
    wgt = g.T if w_diag is None else np.asarray(w_diag, dtype=float)[:, None] * g.T
    _, x, info = _dposv(g @ wgt, wgt.T, overwrite_a=1)
    if info:
        raise np.linalg.LinAlgError("singular matrix" if info > 0 else f"dposv argument {-info}")
    return x.T


def rotation_from_quaternion(quat_wxyz) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion, normalised first."""
    w, x, y, z = np.asarray(quat_wxyz, dtype=float) / np.linalg.norm(quat_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def wrench_rotation(rot: np.ndarray) -> np.ndarray:
    """R6 = blockdiag(R, R): rotates a wrench's force and torque alike."""
    r6 = np.zeros((6, 6))
    r6[:3, :3] = rot
    r6[3:, 3:] = rot
    return r6


class GraspMatrixBuilder:
    """G = [G_1 ... G_K] for a fixed K, filled in place each tick.

    The identity blocks are written once; a tick only scatters the 6K entries
    of the S(r_i) blocks. The returned array is reused by the next call (copy
    it to keep it).
    """

    # S(v) = [[0, -z, y], [z, 0, -x], [-y, x, 0]]: (row, col, component of v, sign)
    _SKEW = ((0, 1, 2, -1.0), (0, 2, 1, 1.0), (1, 0, 2, 1.0), (1, 2, 0, -1.0), (2, 0, 1, -1.0), (2, 1, 0, 1.0))

    def __init__(self, k: int):
        self.k = k
        self._g = grasp_matrix(np.zeros((k, 3)))
        entries = [(3 + r, 6 * i + c, 3 * i + comp, s) for i in range(k) for r, c, comp, s in self._SKEW]
        rows, cols, src, sign = zip(*entries) if entries else ((), (), (), ())
        self._at = (np.array(rows, dtype=np.intp), np.array(cols, dtype=np.intp))
        self._src = np.array(src, dtype=np.intp)
        self._sign = np.array(sign, dtype=float)

    def __call__(self, grasps: np.ndarray) -> np.ndarray:
        self._g[self._at] = grasps.ravel()[self._src] * self._sign
        return self._g
