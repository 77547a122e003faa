"""Run a scenario end to end: every run, metrics.json, results.csv, plots, frames."""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import replace

import numpy as np

from . import plots
from .metrics import run_metrics, reduction
from .scenarios import Scenario, Simulation, get

CSV_STEP = 10  # results.csv at 100 Hz


class ScenarioError(ValueError):
    """Bad scenario, run or duration (the CLI turns it into exit status 2)."""


def configure(name: str, runs=None, duration=None) -> Scenario:
    try:
        sc = get(name)
    except KeyError:
        from .scenarios import SCENARIOS
        raise ScenarioError(f"unknown scenario {name!r}; available: {', '.join(SCENARIOS)}") from None
    if runs:
        known = {r.name: r for r in sc.runs}
        bad = [r for r in runs if r not in known]
        if bad:
            raise ScenarioError(f"unknown run {bad[0]!r} for scenario {name!r}; available: {', '.join(known)}")
        sc = replace(sc, runs=[known[r] for r in runs])
    if duration is not None:
        if not np.isfinite(duration) or duration <= sc.push_start + 1.0:
            raise ScenarioError(f"--duration must be a number above {sc.push_start + 1.0:g} s "
                                f"(push starts at {sc.push_start:g} s; the window at {sc.push_start + 1:g} s)")
        sc = replace(sc, duration=float(duration), push_end=min(sc.push_end, float(duration)))
    return sc


def _frame_times(sc: Scenario) -> dict:
    before = max(sc.push_start - 2.0, 0.0)
    during = min(sc.push_start + 0.5 * (sc.push_end - sc.push_start), sc.duration - 0.01)
    return {"before": round(before, 3), "during": round(during, 3)}


def run(name: str, out: str, runs=None, duration=None, solver: str = "daqp", frames: bool = True,
        progress: bool = True) -> dict:
    """Run scenario ``name`` into directory ``out``; returns the metrics dict (also written)."""
    sc = configure(name, runs, duration)
    os.makedirs(out, exist_ok=True)
    results, sims = [], []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=sc.duration * len(sc.runs), unit="sim s", desc=f"{sc.name}",
                   bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}]")
    for spec in sc.runs:
        sim = Simulation(sc, spec, solver=solver)
        grab = None
        if frames:
            from .render import FrameGrabber
            force = np.array(sc.push_force)

            def push(d, sim=sim, force=force):
                t = d.time
                return (sim.push_point(d), force) if sc.push_start <= t < sc.push_end else None
            grab = FrameGrabber(sim.scene.model, os.path.join(out, "frames"), spec.name, _frame_times(sc),
                                push=push)
        if bar is not None:
            bar.set_postfix_str(spec.name)
        r = sim.execute(progress=bar, render=grab)
        if grab is not None:
            if grab.error:
                import warnings
                warnings.warn(f"no frames: offscreen rendering failed ({grab.error}); "
                              "set MUJOCO_GL=egl or osmesa", stacklevel=2)
                frames = False
            grab.close()
            r.frames = {os.path.basename(p): p for p in grab.saved}
        results.append(r)
        sims.append(sim)
    if bar is not None:
        bar.close()
    limits = sc.torque_limits
    metrics = {"scenario": sc.params(sims[0].scene.cfg) | {"solver": solver,
                                                           "runs": [r.name for r in sc.runs]},
               "runs": {r.spec.name: run_metrics(sc, r, limits) for r in results}}
    m = metrics["runs"]
    if "none" in m:
        metrics["reduction_vs_none"] = {
            k: {ax: reduction(m["none"], v, ax) for ax in ("z", "pitch")} for k, v in m.items() if k != "none"}
    metrics["generated"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    with open(os.path.join(out, "metrics.json"), "w") as fh:
        json.dump(metrics, fh, indent=2)
    _csv(os.path.join(out, "results.csv"), results, limits)
    plots.errors(sc, results, os.path.join(out, "errors.png"))
    plots.alpha(sc, results, os.path.join(out, "alpha.png"))
    plots.torques(sc, results, limits, os.path.join(out, "torques.png"))
    plots.internal(sc, results, os.path.join(out, "internal.png"))
    if sc.push_at == "link4":
        plots.observer(sc, results, os.path.join(out, "observer.png"))
    return metrics


def _csv(path, results, limits):
    lim = np.concatenate([np.asarray(limits[0], float), np.asarray(limits[1], float)])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        head = ["run", "t_s", "err_x_m", "err_y_m", "err_z_m", "err_roll_rad", "err_pitch_rad", "err_yaw_rad",
                "alpha"] + [f"tau_arm{a}_j{j}_Nm" for a in (1, 2) for j in range(1, 8)] + \
               ["max_torque_ratio_arm1", "max_torque_ratio_arm2"] + \
               [f"internal_arm{a}_{c}" for a in (1, 2) for c in ("fx", "fy", "fz", "tx", "ty", "tz")] + \
               [f"internal_measured_arm{a}_{c}" for a in (1, 2) for c in ("fx", "fy", "fz", "tx", "ty", "tz")] + \
               [f"f1_ext_used_{c}" for c in ("fx", "fy", "fz", "tx", "ty", "tz")]
        has_obs = any(r.tau_ext_true is not None for r in results)
        if has_obs:
            head += [f"tau_ext_true_j{j}_Nm" for j in range(1, 8)] + [f"tau_ext_est_j{j}_Nm" for j in range(1, 8)]
        w.writerow(head)
        for r in results:
            idx = np.arange(0, len(r.t), CSV_STEP)
            ratio = np.abs(r.torque[idx]) / lim
            cols = [r.t[idx, None], r.error[idx], r.alpha[idx, None], r.torque[idx],
                    ratio[:, :7].max(1)[:, None], ratio[:, 7:].max(1)[:, None],
                    r.internal[idx].reshape(len(idx), 12), r.internal_measured[idx].reshape(len(idx), 12),
                    r.f_ext_used[idx]]
            if has_obs:
                cols += [r.tau_ext_true[idx], r.tau_ext_est[idx]]
            block = np.hstack(cols)
            for row in block:
                w.writerow([r.spec.name] + [f"{v:.6g}" for v in row])
