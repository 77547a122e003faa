"""The paper's analytic compensation (eqs. 12-18), generalised to K arms.

F_a(alpha) = G^W F_o^d + N(alpha). Each disturbed arm d is compensated by the
other compensating arms C_d = C \\ {d} (C itself when d is its only member):

    N = -sum_d  G^W_{C_d} G_d F_d^ext,        N zero outside C_d,

and per axis (alpha in [0, 1]^6, object axes):

    N(alpha) = -sum_d G^W_{C_d} R6 diag(alpha) R6^T G_d F_d^ext.

Both are linear in alpha, N(alpha) = B alpha, with B of shape 6K x 1 (scalar)
or 6K x 6 (per axis). This module only builds B; it knows nothing of limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coopload.core.grasp import weighted_inverse


def compensator_sets(compensating: np.ndarray) -> list[tuple[int, ...]]:
    """C_d for every arm d (the arms that absorb d's disturbance)."""
    c = tuple(int(i) for i in np.flatnonzero(compensating))
    out = []
    for d in range(len(compensating)):
        others = tuple(i for i in c if i != d)
        out.append(others if others else c)
    return out


@dataclass
class Compensation:
    """N(alpha) = B @ alpha and the object wrench it cancels (all world axes).

    ``w_comp`` (6,) is the sum of G_d F_d^ext over the disturbances that have a
    compensator; with C non-empty it equals w_ext = G F^ext.
    Shapes: b (6K, p), w_comp (6,).
    """

    b: np.ndarray
    w_comp: np.ndarray


class CompensationPlan:
    """N(alpha) = B alpha for a fixed structure (K, C, W, alpha mode), built per tick.

    The sets C_d and their column indices are found once. A single-arm set
    {c} needs no inverse: G^W_{c} = G_c^-1 = 2 I - G_c exactly (G_c is
    [[I, 0], [S(r_c), I]]), whatever the weights. Larger sets use
    ``weighted_inverse``. ``g`` is the tick's G.
    """

    def __init__(self, compensating: np.ndarray, w_diag: np.ndarray, per_axis: bool,
                 sets: list[tuple[int, ...]] | None = None):
        self.k = len(compensating)
        self.w_diag = w_diag
        self.per_axis = per_axis
        self.p = 6 if per_axis else 1
        self.sets = compensator_sets(compensating) if sets is None else sets
        self._cols = {s: np.concatenate([np.arange(6 * i, 6 * i + 6) for i in s])
                      for s in set(self.sets) if len(s) > 1}
        self._two_eye = 2.0 * np.eye(6)

    def __call__(self, g: np.ndarray, disturbances: np.ndarray, r6: np.ndarray | None = None) -> Compensation:
        k = self.k
        b = np.zeros((6 * k, self.p))
        w_comp = np.zeros(6)
        hit = disturbances.any(axis=1).tolist()
        inverses: dict[tuple[int, ...], np.ndarray] = {}
        for d in range(k):
            s = self.sets[d]
            if not s or not hit[d]:
                continue
            wrench_at_com = g[:, 6 * d : 6 * d + 6] @ disturbances[d]
            w_comp += wrench_at_com
            u = (r6 * (r6.T @ wrench_at_com)) if self.per_axis else wrench_at_com
            if len(s) == 1:
                c = s[0]
                inv_c = self._two_eye - g[:, 6 * c : 6 * c + 6]
                if self.per_axis:
                    b[6 * c : 6 * c + 6] -= inv_c @ u
                else:
                    b[6 * c : 6 * c + 6, 0] -= inv_c @ u
                continue
            if s not in inverses:
                cols = self._cols[s]
                inverses[s] = (cols, weighted_inverse(g[:, cols], self.w_diag[cols]))
            cols, inv = inverses[s]
            if self.per_axis:
                b[cols] -= inv @ u
            else:
                b[cols, 0] -= inv @ u
        return Compensation(b=b, w_comp=w_comp)
