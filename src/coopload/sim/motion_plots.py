"""Figures of the moving-object and regrasp scenarios (coopload/sim/scenarios/carry.py, regrasp.py),
in the format of coopload/sim/plots.py: ``<name>.png`` and ``.pdf``, ``{"files", "caption"}``."""

from __future__ import annotations

import numpy as np

from coopload.sim.plots import _bins, _runs_text, _save, envelope, plt, style


def tracking(sc, results, path) -> dict:
    """carry: |p - p_d| per run (log axis) and the path's speed, the push shaded."""
    ref = sc.path()
    fig, (ax, axv) = plt.subplots(2, 1, figsize=(8, 5), sharex=True, height_ratios=(3, 1))
    for a in (ax, axv):
        a.axvspan(sc.push_start, sc.push_end, color="0.88", zorder=0, lw=0)
        a.grid(alpha=0.3)
    for r in results:
        tb, eb = envelope(r.t, np.linalg.norm(r.error[:, :3], axis=1), _bins(r))
        ax.semilogy(tb, np.maximum(eb, 1e-9), label=r.spec.name, **style(r.spec.name))
    ax.set_ylabel("|p - p_d| [m]")
    ax.legend(fontsize=8)
    t = results[0].t[:: _bins(results[0])]
    axv.plot(t, [np.linalg.norm(ref.at(x)[1]) for x in t], color="k", lw=1.0)
    axv.set_ylabel("path speed [m/s]")
    axv.set_xlabel("t [s]")
    fig.suptitle(f"{sc.name}: tracking error on a {ref.length:g} m min-jerk path (push "
                 f"{sc.push_start:g}-{sc.push_end:g} s shaded)", x=0.02, ha="left", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    files = _save(fig, path)
    cap = (f"{sc.name}: |COM position error| to the moving reference (max over each bin, log axis) and the "
           f"reference speed; the rod is carried {ref.length:g} m from t = {ref.t0:g} s for {ref.duration:g} s, "
           f"arm-1 pushed in the shaded window. Runs: {_runs_text(results)}.")
    return {"files": files, "caption": cap}


def transition(sc, results, path) -> dict:
    """regrasp: the released arm's share, |p - p_d| per run and the arms' largest torque ratio."""
    fig, (axs, axe, axt) = plt.subplots(3, 1, figsize=(8, 7), sharex=True, height_ratios=(1, 2, 2))
    t = results[0].t
    for a in (axs, axe, axt):
        a.axvspan(sc.release_at, sc.regrasp_at, color="0.88", zorder=0, lw=0)
        a.grid(alpha=0.3)
    step = _bins(results[0])
    axs.semilogy(t[::step], [sc.share_at(x) for x in t[::step]], color="k", lw=1.0)
    axs.set_ylabel(f"arm{sc.regrasp_arm + 1} share")
    for r in results:
        tb, eb = envelope(r.t, np.linalg.norm(r.error[:, :3], axis=1), step)
        axe.semilogy(tb, np.maximum(eb, 1e-9), label=r.spec.name, **style(r.spec.name))
    axe.axhline(1e-3, color="tab:red", lw=0.8, ls=":")
    axe.set_ylabel("|p - p_d| [m]")
    axe.legend(fontsize=8)
    lims = [np.asarray(x, float) for x in sc.torque_limits]
    offs = np.cumsum([0] + [len(x) for x in lims])
    r = results[-1]
    for i, (a, b) in enumerate(zip(offs[:-1], offs[1:])):
        tb, rb = envelope(r.t, np.max(np.abs(r.torque[:, a:b]) / lims[i], axis=1), step)
        axt.plot(tb, rb, label=f"arm{i + 1}")
    axt.set_ylabel(f"max |tau| / rating ({r.spec.name})")
    axt.set_xlabel("t [s]")
    axt.legend(fontsize=8)
    fig.suptitle(f"{sc.name}: arm{sc.regrasp_arm + 1} lets go and regrasps (weld off "
                 f"{sc.release_at:g}-{sc.regrasp_at:g} s, shaded)", x=0.02, ha="left", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    files = _save(fig, path)
    cap = (f"{sc.name}: the released arm's load share (the allocator's mass and inertia share, log axis), "
           f"|COM position error| (max over each bin; dotted: 1 mm) and every arm's largest joint torque over its "
           f"rating; arm{sc.regrasp_arm + 1}'s weld is off in the shaded window. Runs: {_runs_text(results)}.")
    return {"files": files, "caption": cap}
