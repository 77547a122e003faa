"""The floor of ``coopload bench solvers``: one raw DAQP solve of an independent formulation.

The stage-1 LP (max sum(alpha)) written in the full variables v = (F, alpha, lambda), from
first principles (benchmarks.reference's quantities; nothing from coopload/core/), and handed to
``daqp.solve`` directly, matrices built beforehand, so that only the solver's call is timed:

    G F + D alpha = F_o^d                        (6 equality rows)
    F_i = F_a(0)_i (+ lambda [R n_i; 0])         arms outside C (a pressing pad: lambda >= 0)
    -tau_max <= J_i^T F_i + b_i <= tau_max       (one two-sided row per finite limit)
    -limit <= R6^T [(I - G^W G)(F + F^ext)]_i <= limit
    each pad's 17 cone rows on blockdiag(Rc^T, Rc^T)(F_i + F_i^ext) (Caron et al. 2015)
    0 <= alpha <= 1

F_a(0) = G^W F_o^d + F_grip, the rest grip from the contact reference. The allocator's hot
path is measured against this call: both answer the same question, the floor without the
reduced variables, the checks or the report.
"""

from __future__ import annotations

import time

import daqp
import numpy as np

from . import contact_reference, reference

BIG = 1e20
EQUALITY = 5  # DAQP's sense: active and immutable (an equality row)
EPS_PROX = 1e-3  # DAQP's proximal weight for an LP, as coopload.core.solvers.daqp_backend uses


def _cone(c: dict, rot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(C (17, 6), lower, upper): the pad's cone on its contact wrench, in contact axes."""
    mu, (x, y), fmin = float(c["mu"]), c["half_size"], float(c.get("min_normal_force", 0.0))
    fx, fy, fz, tx, ty, tz = np.eye(6)
    rows = [fz, fx - mu * fz, -fx - mu * fz, fy - mu * fz, -fy - mu * fz,
            tx - y * fz, -tx - y * fz, ty - x * fz, -ty - x * fz]
    for s1 in (1.0, -1.0):
        for s2 in (1.0, -1.0):
            rows.append(s1 * (y * fx - mu * tx) + s2 * (x * fy - mu * ty) - mu * (x + y) * fz - tz)
            rows.append(tz + s1 * (y * fx + mu * tx) + s2 * (x * fy + mu * ty) - mu * (x + y) * fz)
    lower = np.full(17, -BIG)
    upper = np.zeros(17)
    lower[0], upper[0] = fmin, BIG
    rc = contact_reference._frame(c, rot)
    t_map = np.block([[rc.T, np.zeros((3, 3))], [np.zeros((3, 3)), rc.T]])
    return np.array(rows) @ t_map, lower, upper


def problem(p: dict) -> dict:
    """DAQP's arrays (H, f, A, upper, lower, sense) of problem p's stage-1 LP, and the layout."""
    s = reference.Setup(p)
    k, n6 = s.k, 6 * s.k
    pads = p.get("contact") or [None] * k
    grip = np.asarray(p["ref_grip"], float) if p.get("contact") else np.zeros(n6)
    f_a0 = s.f_nominal + grip
    rot = np.asarray(p["rotation"], float)
    press = [i for i in range(k) if not s.comp[i] and pads[i] is not None and s.comp.any()]
    n = n6 + s.p + len(press)
    rows, lo, up, sense = [], [], [], []

    def add(a, lower, upper, equality=False):
        rows.append(a)
        lo.append(lower)
        up.append(upper)
        sense.append(np.full(len(lower), EQUALITY if equality else 0, np.int32))

    add(np.hstack([s.G, s.D, np.zeros((6, len(press)))]), s.fo, s.fo, True)
    for i in np.flatnonzero(~s.comp):
        e = np.zeros((6, n))
        e[:, 6 * i : 6 * i + 6] = np.eye(6)
        if i in press:
            e[:3, n6 + s.p + press.index(i)] = -(rot @ np.asarray(pads[i]["normal"], float))
        add(e, f_a0[6 * i : 6 * i + 6], f_a0[6 * i : 6 * i + 6], True)
    L, c, bnd = s.limit_rows()
    add(np.hstack([L, np.zeros((len(L), n - n6))]), -bnd - c, bnd - c)
    for i, pad in enumerate(pads):
        if pad is None:
            continue
        cone, lower, upper = _cone(pad, rot)
        a = np.zeros((17, n))
        a[:, 6 * i : 6 * i + 6] = cone
        off = cone @ s.fext[6 * i : 6 * i + 6]
        add(a, np.where(lower > -BIG, lower - off, -BIG), np.where(upper < BIG, upper - off, BIG))
    A = np.ascontiguousarray(np.vstack(rows))
    bounds_lo = np.concatenate([np.full(n6, -BIG), np.zeros(s.p), np.zeros(len(press))])
    bounds_up = np.concatenate([np.full(n6, BIG), np.ones(s.p), np.full(len(press), BIG)])
    f = np.concatenate([np.zeros(n6), -np.ones(s.p), np.zeros(len(press))])
    return {"H": np.zeros((n, n)), "f": f, "A": A,
            "upper": np.concatenate([bounds_up, np.concatenate(up)]),
            "lower": np.concatenate([bounds_lo, np.concatenate(lo)]),
            "sense": np.concatenate([np.zeros(n, np.int32)] + sense), "alpha": slice(n6, n6 + s.p)}


def solve(fp: dict):
    """One raw DAQP solve: (alpha (p,) or None, exit flag)."""
    x, _, flag, _ = daqp.solve(fp["H"], fp["f"], fp["A"], fp["upper"], fp["lower"], fp["sense"],
                               eps_prox=EPS_PROX)
    return (np.asarray(x)[fp["alpha"]] if flag in (1, 2) else None), flag


def times_us(fp: dict, repeats: int) -> list[float]:
    """The wall time of ``repeats`` consecutive raw solves [us]. DAQP leaves its working set in
    the sense array, which is kept from one solve to the next: warm, as the allocator's DAQP
    backend runs."""
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        daqp.solve(fp["H"], fp["f"], fp["A"], fp["upper"], fp["lower"], fp["sense"], eps_prox=EPS_PROX)
        out.append((time.perf_counter() - t) * 1e6)
    return out



def solve_ticks(fps: list[dict]) -> None:
    """One raw solve per tick's problem, in order, DAQP's working set carried from each to the next
    (as the allocator's DAQP backend carries it between ticks)."""
    before = None
    for fp in fps:
        if before is not None and before is not fp:
            fp["sense"][:] = before["sense"]
        daqp.solve(fp["H"], fp["f"], fp["A"], fp["upper"], fp["lower"], fp["sense"], eps_prox=EPS_PROX)
        before = fp
