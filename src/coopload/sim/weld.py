"""The internal wrench measured in the physics: what each grasp weld transmits to the rod.

MuJoCo solves every weld as 6 constraint rows (efc rows of the equality, in
the order of the model's equalities, before every other kind of constraint).
Weld i's generalised force on the system is J_i^T lambda_i (J_i: its rows of
efc_J, lambda_i: its rows of efc_force); read on the rod's free joint it is the
wrench the weld applies to the rod: the first three dofs give the force (world
axes), the last three the torque about the body origin -- the rod's COM
(body_ipos = 0, checked below) -- in object axes, because a free joint's angular
velocity is in the body frame. At grasp point r_i (world, from the COM) that
wrench is W_i = (f_i, R tau_i - r_i x f_i), the convention of coopload/core/grasp.py.

Stacked W = (W_1 ... W_K), the internal part is (I - G^W G) W, each arm's block
rotated into object axes (R6^T), the quantity the allocator predicts as
(I - G^W G)(F + F^ext). The Gram solve is batched over ticks, so the loop only
records lambda's rod projection, the grasps and the rotation.
"""

from __future__ import annotations

import mujoco
import numpy as np

ROWS_PER_WELD = 6


class WeldProbe:
    """Per tick, the generalised force of each grasp weld on the rod's 6 dofs.

    ``read(out)`` writes (K, 6) into ``out`` (row i: weld i's force, world
    axes, then torque about the COM, object axes) from the last mj_step2.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, welds: list[int], rod_body: int,
                 rod_dadr: int):
        if mujoco.mj_isSparse(model):
            raise ValueError("WeldProbe reads a dense efc_J (model.opt.jacobian: dense or auto with nv < 60)")
        if np.any(model.body_ipos[rod_body] != 0.0):
            raise ValueError("the rod's inertial frame must sit at its body origin (the COM)")
        if list(welds) != list(range(len(welds))) or model.neq != len(welds):
            raise ValueError("the grasp welds must be the model's only equalities, in arm order")
        self.model, self.data = model, data
        self.k = len(welds)
        self.n_rows = ROWS_PER_WELD * self.k
        self.nv = model.nv
        self.rod = slice(rod_dadr, rod_dadr + 6)
        # lam_blk (K, 6K): weld i's multipliers on its own rows, zero elsewhere; _diag views those blocks
        self.lam_blk = np.zeros((self.k, self.n_rows))
        item = self.lam_blk.itemsize
        self._diag = np.lib.stride_tricks.as_strided(
            self.lam_blk, shape=(self.k, ROWS_PER_WELD), strides=((self.n_rows + ROWS_PER_WELD) * item, item))

    def check_rows(self):
        """The first 6K efc rows are the welds' (call after a step)."""
        d = self.data
        n = self.n_rows
        ok = (d.nefc >= n and np.all(d.efc_type[:n] == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
              and np.array_equal(d.efc_id[:n], np.repeat(np.arange(self.k), ROWS_PER_WELD)))
        if not ok:
            raise RuntimeError("efc rows: the grasp welds are not the first constraint rows")

    def read(self, out: np.ndarray):
        d, n = self.data, self.n_rows
        self._diag[...] = d.efc_force[:n].reshape(self.k, ROWS_PER_WELD)
        jrod = d.efc_J[: n * self.nv].reshape(n, self.nv)[:, self.rod]
        np.dot(self.lam_blk, jrod, out=out)

    def reader(self, compiled: bool | None = None):
        """``read`` as a function of ``out`` alone, its lookups bound once (for the loop).

        It has ``check_rows`` as an attribute. efc_force and efc_J are fetched every call:
        MuJoCo places them anew in its arena each step. ``compiled``: None takes the
        controller's compiled module (coopload/sim/_controller.c) when it was built, False numpy.
        """
        d, n, nv, rod = self.data, self.n_rows, self.nv, self.rod
        from coopload.sim.controller import kernel

        mod = kernel() if compiled is not False else None
        if mod is not None:  # the same product without the numpy calls (~2 us a tick of ~30)
            fn, k, r0 = mod.weld_rod_forces, self.k, rod.start

            def read_c(out):
                fn(d.efc_force, d.efc_J, k, nv, r0, out)

            read_c.check_rows = self.check_rows
            return read_c
        lam_blk, dot, mul = self.lam_blk, np.dot, np.multiply
        mask = np.zeros_like(lam_blk)  # 1 on weld i's own rows: lam_blk = mask * lambda in one call
        for i in range(self.k):
            mask[i, ROWS_PER_WELD * i : ROWS_PER_WELD * (i + 1)] = 1.0

        def read(out):
            mul(mask, d.efc_force[:n], out=lam_blk)
            dot(lam_blk, d.efc_J[: n * nv].reshape(n, nv)[:, rod], out=out)

        read.check_rows = self.check_rows
        return read


def grasp_wrenches(rod_force, grasps, rot):
    """W_i at the grasp points (world axes) from the welds' rod-dof forces.

    rod_force (n, K, 6): force (world), torque about the COM (object axes);
    grasps (n, K, 3) r_i world; rot (n, 3, 3). Returns (n, K, 6).
    """
    f = rod_force[..., :3]
    tau_com = np.einsum("nab,nkb->nka", rot, rod_force[..., 3:])
    return np.concatenate([f, tau_com - np.cross(grasps, f)], axis=-1)


def internal_object_axes(wrenches, grasps, rot, w_diag=None, chunk: int = 20000):
    """(I - G^W G) W per tick, each arm's block in object axes (R6^T), (n, K, 6).

    wrenches (n, K, 6) world axes at the grasp points; G^W = W G^T (G W G^T)^-1
    with W = diag(w_diag) (6K; None = identity, G^W = G^+), as coopload.core.grasp.
    """
    n, k, _ = wrenches.shape
    w = np.ones(6 * k) if w_diag is None else np.asarray(w_diag, dtype=float)
    w = w.reshape(k, 6)
    out = np.empty_like(wrenches)
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        wr, r, R = wrenches[a:b], grasps[a:b], rot[a:b]
        m = b - a
        # w_o = sum_i G_i W_i: force sum, torque sum + r_i x f_i
        w_o = np.empty((m, 6))
        w_o[:, :3] = wr[..., :3].sum(1)
        w_o[:, 3:] = (wr[..., 3:] + np.cross(r, wr[..., :3])).sum(1)
        # G W G^T = sum_i G_i W_i G_i^T, G_i = [[I, 0], [S(r_i), I]]
        s = np.zeros((m, k, 3, 3))
        s[..., 0, 1], s[..., 0, 2], s[..., 1, 2] = -r[..., 2], r[..., 1], -r[..., 0]
        s[..., 1, 0], s[..., 2, 0], s[..., 2, 1] = r[..., 2], -r[..., 1], r[..., 0]
        wm, wj = w[:, 0][None, :, None, None], w[:, 3][None, :, None, None]
        gwg = np.zeros((m, 6, 6))
        eye = np.eye(3)
        gwg[:, :3, :3] = (wm * eye).sum(1)
        low = (wm * s).sum(1)  # S(r_i) m_i
        gwg[:, 3:, :3] = low
        gwg[:, :3, 3:] = np.swapaxes(low, 1, 2)
        gwg[:, 3:, 3:] = (wm * s @ np.swapaxes(s, 2, 3) + wj * eye).sum(1)
        y = np.linalg.solve(gwg, w_o[..., None])[..., 0]  # (G W G^T)^-1 w_o
        # (G^W w_o)_i = W_i G_i^T y = (m_i (y_f - r_i x y_m), j_i y_m)
        gw = np.empty((m, k, 6))
        gw[..., :3] = w[None, :, :3] * (y[:, None, :3] - np.cross(r, y[:, None, 3:]))
        gw[..., 3:] = w[None, :, 3:] * y[:, None, 3:]
        internal_world = wr - gw
        # R6^T per arm block: rows v @ R
        out[a:b, :, :3] = np.einsum("nkb,nba->nka", internal_world[..., :3], R)
        out[a:b, :, 3:] = np.einsum("nkb,nba->nka", internal_world[..., 3:], R)
    return out
