"""Random allocation problems with limits that bind, for the QP tests."""

import numpy as np

from coopload.core import Allocator, ArmConfig

from .reference import analytic


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def random_problem(seed, k=2, n_comp=1, both_hit=False, internal=False, tight=True):
    rng = np.random.default_rng(seed)
    grasps = np.array([[-0.25 + 0.5 * i / max(k - 1, 1), rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05)]
                       for i in range(k)])
    J = [rng.normal(scale=0.5, size=(6, 7)) for _ in range(k)]
    b = [rng.normal(scale=10, size=7) for _ in range(k)]
    dist = np.zeros((k, 6))
    dist[0] = np.r_[rng.uniform(-20, 20, 2), rng.uniform(20, 60), rng.uniform(-3, 3, 3)]
    if both_hit:
        dist[1] = np.r_[rng.uniform(-30, 30, 3), rng.uniform(-2, 2, 3)]
    comp = [False] * (k - n_comp) + [True] * n_comp
    if both_hit:
        comp = [True] * k
    fo = np.r_[rng.uniform(-5, 5, 2), 33.9, rng.uniform(-1, 1, 3)]
    fa1, f0, _, _ = analytic(fo, grasps, dist, comp)
    tau_max = []
    for i in range(k):
        t0 = J[i].T @ f0[6 * i : 6 * i + 6] + b[i]
        t1 = J[i].T @ fa1[6 * i : 6 * i + 6] + b[i]
        if not tight:
            tau_max.append(np.abs(t0) + 3.0 * np.abs(t1 - t0) + 1.0)
            continue
        grow = np.abs(t1) - np.abs(t0)  # how much full compensation adds to |tau|
        u = rng.uniform(0.2, 1.2, 7)
        u[np.argmax(grow)] = 0.5
        tau_max.append(np.where(grow > 0.5, np.abs(t0) + grow * u, np.abs(t0) + 1.0 + np.abs(grow)))
    p = dict(grasps=grasps, J=J, b=b, dist=dist, comp=comp, fo=fo, tau_max=tau_max)
    if internal:
        # bound between the internal wrench at alpha = 0 and at alpha = 1 (same bound for every arm)
        g = np.hstack([np.block([[np.eye(3), np.zeros((3, 3))], [_skew(r), np.eye(3)]]) for r in grasps])
        proj = np.eye(6 * k) - np.linalg.pinv(g) @ g
        i0 = np.abs(proj @ (f0 + dist.ravel())).reshape(k, 6).max(axis=0)
        i1 = np.abs(proj @ (fa1 + dist.ravel())).reshape(k, 6).max(axis=0)
        p["internal"] = np.maximum(i0 + 0.6 * np.maximum(i1 - i0, 0), i0 + 0.5) + 0.1
    return p


def solve(p, solver="proxsuite", **kw):
    arms = [ArmConfig(f"arm{i + 1}", p["comp"][i], 7, tuple(p["tau_max"][i])) for i in range(len(p["grasps"]))]
    internal = None
    if p.get("internal") is not None:
        internal = (tuple(p["internal"][:3]), tuple(p["internal"][3:]))
    alloc = Allocator(arms, solver=solver, internal_limit=internal, **kw)
    return alloc.allocate(p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
