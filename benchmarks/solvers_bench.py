"""``coopload bench solvers``: every backend and the analytic path on the family.

For each path and problem, a fresh ``Allocator`` (made outside the timing)
runs ``repeats`` consecutive ticks on the same numbers: the first tick pays
any solver setup, the rest are warm, as in a control loop holding still. Each
path is run once, untimed, before its first problem (library loading, e.g.
CasADi's HiGHS plugin). Garbage collection is off while timing. Two
passes: one times the whole ``allocate`` call (the hot path: build, solve,
checks, report), one times only the solver library's own calls inside it
(benchmarks.native) on the very same matrices. For the analytic path the
"raw" yardstick is the cached closed-form numpy evaluation
(benchmarks.closed_form). Every returned solution is checked against the
independent HiGHS reference (benchmarks.reference): the worst |alpha - alpha*| per
path and regime is its accuracy column, beside how many answers said
``accuracy`` "approximate". The floor (benchmarks.floor): one raw DAQP solve of an
independent full-variable (F, alpha) formulation per regime, timed in the same run;
each path's median hot-path time is also given as a ratio to it. daqp's ratio, the
issue's target, is measured paired (``paired_us``: hot-path and floor batches
interleaved, best of 5) on held ticks and on drifting ones (``family.drifting_ticks``),
since held ticks flatter the kernel's kept working sets.
"""

from __future__ import annotations

import contextlib
import gc
import importlib
import math
import time

import numpy as np

from coopload.core.solvers import backend_class

from . import family as fam
from . import contact_reference, floor, reference
from .closed_form import ClosedFormAnalytic
from .native import native_clock

#: (label, solver, warm_start); "analytic" is the closed-form path
PATHS = (
    ("proxsuite_warm", "proxsuite", True),
    ("proxsuite_cold", "proxsuite", False),
    ("osqp", "osqp", True),
    ("osqp_eps1e-5", "osqp", True),
    ("daqp", "daqp", True),
    ("quadprog", "quadprog", True),
    ("clarabel", "clarabel", True),
    ("piqp", "piqp", True),
    ("casadi", "casadi", True),
    ("analytic", None, True),
)
#: backend class attributes changed for a path (OSQP also at a first-order tolerance)
OVERRIDES = {"osqp_eps1e-5": ("coopload.core.solvers.osqp_backend", "OsqpBackend", "eps", 1e-5)}
SUCCESS_TOL = 1e-6  # alpha error and residuals
TIME_LIMIT_S = 0.01  # failures, and solves slower than this, are charged at it (sh. gmean)
SHIFT_US = 10.0  # shifted geometric mean shift (qpbenchmark method), in microseconds


@contextlib.contextmanager
def _override(label):
    if label not in OVERRIDES:
        yield
        return
    module, cls, attr, value = OVERRIDES[label]
    target = getattr(importlib.import_module(module), cls)
    saved = getattr(target, attr)
    setattr(target, attr, value)
    try:
        yield
    finally:
        setattr(target, attr, saved)


def shifted_gmean(times_us, shift=SHIFT_US) -> float:
    t = np.asarray(times_us, float)
    return float(np.exp(np.mean(np.log(t + shift))) - shift)


def _alpha_error(p, alpha) -> float:
    """|alpha - alpha*| (scalar); per axis, |sum(alpha) - sum(alpha*)|: the LP's
    optimal alpha vector need not be unique, its sum is."""
    ref = np.asarray(p["ref_alpha"], float)
    a = np.atleast_1d(np.asarray(alpha, float))
    return float(abs(a.sum() - ref.sum())) if p["alpha_mode"] == "per_axis" else float(abs(a[0] - ref[0]))


def judge(p, res) -> dict:
    """Success of one allocation against the reference (not the solver's flag)."""
    if p["ref_status"] == "infeasible":
        ok = res.status == "infeasible"
        return {"ok": ok, "reason": None if ok else f"status {res.status}", "alpha_error": None,
                "primal": None, "approximate": False}
    chk = (contact_reference if p.get("contact") else reference).check(p, res.wrenches, res.alpha)
    err = _alpha_error(p, res.alpha)
    if res.status != "optimal":
        reason = f"status {res.status}"
    elif err > SUCCESS_TOL:
        reason = "alpha error"
    elif chk["primal"] > SUCCESS_TOL:
        reason = "residual"
    else:
        reason = None
    return {"ok": reason is None, "reason": reason, "alpha_error": err, "primal": chk["primal"],
            "approximate": res.status == "optimal" and getattr(res, "accuracy", None) != "exact"}


def _path_allocator(p, solver, warm):
    if solver is None:
        return fam.make_allocator(p, method="analytic")
    # default settings, as a caller gets them: no time_limit_s (only osqp, clarabel and casadi
    # have a native one)
    return fam.make_allocator(p, method="qp", solver=solver, warm_start=warm)


def run_path(problems, solver, warm, repeats):
    """Hot and raw times (us, every tick) and the judgement of every tick."""
    hot, raw, per_problem, verdicts = [], [], [], []
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for p in problems:
            arrays = fam.tick_arrays(p)
            alloc = _path_allocator(p, solver, warm)
            times, results = [], []
            for _ in range(repeats):
                t = time.perf_counter()
                res = alloc.allocate(*arrays)
                times.append((time.perf_counter() - t) * 1e6)
                results.append(res)
            hot += times
            per_problem.append(times)
            verdicts.append([judge(p, r) for r in results])
            if solver is None:
                cf = ClosedFormAnalytic(p)
                for _ in range(repeats):
                    t = time.perf_counter()
                    cf(*arrays)
                    raw.append((time.perf_counter() - t) * 1e6)
            else:
                with native_clock() as clock:
                    alloc = _path_allocator(p, solver, warm)
                    for _ in range(repeats):
                        clock.reset()
                        alloc.allocate(*arrays)
                        raw.append(clock.total * 1e6)
    finally:
        if gc_was:
            gc.enable()
    return hot, raw, per_problem, verdicts


def summarise(label, solver, regime, hot, raw, per_problem, verdicts) -> dict:
    ok = [all(v["ok"] for v in vs) for vs in verdicts]
    limit_us = TIME_LIMIT_S * 1e6
    charged = [min(float(np.median(t)), limit_us) if good else limit_us for t, good in zip(per_problem, ok)]
    errs = [v["alpha_error"] for vs in verdicts for v in vs if v["alpha_error"] is not None]
    prim = [v["primal"] for vs in verdicts for v in vs if v["primal"] is not None]
    reasons: dict[str, int] = {}
    for vs, good in zip(verdicts, ok):
        if not good:
            r = next(v["reason"] for v in vs if not v["ok"])
            reasons[r] = reasons.get(r, 0) + 1
    row = {
        "solver": label, "regime": regime, "problems": len(per_problem),
        "success_rate": float(np.mean(ok)) if ok else math.nan,
        "median_us": float(np.median(hot)), "p99_us": float(np.percentile(hot, 99)),
        "raw_median_us": float(np.median(raw)), "raw_p99_us": float(np.percentile(raw, 99)),
        "shifted_gmean": shifted_gmean(charged),  # normalised in normalise()
        "shifted_gmean_us": shifted_gmean(charged),
        "max_primal_residual": float(max(prim)) if prim else None,
        "max_alpha_error": float(max(errs)) if errs else None,
        "approximate_ticks": sum(v["approximate"] for vs in verdicts for v in vs),
        "failures": reasons,
    }
    row["hot_over_raw"] = row["median_us"] / row["raw_median_us"] if row["raw_median_us"] > 0 else None
    if solver is not None:
        tol = OVERRIDES[label][3] if label in OVERRIDES else backend_class(solver).tolerance
        row["backend_tolerance"] = tol
        if tol > SUCCESS_TOL:  # a looser solver: its success at its own tolerance too
            loose = [all(v["ok"] or (v["reason"] in ("alpha error", "residual")
                                     and v["alpha_error"] <= tol and v["primal"] <= tol) for v in vs)
                     for vs in verdicts]
            row["success_rate_at_backend_tolerance"] = float(np.mean(loose))
    row["times_us"] = hot  # for the plot; dropped from the JSON
    return row


def normalise(rows):
    """shifted_gmean relative to the best path of each regime (best = 1.0)."""
    for regime in {r["regime"] for r in rows}:
        group = [r for r in rows if r["regime"] == regime]
        best = min(r["shifted_gmean_us"] for r in group)
        for r in group:
            r["shifted_gmean"] = r["shifted_gmean_us"] / best if best > 0 else math.nan


def targets(rows) -> dict:
    """The issue's ratio targets, measured in this run."""
    feasible = [r for r in rows if r["regime"] in fam.FEASIBLE_REGIMES]
    qp = sorted({r["solver"] for r in rows} - {"analytic"})
    score = {s: float(np.exp(np.mean([np.log(r["shifted_gmean"]) for r in feasible if r["solver"] == s])))
             for s in qp}
    best = min(score, key=score.get) if score else None
    out = {"best_backend": best, "best_backend_score": score.get(best)}
    if best is not None:
        br = [r for r in feasible if r["solver"] == best]
        # a regime whose ticks call no solver (stage 1 over alpha alone, kept working sets) has no raw time
        out["hot_over_raw"] = {r["regime"]: r["hot_over_raw"] for r in br if r["hot_over_raw"] is not None}
        out["hot_over_raw_worst"] = max(out["hot_over_raw"].values(), default=0.0)
        out["hot_over_raw_target"] = 2.0
        out["hot_over_raw_met"] = out["hot_over_raw_worst"] <= 2.0
    an = [r for r in rows if r["solver"] == "analytic"]
    if an:
        out["analytic_over_closed_form"] = {r["regime"]: r["hot_over_raw"] for r in an}
        out["analytic_over_closed_form_worst"] = max(r["hot_over_raw"] for r in an)
        out["analytic_target"] = 1.5
        out["analytic_met"] = out["analytic_over_closed_form_worst"] <= 1.5
    daqp = [r for r in feasible if r["solver"] == "daqp" and r.get("hot_over_floor") is not None]
    if daqp:  # the default backend against the floor (issue 19: <= 0.7 in every regime)
        out["hot_over_floor"] = {r["regime"]: r["hot_over_floor"] for r in daqp}
        out["hot_over_floor_worst"] = max(out["hot_over_floor"].values())
        out["hot_over_floor_target"] = 0.7
        out["hot_over_floor_met"] = out["hot_over_floor_worst"] <= 0.7
        drift = {r["regime"]: r["drift_over_floor"] for r in daqp if r.get("drift_over_floor") is not None}
        if drift:  # ticks held still flatter the warm answers: the drifting ones are judged too
            out["drift_over_floor"] = drift
            out["drift_over_floor_worst"] = max(drift.values())
            out["hot_over_floor_met"] = out["hot_over_floor_met"] and out["drift_over_floor_worst"] <= 0.7
    out["all_hot_over_raw"] = {s: float(np.median([r["hot_over_raw"] for r in feasible if r["solver"] == s
                                                   and r["hot_over_raw"] is not None] or [math.nan])) for s in qp}
    out["feasible_success"] = {s: float(np.mean([r["success_rate"] for r in feasible if r["solver"] == s]))
                               for s in sorted({r["solver"] for r in rows})}
    return out


#: the floor ratio, per problem: the best of PAIR_BATCHES batches of PAIR_CALLS calls, a hot-path
#: batch and a floor batch interleaved, so that other processes slow both alike
PAIR_BATCHES, PAIR_CALLS = 5, 40


def paired_us(p: dict, solver: str, drift: float, seed: int) -> tuple[float, float]:
    """(hot path, floor) per call [us] on the same ticks (benchmarks.family.drifting_ticks; drift 0:
    held still), both warm."""
    alloc = _path_allocator(p, solver, True)
    ticks = fam.drifting_ticks(p, PAIR_CALLS, drift, seed)
    if drift:
        fps = [floor.problem({**p, "desired": fo.tolist(), "disturbances": dist.tolist()})
               for fo, _, dist, _, _, _ in ticks]
    else:
        fps = [floor.problem(p)] * PAIR_CALLS
    alloc.allocate(*ticks[0])
    floor.solve(fps[0])
    hot = flo = math.inf
    for _ in range(PAIR_BATCHES):
        t = time.perf_counter()
        for arrays in ticks:
            alloc.allocate(*arrays)
        hot = min(hot, time.perf_counter() - t)
        t = time.perf_counter()
        floor.solve_ticks(fps)
        flo = min(flo, time.perf_counter() - t)
    return hot / PAIR_CALLS * 1e6, flo / PAIR_CALLS * 1e6


def paired_ratio(problems, solver: str, drift: float) -> dict:
    """The regime's hot path / floor: the median over its problems of each one's ratio (each against
    its own floor: a regime of two sizes, as share_k3 with two or three compensators, puts the median
    of either time between its two groups), and the medians of the times."""
    gc_was = gc.isenabled()
    gc.disable()
    try:
        pairs = [paired_us(p, solver, drift, seed) for seed, p in enumerate(problems)]
    finally:
        if gc_was:
            gc.enable()
    hot, flo = float(np.median([h for h, _ in pairs])), float(np.median([f for _, f in pairs]))
    return {"hot_us": hot, "floor_us": flo, "ratio": float(np.median([h / f for h, f in pairs]))}


def floor_us(problems, repeats: int) -> float | None:
    """The floor of a regime: the median over its problems of the median raw DAQP solve of the
    independent formulation (benchmarks.floor) [us]; None for the infeasible regime."""
    per = [float(np.median(floor.times_us(floor.problem(p), repeats))) for p in problems
           if p["ref_status"] == "optimal"]
    return float(np.median(per)) if per else None


def run(family: dict, repeats: int = 10, paths=PATHS, progress=None) -> list[dict]:
    groups = fam.by_regime(family)
    floors = {g: floor_us(ps, max(repeats, 5)) for g, ps in groups.items() if ps}
    rows = []
    for label, solver, warm in paths:
        with _override(label):
            # load the library once, untimed (CasADi loads its HiGHS plugin on the first solve)
            for p in family["problems"][:1]:
                fam.call(_path_allocator(p, solver, warm), p)
            for regime, problems in groups.items():
                if not problems:
                    continue
                if progress is not None:
                    progress.set_description(f"{label:<15} {regime}")
                hot, raw, per_problem, verdicts = run_path(problems, solver, warm, repeats)
                row = summarise(label, solver, regime, hot, raw, per_problem, verdicts)
                row["floor_median_us"] = floors.get(regime)
                row["hot_over_floor"] = row["median_us"] / floors[regime] if floors.get(regime) else None
                if solver == "daqp" and warm and floors.get(regime):  # the floor's target, measured paired
                    ok = [p for p in problems if p["ref_status"] == "optimal"]
                    held, drifting = paired_ratio(ok, solver, 0.0), paired_ratio(ok, solver, fam.DRIFT)
                    row["paired_hot_us"], row["paired_floor_us"] = held["hot_us"], held["floor_us"]
                    row["hot_over_floor"] = held["ratio"]
                    row["drift_median_us"], row["drift_floor_us"] = drifting["hot_us"], drifting["floor_us"]
                    row["drift_over_floor"] = drifting["ratio"]
                rows.append(row)
                if progress is not None:
                    progress.update(len(problems))
    normalise(rows)
    return rows


# -- the largest legal problem: every backend's worst call ----------------------------------------

#: the structure caps of a request: arms, joints per arm, per-axis alpha (p = 6)
LARGEST_K, LARGEST_JOINTS, LARGEST_P = 8, 12, 6
LARGEST_VARIANTS = ("tight", "infeasible")


def _skew(r):
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def largest_problem(seed: int, variant: str = "tight") -> dict:
    """Stage-1 LP and stage-2 QP of the largest legal problem, in the allocator's scaled form.

    8 arms (all compensating, arm 0 disturbed), 12 joints each, per-axis alpha, torque and
    internal limits on every arm: x = (y, alpha) with 42 + 6 variables and 2 * (8 * 12 + 8 * 6)
    = 288 rows. Unit load shares and object axes = world axes (the row structure is what a
    backend sees; the allocator's own rows differ only in these numbers). ``tight``: limits
    set between the torques at alpha = 0 and alpha = 1, so that many rows bind; ``infeasible``:
    limits below what alpha = 0 needs on many rows. Returns ``lp`` = (q, A, h, lb, ub) and
    ``qp`` = (H, q, A, h, lb, ub): y alone with alpha held at the LP's optimum (HiGHS) less
    1e-7, or at 0 for the infeasible variant.
    """
    if variant not in LARGEST_VARIANTS:
        raise ValueError(f"variant: {variant!r}; one of {LARGEST_VARIANTS}")
    rng = np.random.default_rng(seed)
    k, nj, p = LARGEST_K, LARGEST_JOINTS, LARGEST_P
    g = np.zeros((6, 6 * k))
    for i in range(k):
        r = rng.uniform(-0.5, 0.5, 3)
        g[:, 6 * i : 6 * i + 6] = np.block([[np.eye(3), np.zeros((3, 3))], [_skew(r), np.eye(3)]])
    g_w = np.linalg.pinv(g)
    proj = np.eye(6 * k) - g_w @ g
    z = np.linalg.svd(g)[2][6:].T  # orthonormal basis of G's null space (48 x 42)
    f_ext = np.zeros(6 * k)
    f_ext[:6] = np.concatenate([rng.normal(size=3) * 40.0, rng.normal(size=3) * 4.0])
    g_c = g[:, 6:]  # compensators C_0: arms 1..7
    gw_c = np.zeros((6 * k, 6))
    gw_c[6:] = np.linalg.pinv(g_c)
    w_ext = g[:, :6] @ f_ext[:6]
    b = -gw_c * w_ext  # per-axis N: column j scales axis j of w_ext
    w_des = np.array([0.0, 0.0, 60.0, 0.0, 0.0, 0.0]) + rng.normal(size=6) * 5.0
    f0 = g_w @ w_des
    y_scale = max(np.linalg.norm(w_des), np.linalg.norm(f_ext))
    m_full = np.hstack([z * y_scale, b])  # F = f0 + M x
    rows_lm, rows_v, rows_v1 = [], [], []
    for i in range(k):
        jac = rng.normal(scale=0.4, size=(6, nj))
        bias = rng.normal(scale=5.0, size=nj)
        blk = slice(6 * i, 6 * i + 6)
        rows_lm.append(jac.T @ m_full[blk])
        rows_v.append(jac.T @ f0[blk] + bias)
        rows_v1.append(jac.T @ (f0 + b.sum(1))[blk] + bias)
        pm = proj @ m_full
        rows_lm.append(pm[blk])
        rows_v.append((proj @ (f0 + f_ext))[blk])
        rows_v1.append((proj @ (f0 + b.sum(1) + f_ext))[blk])
    lm, v, v1 = np.vstack(rows_lm), np.concatenate(rows_v), np.concatenate(rows_v1)
    if variant == "tight":  # x = 0 (alpha = 0) meets every row; alpha = 1 breaks many
        bound = np.abs(v) + rng.uniform(0.05, 1.0, len(v)) * np.maximum(np.abs(v1) - np.abs(v), 0.0) \
            + 1e-3 * (np.abs(v) + 1.0)
    else:
        bound = np.abs(v) * rng.uniform(0.2, 1.5, len(v)) + 1e-3
    a_up = lm / bound[:, None]
    a = np.vstack([a_up, -a_up])
    h = np.concatenate([1 - v / bound, 1 + v / bound])
    ny = z.shape[1]
    lb = np.concatenate([np.full(ny, -np.inf), np.zeros(p)])
    ub = np.concatenate([np.full(ny, np.inf), np.ones(p)])
    q = np.concatenate([np.zeros(ny), -np.ones(p)])
    alpha = np.zeros(p)
    if variant == "tight":
        from scipy.optimize import linprog

        lp = linprog(q, A_ub=a, b_ub=h, bounds=list(zip([None] * ny + [0.0] * p, [None] * ny + [1.0] * p)),
                     method="highs")
        if lp.status == 0:
            alpha = np.maximum(lp.x[ny:] - 1e-7, 0.0)
    hess = y_scale ** 2 * (z.T @ z)
    qp = (hess, np.zeros(ny), np.ascontiguousarray(a[:, :ny]), h - a[:, ny:] @ alpha,
          np.full(ny, -np.inf), np.full(ny, np.inf))
    return {"seed": seed, "variant": variant, "lp": (q, a, h, lb, ub), "qp": qp}


def worst_case(solvers=None, seeds=range(10), repeats: int = 2, deadline_s: float | None = None) -> list[dict]:
    """Each backend's worst wall time [s] for one call on the largest legal problem (stage-1 LP
    and stage-2 QP, tight and infeasible), fresh object and warm object; ``deadline_s``: each
    call gets a deadline that far ahead, and ``overrun_s`` is the worst time past it."""
    from coopload.core.solvers import SOLVER_NAMES, make_backend

    out = []
    problems = [largest_problem(s, v) for v in LARGEST_VARIANTS for s in seeds]
    for name in solvers or SOLVER_NAMES:
        for stage in ("lp", "qp"):
            worst, overrun, statuses = 0.0, 0.0, {}
            for prob in problems:
                args = prob[stage]
                h_mat = None if stage == "lp" else args[0]
                rest = args if stage == "lp" else args[1:]
                backend = make_backend(name, rest[1].shape[1], rest[1].shape[0])
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    backend.deadline = None if deadline_s is None else t0 + deadline_s
                    res = backend.solve(h_mat, *rest)
                    dt = time.perf_counter() - t0
                    worst = max(worst, dt)
                    if deadline_s is not None:
                        overrun = max(overrun, dt - deadline_s)
                    key = f"{prob['variant']}:{res.status}"
                    statuses[key] = statuses.get(key, 0) + 1
            out.append({"solver": name, "stage": stage, "worst_s": worst, "overrun_s": overrun,
                        "statuses": statuses})
    return out


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] == ["--worst"]:  # [--deadline-ms X] [solver ...]
        argv, deadline = sys.argv[2:], None
        if argv[:1] == ["--deadline-ms"]:
            deadline, argv = float(argv[1]) / 1e3, argv[2:]
        print(f"load average: {open('/proc/loadavg').read().split()[:3]}")
        for row in worst_case(argv or None, deadline_s=deadline):
            print(f"{row['solver']:>10} {row['stage']}: worst {row['worst_s'] * 1e3:8.2f} ms, past the deadline "
                  f"{row['overrun_s'] * 1e3:8.2f} ms  {row['statuses']}")
        print(f"load average: {open('/proc/loadavg').read().split()[:3]}")
