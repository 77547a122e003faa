"""Metrics of a run: pose error over the push window, alpha, torque and internal-wrench ratios.

Errors are the COM position error [m] and the rotation-vector error log(R R_d^T)
[rad] in world axes; for the small angles here its x, y, z components are the
roll, pitch and yaw errors.
"""

from __future__ import annotations

import numpy as np

from coopload.sim.scenario import Scenario
from coopload.sim.simulation import RunResult

AXES = ("x", "y", "z", "roll", "pitch", "yaw")


def arm_labels(k: int) -> tuple[str, ...]:
    """The arms' names in metrics.json: arm1 ... armK."""
    return tuple(f"arm{i + 1}" for i in range(k))


def _axes(v) -> dict:
    return {a: float(x) for a, x in zip(AXES, v)}


def run_metrics(sc: Scenario, r: RunResult, torque_limits) -> dict:
    t = r.t
    w0, w1 = sc.window
    win = (t >= w0) & (t < w1)  # the push acts for t < push_end
    e = r.error[win]
    lims = [np.asarray(x, float) for x in torque_limits]
    lim = np.concatenate(lims)
    arms = arm_labels(len(lims))
    offs = np.cumsum([0] + [len(x) for x in lims])
    per_arm = [slice(a, b) for a, b in zip(offs[:-1], offs[1:])]
    ratio = np.abs(r.torque) / lim
    applied_ratio = np.abs(r.applied) / lim
    k_push = min(int(round(sc.push_start / (t[1] - t[0]))), len(t) - 1)
    a = r.alpha[win]
    out = {
        "method": r.spec.method,
        "alpha_setting": r.spec.alpha if r.spec.method == "analytic" else "optimal (QP)",
        "max_abs_error": _axes(np.max(np.abs(e), axis=0)),
        "rms_error": _axes(np.sqrt(np.mean(e**2, axis=0))),
        "error_at_push": _axes(r.error[k_push]),
        # NaN alpha (infeasible ticks) is left out of the statistics and counted
        "alpha": {"min": float(np.nanmin(a)), "mean": float(np.nanmean(a)), "max": float(np.nanmax(a)),
                  "infeasible_ticks": int(np.isnan(a).sum())},
        "max_torque_ratio": {a: float(ratio[:, s].max()) for a, s in zip(arms, per_arm)},
        "max_applied_torque_ratio": {a: float(applied_ratio[:, s].max()) for a, s in zip(arms, per_arm)},
        # largest commanded excess over a limit [N*m] (0: within; ~1e-15: at the bound, roundoff)
        "max_torque_excess_Nm": float(max(np.max(np.abs(r.torque) - lim), 0.0)),
        "saturated_ticks": int(np.sum(np.any(ratio > 1.0 + 1e-9, axis=1))),
        "max_internal": {
            arm: {"force": np.max(np.abs(r.internal[:, i, :3]), axis=0).tolist(),
                  "torque": np.max(np.abs(r.internal[:, i, 3:]), axis=0).tolist(),
                  "frame": "object axes"}
            for i, arm in enumerate(arms)},
        "max_internal_measured": {
            arm: {"force": np.max(np.abs(r.internal_measured[:, i, :3]), axis=0).tolist(),
                  "torque": np.max(np.abs(r.internal_measured[:, i, 3:]), axis=0).tolist(),
                  "frame": "object axes"}
            for i, arm in enumerate(arms)},
        "internal_steady_state": internal_agreement(sc, r),
        "allocation_not_optimal_ticks": int(r.status.sum()),
        "wall_time_s": r.wall_time_s,
        "sim_time_s": float(len(t) * (t[1] - t[0])),
        "real_time_factor": float(len(t) * (t[1] - t[0]) / r.wall_time_s),
    }
    # settling: the last 10 s of the window against the whole window
    tail = (t >= w1 - 10.0) & (t < w1)
    et = r.error[tail]
    out["window_tail_10s"] = {"max_abs_error": _axes(np.max(np.abs(et), axis=0)),
                              "peak_to_peak": _axes(np.ptp(et, axis=0))}
    if r.tau_ext_true is not None:
        out["observer"] = observer_metrics(sc, r, win, k_push)
    return out


def observer_metrics(sc: Scenario, r: RunResult, win: np.ndarray, k_push: int) -> dict:
    """The session's tau_coll against the true J_c^T f over the window ``win`` (an observed run), and
    the time its error takes to fall below 5% after the push starts (tick ``k_push``)."""
    t = r.t
    w0, w1 = sc.window
    d = r.tau_ext_est[win] - r.tau_ext_true[win]
    true = r.tau_ext_true[win]
    out = {
        "max_abs_error_Nm": float(np.max(np.abs(d))),
        "rms_error_Nm": float(np.sqrt(np.mean(d**2))),
        "max_abs_true_Nm": float(np.max(np.abs(true))),
        "relative_max_error": float(np.max(np.linalg.norm(d, axis=1)) / np.max(np.linalg.norm(true, axis=1))),
        "per_joint_max_abs_error_Nm": np.max(np.abs(d), axis=0).tolist(),
        "steady_true_tau_ext_Nm": true[-1].tolist(),
        "steady_estimate_Nm": r.tau_ext_est[win][-1].tolist(),
        "window_s": [w0, w1],
    }
    # first-order convergence: time for the error to fall below 5% after the push starts
    k0 = k_push
    k1 = min(k0 + 1000, int(round(sc.push_end / (t[1] - t[0]))), len(t))
    dd = np.linalg.norm(r.tau_ext_est[k0:k1] - r.tau_ext_true[k0:k1], axis=1)
    ref = np.linalg.norm(r.tau_ext_true[k0:k1], axis=1).max()
    below = np.flatnonzero(dd > 0.05 * ref)
    out["time_to_5pct_s"] = float((below[-1] + 1) * (t[1] - t[0])) if len(below) else 0.0
    return out


STEADY_S = 1.0  # steady state: the last second of the push


def internal_agreement(sc: Scenario, r: RunResult) -> dict:
    """Measured (MuJoCo's weld forces) against predicted (the allocator) internal wrench in steady state.

    Means over the last STEADY_S of the push, per arm, object axes. The relative
    difference of a block is |measured - predicted| / |predicted| (Euclidean
    norm of the 3-vector force or torque); ``max_relative_difference`` is the
    largest over the arms' force and torque blocks whose prediction is above
    1e-6 of the largest prediction (a block predicted ~0 has no relative scale).
    """
    t = r.t
    t1 = min(sc.push_end, t[-1] + (t[1] - t[0]))
    sel = (t >= t1 - STEADY_S) & (t < t1)
    meas = r.internal_measured[sel].mean(axis=0)
    pred = r.internal[sel].mean(axis=0)
    out = {"window_s": [float(t1 - STEADY_S), float(t1)], "frame": "object axes", "arms": {}}
    scale = max(float(np.max(np.abs(pred))), 1e-300)
    worst = 0.0
    for i, arm in enumerate(arm_labels(pred.shape[0])):
        entry = {"measured": {"force": meas[i, :3].tolist(), "torque": meas[i, 3:].tolist()},
                 "predicted": {"force": pred[i, :3].tolist(), "torque": pred[i, 3:].tolist()}}
        for part, s in (("force", slice(0, 3)), ("torque", slice(3, 6))):
            ref = float(np.linalg.norm(pred[i, s]))
            diff = float(np.linalg.norm(meas[i, s] - pred[i, s]))
            rel = diff / ref if ref > 1e-6 * scale else None
            entry[f"{part}_abs_difference"] = diff
            entry[f"{part}_relative_difference"] = rel
            if rel is not None:
                worst = max(worst, rel)
        out["arms"][arm] = entry
    out["max_relative_difference"] = worst
    return out


def peak_position_error(sc: Scenario, r: RunResult) -> float:
    """The largest |p - p_d| [m] (the COM position error's norm) over the scenario's window."""
    w0, w1 = sc.window
    win = (r.t >= w0) & (r.t < w1)
    return float(np.max(np.linalg.norm(r.error[win, :3], axis=1)))


def reduction(none: dict, comp: dict, axis: str) -> float:
    """How many times the window's max |error| on ``axis`` is reduced."""
    c = comp["max_abs_error"][axis]
    return float(none["max_abs_error"][axis] / c) if c > 0 else float("inf")
