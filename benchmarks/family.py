"""The benchmark problem family: the bundled iiwa14 pair holding a rod.

Two iiwa14 arms face each other (bases at y = -/+0.95 m, yawed +/-90 deg) and
hold a rod between their flanges. Each problem samples joint angles around a
reaching pose (seeded), puts the rod's COM midway between the flanges with its
x axis along the rod, and computes the Jacobians and gravity biases with
Pinocchio (coopload.robots.kinematics). K = 3 problems add a third iiwa14 (base at
x = 0.75 m, facing -x) whose flange is brought onto the rod by a small
position IK. Disturbances: 0-100 N in a random direction plus 0-10 N*m, on
one arm (which then does not compensate) or on both (both compensate).

Regimes (keys): ``unbound`` no limit binds (rated torques, alpha* = 1 with
margin); ``torque`` torque-bound (rated or derated limits, alpha* < 1);
``internal`` internal-stress-bound (rated torques allow alpha = 1, the internal
limit does not); ``infeasible`` (derated so that even alpha = 0 breaks a
limit); ``share_k3`` K = 3 with random load shares; ``per_axis`` per-axis
alpha, torque-bound; ``contact`` (issue 12) the two flanges hold the rod by
friction pads pressed along its axis (mu 0.6-1, 4 x 4 cm to 6 x 6 cm, at least
1 N each), rated or derated torque limits, a 0-40 N / 0-1 N*m push on one arm:
the rest grip, the pushed pad's lambda and the 34 cone rows are in the QP.
Every problem carries its reference (benchmarks.reference, SciPy HiGHS on the
full problem; benchmarks.contact_reference for ``contact``). ``save``/``load``
use plain JSON.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from coopload.core import Allocator, ArmConfig
from coopload.core.contact import ContactSpec
from coopload.robots.kinematics import ArmKinematics, pose_matrix
from coopload.core.solvers import DEFAULT_SOLVER

from . import contact_reference, reference

#: the rigid-grasp regimes (the rod held by welds); REGIMES adds the contact one
RIGID_REGIMES = ("unbound", "torque", "internal", "infeasible", "share_k3", "per_axis")
REGIMES = RIGID_REGIMES + ("contact",)
FEASIBLE_REGIMES = tuple(r for r in REGIMES if r != "infeasible")
Q_NOMINAL = np.array([0.0, 0.7, 0.0, -1.2, 0.0, 0.8, 0.0])
Q_SPREAD = 0.35
GRAVITY = 9.81
CONTACT_FORCE_SCALE = 10.0  # [N]: the order of the pads' forces (Allocator contact_force_scale)


def _yaw(deg):
    a = math.radians(deg) / 2
    return [math.cos(a), 0.0, 0.0, math.sin(a)]


_KIN: dict = {}


def arms():
    """The three iiwa14 models (the pair and the K = 3 helper), built once."""
    if not _KIN:
        _KIN["a"] = ArmKinematics("iiwa14", base=pose_matrix([0, -0.95, 0], _yaw(90)))
        _KIN["b"] = ArmKinematics("iiwa14", base=pose_matrix([0, 0.95, 0], _yaw(-90)))
        _KIN["c"] = ArmKinematics("iiwa14", base=pose_matrix([0.75, 0, 0], _yaw(180)))
    return _KIN["a"], _KIN["b"], _KIN["c"]


def _sample_q(rng, kin):
    lo, hi = kin.model.lowerPositionLimit, kin.model.upperPositionLimit
    return np.clip(Q_NOMINAL + rng.uniform(-Q_SPREAD, Q_SPREAD, 7), lo + 0.05, hi - 0.05)


def _ik_position(kin, target, q0, iters=60):
    """Damped least-squares IK on the flange position; None when it fails."""
    q = q0.copy()
    lo, hi = kin.model.lowerPositionLimit, kin.model.upperPositionLimit
    for _ in range(iters):
        st = kin.state(q)
        err = target - st.position
        if np.linalg.norm(err) < 1e-9:
            return q
        j = st.jacobian[:3]
        q = np.clip(q + j.T @ np.linalg.solve(j @ j.T + 1e-6 * np.eye(3), err), lo, hi)
    return q if np.linalg.norm(target - kin.state(q).position) < 1e-7 else None


def _rod_frame(p1, p2):
    x = (p2 - p1) / np.linalg.norm(p2 - p1)
    up = np.array([0.0, 0.0, 1.0])
    y = np.cross(up, x)
    y = y / np.linalg.norm(y) if np.linalg.norm(y) > 1e-6 else np.array([0.0, 1.0, 0.0])
    return np.column_stack([x, y, np.cross(x, y)])


def _random_wrench(rng, fmax, tmax):
    def vec(mag):
        u = rng.normal(size=3)
        return u / np.linalg.norm(u) * mag
    return np.concatenate([vec(rng.uniform(0, fmax)), vec(rng.uniform(0, tmax))])


def _base_problem(rng, k=2):
    """Kinematics and wrenches of one random configuration (no limits yet)."""
    ka, kb, kc = arms()
    while True:
        qa, qb = _sample_q(rng, ka), _sample_q(rng, kb)
        sa, sb = ka.state(qa), kb.state(qb)
        length = np.linalg.norm(sb.position - sa.position)
        if 0.3 < length < 1.2:
            break
    states, qs = [sa, sb], [qa, qb]
    if k == 3:
        target = sa.position + rng.uniform(0.3, 0.7) * (sb.position - sa.position)
        for _ in range(20):
            qc = _ik_position(kc, target, _sample_q(rng, kc))
            if qc is not None:
                break
        if qc is None:
            return None
        states.append(kc.state(qc))
        qs.append(qc)
    com = 0.5 * (sa.position + sb.position)
    mass = rng.uniform(1.0, 5.0)
    desired = np.concatenate([[0.0, 0.0, mass * GRAVITY], np.zeros(3)]) + \
        np.concatenate([rng.normal(0, 3.0, 3), rng.normal(0, 0.5, 3)])
    return {
        "k": k, "q": [q.tolist() for q in qs],
        "grasps": [(s.position - com).tolist() for s in states],
        "jacobians": [s.jacobian.tolist() for s in states],
        "biases": [s.bias.tolist() for s in states],
        "rotation": _rod_frame(sa.position, sb.position).tolist(),
        "desired": desired.tolist(), "rod_mass": mass,
        "rated": [ka.torque_limit.tolist()] * k,
    }


def _disturb(rng, prob, both: bool):
    k = prob["k"]
    dist = np.zeros((k, 6))
    hit = [0, 1] if both else [int(rng.integers(0, 2))]
    for d in hit:
        dist[d] = _random_wrench(rng, 100.0, 10.0)
    prob["disturbances"] = dist.tolist()
    prob["disturbed"] = hit
    prob["compensates"] = [True] * k if both else [i not in hit for i in range(k)]


def _contact_spec(c):
    if c is None:
        return None
    return ContactSpec(c["normal"], c["tangent"], c["mu"], tuple(c["half_size"]), c.get("min_normal_force", 0.0))


def make_allocator(p: dict, method="qp", solver=DEFAULT_SOLVER, warm_start=True) -> Allocator:
    pads = p.get("contact") or [None] * p["k"]
    arms_cfg = [ArmConfig(name=f"arm{i + 1}", compensates=bool(p["compensates"][i]), n_joints=7,
                          torque_limit=tuple(p["torque_limit"][i]),
                          mass_share=p["mass_share"][i], inertia_share=p["inertia_share"][i],
                          contact=_contact_spec(pads[i]))
                for i in range(p["k"])]
    il = p.get("internal_limit")
    return Allocator(arms_cfg, method=method, solver=solver, alpha_mode=p["alpha_mode"],
                     internal_limit=None if il is None else (tuple(il[0]), tuple(il[1])),
                     warm_start=warm_start, contact_force_scale=CONTACT_FORCE_SCALE)


def call(alloc: Allocator, p: dict, arrays=None, alpha=None):
    """One allocate call with the problem's per-tick numbers (arrays from ``tick_arrays``)."""
    a = arrays if arrays is not None else tick_arrays(p)
    return alloc.allocate(a[0], a[1], a[2], a[3], a[4], a[5], alpha=alpha)


def tick_arrays(p: dict):
    return (np.array(p["desired"]), np.array(p["grasps"]), np.array(p["disturbances"]),
            [np.array(j) for j in p["jacobians"]], [np.array(b) for b in p["biases"]],
            np.array(p["rotation"]))


#: a drifting loop's step per tick: relative to the desired wrench and to the disturbances' size
DRIFT = 1e-3


def drifting_ticks(p: dict, repeats: int, drift: float = DRIFT, seed: int = 0) -> list[tuple]:
    """``repeats`` ticks' arrays (as ``tick_arrays``): the problem's, then each tick's desired wrench
    and disturbances moved by ``drift`` (relative, random) from the last, as a 1 kHz loop's move;
    drift 0: held still. Ticks held still flatter any warm start."""
    rng = np.random.default_rng(seed)
    fo, grasps, dist, jac, bias, rot = tick_arrays(p)
    scale = max(1.0, float(np.abs(dist).max()))
    ticks = []
    for _ in range(repeats):
        ticks.append((fo, grasps, dist, jac, bias, rot))
        if drift:
            fo = fo * (1 + drift * rng.normal(size=6))
            dist = dist + drift * scale * rng.normal(size=dist.shape)
    return ticks


def _analytic(p, alpha):
    return call(make_allocator(p, method="analytic"), p, alpha=alpha)


def _torque_ratio(res, rated):
    return max(float(np.max(np.abs(t) / np.asarray(r))) for t, r in zip(res.torques, rated))


def _derate(rng, p, lo_frac=0.2, hi_frac=0.9):
    """Torque limits d * rated with d between the alpha = 0 and alpha = 1 demands."""
    l0 = _torque_ratio(_analytic(p, 0.0), p["rated"])
    l1 = _torque_ratio(_analytic(p, 1.0), p["rated"])
    if l1 <= l0 * 1.02:
        return None
    if l1 > 1.0 and rng.uniform() < 0.4:
        d = 1.0  # rated limits already bind
    else:
        d = min(1.0, l0 + rng.uniform(lo_frac, hi_frac) * (l1 - l0))
    return d, l0, l1


def _with_reference(p):
    status, alpha, _ = reference.solve_reference(p)
    p["ref_status"] = status
    p["ref_alpha"] = None if alpha is None else [float(a) for a in alpha]
    return p


def _make(rng, regime):
    k = 3 if regime == "share_k3" else 2
    p = _base_problem(rng, k)
    if p is None:
        return None
    p["regime"] = regime
    p["alpha_mode"] = "per_axis" if regime == "per_axis" else "scalar"
    p["mass_share"] = [1.0] * k
    p["inertia_share"] = [1.0] * k
    p["internal_limit"] = None
    p["torque_limit"] = [list(r) for r in p["rated"]]
    both = rng.uniform() < 0.3
    _disturb(rng, p, both)
    if regime == "unbound":
        _with_reference(p)
        ok = p["ref_status"] == "optimal" and p["ref_alpha"][0] >= 1 - 1e-9 and \
            _torque_ratio(_analytic(p, 1.0), p["rated"]) < 0.98
        return p if ok else None
    if regime in ("torque", "per_axis", "infeasible", "share_k3"):
        if regime == "share_k3":
            p["mass_share"] = rng.uniform(0.5, 2.0, k).round(3).tolist()
            p["inertia_share"] = rng.uniform(0.5, 2.0, k).round(3).tolist()
        der = _derate(rng, p)
        if der is None:
            return None
        d, l0, _ = der
        if regime == "infeasible":
            d = l0 * rng.uniform(0.6, 0.97)
        elif regime == "share_k3":  # tight limits (the third arm can redistribute), or rated
            d = 1.0 if rng.uniform() < 0.3 else l0 * rng.uniform(0.6, 1.05)
        p["derate"] = float(d)
        p["torque_limit"] = [(np.asarray(r) * d).tolist() for r in p["rated"]]
        _with_reference(p)
        if regime == "infeasible":
            return p if p["ref_status"] == "infeasible" else None
        if p["ref_status"] != "optimal":
            return None
        total = sum(p["ref_alpha"])
        if regime == "share_k3":
            return p
        return p if total < len(p["ref_alpha"]) - 1e-6 else None
    if regime == "contact":
        return _make_contact(rng, p)
    if regime == "internal":
        _with_reference(p)  # torque limits only: must allow alpha = 1
        if p["ref_status"] != "optimal" or p["ref_alpha"][0] < 1 - 1e-9:
            return None
        i0, i1 = _analytic(p, 0.0).internal, _analytic(p, 1.0).internal
        f0, f1 = np.max(np.abs(i0[:, :3])), np.max(np.abs(i1[:, :3]))
        if f1 <= 1.02 * f0:
            return None
        flim = f0 + rng.uniform(0.2, 0.9) * (f1 - f0)
        t1 = np.max(np.abs(i1[:, 3:]))
        tlim = math.inf if rng.uniform() < 0.5 else max(np.max(np.abs(i0[:, 3:])), 0.5 * t1) * 1.5
        p["internal_limit"] = [[float(flim)] * 3, [float(tlim)] * 3]
        _with_reference(p)
        ok = p["ref_status"] == "optimal" and p["ref_alpha"][0] < 1 - 1e-6
        return p if ok else None
    raise ValueError(f"unknown regime {regime!r}")


def _make_contact(rng, p):
    """Pads on the rod's end faces (rod axis = object x): arm1's normal +x, arm2's -x."""
    mu, half = float(rng.uniform(0.6, 1.0)), float(rng.uniform(0.02, 0.03))
    p["contact"] = [{"normal": [s, 0.0, 0.0], "tangent": [0.0, 0.0, 1.0], "mu": mu, "half_size": [half, half],
                     "min_normal_force": 1.0} for s in (1.0, -1.0)]
    hit = int(rng.integers(0, 2))
    dist = np.zeros((2, 6))
    u = rng.normal(size=3)
    v = rng.normal(size=3)
    dist[hit] = np.concatenate([u / np.linalg.norm(u) * rng.uniform(0, 40), v / np.linalg.norm(v) * rng.uniform(0, 1)])
    p["disturbances"], p["disturbed"] = dist.tolist(), [hit]
    p["compensates"] = [i != hit for i in range(2)]
    if rng.uniform() < 0.6:  # derated: the torques bind
        der = _derate(rng, p)
        if der is None:
            return None
        p["derate"] = float(der[0])
        p["torque_limit"] = [(np.asarray(r) * der[0]).tolist() for r in p["rated"]]
    status, alpha, grip = contact_reference.solve_reference(p)
    if status != "optimal":
        return None
    p["ref_status"], p["ref_alpha"], p["ref_grip"] = status, [float(alpha[0])], grip.tolist()
    return p


def generate(per_regime: int = 50, seed: int = 0, regimes=REGIMES, progress=None) -> dict:
    """The family: {"seed", "per_regime", "problems": [...]}, reproducible from the seed."""
    problems = []
    for r_index, regime in enumerate(regimes):
        rng = np.random.default_rng([seed, r_index])
        got, tries = 0, 0
        while got < per_regime:
            tries += 1
            if tries > 200 * per_regime:
                raise RuntimeError(f"could not generate the {regime} regime")
            p = _make(rng, regime)
            if p is None:
                continue
            p["id"] = f"{regime}-{got}"
            problems.append(p)
            got += 1
            if progress is not None:
                progress.update(1)
    return {"seed": seed, "per_regime": per_regime, "regimes": list(regimes), "problems": problems}


def _jsonable(v):
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    return v


def _unjson(v):
    if v == "inf":
        return math.inf
    if v == "-inf":
        return -math.inf
    if isinstance(v, list):
        return [_unjson(x) for x in v]
    if isinstance(v, dict):
        return {k: _unjson(x) for k, x in v.items()}
    return v


def save(family: dict, path) -> Path:
    """Write the family as JSON (infinite limits as the string "inf")."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(family)))
    return path


def load(path) -> dict:
    return _unjson(json.loads(Path(path).read_text()))


def by_regime(family: dict) -> dict[str, list[dict]]:
    out = {r: [] for r in family.get("regimes", REGIMES)}
    for p in family["problems"]:
        out.setdefault(p["regime"], []).append(p)
    return out


# -- degenerate vertices (issue 19): several limit rows active at the optimum -------------------

#: shapes of the degenerate family: pads with tight torque limits (as found), and contact, rigid
#: (K = 2, both arms compensating) and K = 3 problems with extra torque rows tightened onto the
#: optimal vertex
DEGENERATE_SHAPES = ("pads_tight", "pads_tightened", "rigid_tightened", "k3_tightened")
ACTIVE_REL = 1e-9  # a torque row within this fraction of its limit at the reference is active


def _tau_ratios(p: dict, f) -> np.ndarray:
    """|tau_j| / limit_j of every joint at the stacked wrenches f (K x 7)."""
    f = np.asarray(f, float).reshape(p["k"], 6)
    return np.array([np.abs(np.asarray(j).T @ f[i] + np.asarray(b)) / np.asarray(t)
                     for i, (j, b, t) in enumerate(zip(p["jacobians"], p["biases"], p["torque_limit"]))])


def _reference_vertex(p: dict):
    if p.get("contact"):
        status, alpha, grip, f = contact_reference.solve_reference(p, wrenches=True)
        return status, alpha, f, grip
    status, alpha, f = reference.solve_reference(p)
    return status, alpha, f, None


def _tighten(rng, p: dict, f) -> None:
    """Set 2-4 inactive joints' limits to their |tau| at the vertex f: the optimum stays, with
    more rows active at it (a degenerate vertex by construction)."""
    ratio = _tau_ratios(p, f)
    free = [(i, j) for i in range(p["k"]) for j in range(7) if 0.05 < ratio[i, j] < 1 - 1e-6]
    if len(free) < 2:
        return
    pick = rng.choice(len(free), size=min(len(free), int(rng.integers(2, 5))), replace=False)
    limits = [list(t) for t in p["torque_limit"]]
    for n in pick.tolist():
        i, j = free[n]
        limits[i][j] = float(limits[i][j] * ratio[i, j])
    p["torque_limit"] = limits


def _make_degenerate(rng, shape: str):
    k = 3 if shape == "k3_tightened" else 2
    p = _base_problem(rng, k)
    if p is None:
        return None
    p.update(regime=shape, alpha_mode="scalar", mass_share=[1.0] * k, inertia_share=[1.0] * k,
             internal_limit=None, torque_limit=[list(r) for r in p["rated"]])
    if shape.startswith("pads"):
        p = _make_contact(rng, p)
        if p is None:
            return None
        der = _derate(rng, p, 0.0, 0.15) if shape == "pads_tight" else None
        if der is not None:  # tight: just above what alpha = 0 needs
            p["derate"] = float(der[0])
            p["torque_limit"] = [(np.asarray(r) * der[0]).tolist() for r in p["rated"]]
    else:
        _disturb(rng, p, both=shape == "rigid_tightened")
        der = _derate(rng, p)
        if der is None:
            return None
        d = der[1] * rng.uniform(0.6, 1.0)  # tight (as share_k3): the internal freedom can redistribute
        p["torque_limit"] = [(np.asarray(r) * d).tolist() for r in p["rated"]]
    status, alpha, f, _ = _reference_vertex(p)
    if status != "optimal" or alpha[0] >= 1 - 1e-6 or alpha[0] <= 1e-6:
        return None
    if shape.endswith("tightened"):
        _tighten(rng, p, f)
        status, alpha, f, _ = _reference_vertex(p)
        if status != "optimal":
            return None
    active = int(np.sum(_tau_ratios(p, f) >= 1 - ACTIVE_REL))
    if active < 2:  # not degenerate enough to test anything
        return None
    if p.get("contact"):
        _, alpha, grip = contact_reference.solve_reference(p)
        p["ref_grip"] = grip.tolist()
    p["ref_status"], p["ref_alpha"], p["active_torque_rows"] = "optimal", [float(alpha[0])], active
    return p


def degenerate(per_shape: int = 5, seed: int = 0, shapes=DEGENERATE_SHAPES) -> dict:
    """The degenerate-vertex family, reproducible from the seed (as ``generate``)."""
    problems = []
    for s_index, shape in enumerate(shapes):
        rng = np.random.default_rng([seed, 100 + s_index])
        got, tries = 0, 0
        while got < per_shape:
            tries += 1
            if tries > 300 * per_shape:
                raise RuntimeError(f"could not generate the {shape} shape")
            p = _make_degenerate(rng, shape)
            if p is not None:
                p["id"] = f"{shape}-{got}"
                problems.append(p)
                got += 1
    return {"seed": seed, "per_regime": per_shape, "regimes": list(shapes), "problems": problems}
