"""``coopload bench compare``: the QP against the analytic solution (alpha = 1).

Over the same family: how often F_a(1) breaks a torque or internal-stress
limit and by how much (measured from first principles, benchmarks.reference),
the QP's alpha, and the residual disturbance on the object for each.
"""

from __future__ import annotations

import numpy as np

from . import family as fam
from . import reference
from .solvers_bench import judge

VIOLATION_TOL = 1e-6


def _quantile(v, q):
    return float(np.quantile(v, q)) if len(v) else None


def run(family: dict, solver: str = "daqp", progress=None):
    """(rows per regime, per-problem detail for the plot)."""
    rows, detail = [], {}
    for regime, problems in fam.by_regime(family).items():
        if not problems:
            continue
        d = {"torque_excess": [], "internal_excess": [], "qp_alpha": [], "qp_residual_force": [],
             "qp_residual_torque": [], "analytic_residual_force": [], "analytic_residual_torque": [],
             "qp_ok": []}
        for p in problems:
            arrays = fam.tick_arrays(p)
            an = fam.call(fam.make_allocator(p, method="analytic"), p, arrays)
            qp = fam.call(fam.make_allocator(p, method="qp", solver=solver), p, arrays)
            tau, internal = reference.limit_excess(p, an.wrenches)
            d["torque_excess"].append(tau)
            d["internal_excess"].append(internal)
            rf, rt = reference.object_residual(p, an.wrenches)
            d["analytic_residual_force"].append(rf)
            d["analytic_residual_torque"].append(rt)
            d["qp_ok"].append(judge(p, qp)["ok"])
            if qp.status == "optimal":
                d["qp_alpha"].append(float(np.mean(qp.alpha)))
                rf, rt = reference.object_residual(p, qp.wrenches)
                d["qp_residual_force"].append(rf)
                d["qp_residual_torque"].append(rt)
            if progress is not None:
                progress.update(1)
        detail[regime] = d
        tv = np.array(d["torque_excess"]) > VIOLATION_TOL
        has_internal = any(v is not None for v in d["internal_excess"])
        iv = np.array([v is not None and v > VIOLATION_TOL for v in d["internal_excess"]])
        worst = [max(t, i if i is not None else -np.inf) for t, i in zip(d["torque_excess"], d["internal_excess"])]
        sizes = [w for w in worst if w > VIOLATION_TOL]
        alphas = d["qp_alpha"]
        rows.append({
            "regime": regime, "problems": len(problems),
            "analytic_torque_violation_rate": float(tv.mean()),
            "analytic_internal_violation_rate": float(iv.mean()) if has_internal else None,
            "analytic_violation_rate": float(np.mean(tv | iv)),
            "violation_median": _quantile(sizes, 0.5), "violation_p90": _quantile(sizes, 0.9),
            "violation_max": float(max(sizes)) if sizes else None,
            "qp_alpha_median": _quantile(alphas, 0.5), "qp_alpha_p10": _quantile(alphas, 0.1),
            "qp_alpha_min": float(min(alphas)) if alphas else None,
            "qp_alpha_one_rate": float(np.mean(np.array(alphas) >= 1 - 1e-9)) if alphas else None,
            "qp_optimal": len(alphas),
            "analytic_residual_force_median": _quantile(d["analytic_residual_force"], 0.5),
            "analytic_residual_torque_median": _quantile(d["analytic_residual_torque"], 0.5),
            "qp_residual_force_median": _quantile(d["qp_residual_force"], 0.5),
            "qp_residual_force_max": float(max(d["qp_residual_force"])) if alphas else None,
            "qp_residual_torque_median": _quantile(d["qp_residual_torque"], 0.5),
            "qp_residual_torque_max": float(max(d["qp_residual_torque"])) if alphas else None,
            "qp_success_rate": float(np.mean(d["qp_ok"])),
        })
    return rows, detail
