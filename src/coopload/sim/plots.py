"""Figures of a scenario's runs (matplotlib, Agg): PNG at DPI and a PDF of each, and a caption.

Each figure function saves ``<name>.png`` and ``<name>.pdf`` and returns
``{"files": [...], "caption": str}`` (``experiment.run`` puts them in
metrics.json under "figures"). The long series are reduced to BIN_S bins
before plotting (the max of |value| in each bin for the |error| and torque
panels, so that no peak is lost), which keeps the PDFs small.
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from coopload.sim.metrics import AXES  # noqa: E402

DPI = 150
BIN_S = 0.02  # plotted resolution [s] (50 Hz)
FLOOR = 1e-12  # |error| below this is drawn at it (log axes)
UNITS = ("m", "m", "m", "rad", "rad", "rad")
# analytic and QP coincide whenever alpha* = 1: analytic is drawn wide and pale, QP dashed on top
STYLES = {"none": dict(color="tab:red", lw=1.4),
          "analytic": dict(color="tab:blue", lw=3.2, alpha=0.45),
          "qp": dict(color="tab:green", lw=1.3, ls=(0, (5, 2)))}
STYLE_TEXT = {"none": "red solid", "analytic": "wide pale blue", "qp": "dashed green"}
JOINT_COLORS = plt.get_cmap("tab10").colors


def style(name: str) -> dict:
    return STYLES.get(name, dict(lw=1.2))


def _bins(r) -> int:
    return max(1, int(round(BIN_S / (r.t[1] - r.t[0]))))


def envelope(t, y, step):
    """(bin start times, max |y| per bin) over bins of ``step`` samples; y is (n,) or (n, m)."""
    n = len(t) // step * step
    a = np.abs(np.asarray(y)[:n])
    a = a.reshape(n // step, step, *a.shape[1:]).max(axis=1)
    return t[:n:step], a


def _shade(ax, sc):
    ax.axvspan(sc.push_start, sc.push_end, color="0.88", zorder=0, lw=0)


def _save(fig, path) -> list[str]:
    base, _ = os.path.splitext(path)
    fig.savefig(base + ".png", dpi=DPI)
    fig.savefig(base + ".pdf")
    plt.close(fig)
    return [os.path.basename(base + ".png"), os.path.basename(base + ".pdf")]


def _runs_text(results) -> str:
    return "; ".join(f"{r.spec.name}: {STYLE_TEXT.get(r.spec.name, 'solid')}" for r in results)


def _coincide(results, attr) -> str:
    """A sentence saying whether the analytic and QP runs' series are identical (alpha* = 1 throughout)."""
    by = {r.spec.name: r for r in results}
    if "analytic" not in by or "qp" not in by:
        return ""
    a, q = getattr(by["analytic"], attr), getattr(by["qp"], attr)
    d = float(np.max(np.abs(a - q))) if a.shape == q.shape else np.inf
    if d == 0.0:
        return (" The analytic and QP runs are identical here (no limit binds, the QP returns alpha = 1 on "
                "every tick): the dashed QP line lies on the analytic one.")
    return f" Largest analytic/QP difference: {d:.3g}."


def errors(sc, results, path) -> dict:
    """The paper's Fig. 3 on log axes: |COM pose error| against time, six panels, one line per run."""
    fig, axs = plt.subplots(3, 2, figsize=(10, 7.5), sharex=True)
    lo = np.inf
    for i, ax in enumerate(axs.T.ravel()):
        _shade(ax, sc)
        for r in results:
            tb, eb = envelope(r.t, r.error[:, i], _bins(r))
            eb = np.maximum(eb, FLOOR)
            w = (tb >= sc.window[0]) & (tb < sc.window[1])
            if w.any():
                lo = min(lo, float(eb[w].min()))
            ax.semilogy(tb, eb, label=r.spec.name, **style(r.spec.name))
        ax.set_ylabel(f"|{AXES[i]} error| [{UNITS[i]}]")
        ax.grid(alpha=0.3, which="major")
        ax.grid(alpha=0.1, which="minor")
    # the bottom decade: the smallest error in the window, so that the compensated runs show
    bottom = 10.0 ** np.floor(np.log10(max(lo, FLOOR))) if np.isfinite(lo) else FLOOR
    for ax in axs.ravel():
        ax.set_ylim(bottom=bottom)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    handles, labels = axs[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper right", ncol=len(labels), fontsize=8, frameon=False)
    fig.suptitle(f"{sc.name}: |COM pose error|, log scale (push {sc.push_start:g}-{sc.push_end:g} s shaded)",
                 x=0.02, ha="left", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    files = _save(fig, path)
    cap = (f"{sc.name}: |COM pose error| against time, the paper's Fig. 3 on log axes (position in m, "
           f"rotation-vector error log(R R_d^T) in rad, world axes), max |error| over each {BIN_S * 1e3:g} ms; "
           f"push window {sc.push_start:g}-{sc.push_end:g} s shaded; the axes start at the decade of the smallest "
           f"error in the metrics window [{sc.window[0]:g}, {sc.window[1]:g}) s, and errors below {FLOOR:g} are "
           f"drawn at {FLOOR:g}. Runs: {_runs_text(results)}."
           + _coincide(results, "error"))
    return {"files": files, "caption": cap}


def alpha(sc, results, path) -> dict:
    fig, ax = plt.subplots(figsize=(8, 3))
    _shade(ax, sc)
    for r in results:
        step = _bins(r)
        ax.plot(r.t[::step], r.alpha[::step], label=r.spec.name, **style(r.spec.name))
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("compensation factor α")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    files = _save(fig, path)
    parts = []
    for r in results:
        a = r.alpha[(r.t >= sc.window[0]) & (r.t < sc.window[1])]
        if a.size and np.isfinite(a).any():
            parts.append(f"{r.spec.name} {np.nanmin(a):.3f}-{np.nanmax(a):.3f}")
    cap = (f"{sc.name}: the compensation factor alpha per tick (analytic: fixed; QP: the largest the limits "
           f"allow), push window shaded. Runs: {_runs_text(results)}. Over the metrics window: "
           f"{', '.join(parts)}." + _coincide(results, "alpha"))
    return {"files": files, "caption": cap}


def torques(sc, results, limits, path) -> dict:
    """|tau_j| / tau_max,j of every joint, per run (rows) and arm (columns), commanded and applied."""
    lims = [np.asarray(x, float) for x in limits]
    offs = np.cumsum([0] + [len(x) for x in lims])
    n_rows, n_arms = len(results), len(lims)
    fig, axs = plt.subplots(n_rows, n_arms, figsize=(11, 2.5 * n_rows + 1.0), sharex=True, sharey=True,
                            squeeze=False)
    top = 1.0
    facts = []
    for row, r in enumerate(results):
        step = _bins(r)
        for a in range(n_arms):
            ax = axs[row, a]
            _shade(ax, sc)
            s = slice(offs[a], offs[a + 1])
            tb, cmd = envelope(r.t, r.torque[:, s] / lims[a], step)
            _, app = envelope(r.t, r.applied[:, s] / lims[a], step)
            top = max(top, float(cmd.max()), float(app.max()))
            for j in range(cmd.shape[1]):
                c = JOINT_COLORS[j % len(JOINT_COLORS)]
                ax.plot(tb, app[:, j], color=c, lw=4.0, alpha=0.3, solid_capstyle="butt")
                ax.plot(tb, cmd[:, j], color=c, lw=1.0)
            ax.axhline(1.0, color="k", lw=1.0, ls="--")
            ax.set_title(f"{r.spec.name}: arm{a + 1}", fontsize=9)
            ax.grid(alpha=0.3)
            if a == 0:
                ax.set_ylabel("|τ_j| / τ_max,j")
            full = np.abs(r.torque[:, s]) / lims[a]
            j_max = int(np.argmax(full.max(axis=0)))
            gap = float(np.max(np.abs(r.torque[:, s] - r.applied[:, s]) / lims[a]))
            facts.append(f"{r.spec.name} arm{a + 1}: joint {j_max + 1} {full[:, j_max].max():.3f}"
                         + (f" (applied differs by up to {gap:.3f} of the limit)" if gap > 1e-6 else ""))
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    axs[0, 0].set_ylim(0.0, 1.08 * top)
    n_j = max(len(x) for x in lims)
    handles = [Line2D([], [], color=JOINT_COLORS[j % 10], lw=2, label=f"joint {j + 1}") for j in range(n_j)]
    handles += [Line2D([], [], color="0.3", lw=1.0, label="commanded (thin)"),
                Line2D([], [], color="0.3", lw=4.0, alpha=0.3, label="applied by the motor (wide, pale)"),
                Line2D([], [], color="k", lw=1.0, ls="--", label="limit τ_max")]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 10), fontsize=7, frameon=False)
    fig.suptitle(f"{sc.name}: joint torque over its limit, every joint (push window shaded)", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    files = _save(fig, path)
    cap = (f"{sc.name}: |tau_j| / tau_max,j of every joint of each arm (columns) in each run (rows), "
           f"max over each {BIN_S * 1e3:g} ms; thin line commanded by the controller, wide pale line applied "
           "by the MuJoCo motor (clipped at its force range), dashed the limit; push window shaded. Largest "
           f"commanded ratio: {'; '.join(facts)}."
           + ("" if any("applied differs" in f for f in facts) else
              " The motors applied the commanded torques (to 1e-6 of the limit) in every run."))
    return {"files": files, "caption": cap}


def internal(sc, results, path) -> dict:
    """Internal wrench of each arm (object axes) against the limit, the components the limit bounds:
    the allocator's prediction (run style) and the welds' measured wrench (dotted)."""
    lim = sc.internal_limit
    k = results[0].internal.shape[1]  # one row of panels per arm
    comps = [(a, c, f"arm{a + 1} {what}") for a in range(k) for c, what in ((2, "f_z [N]"), (4, "m_y [N m]"))]
    fig, axs = plt.subplots(k, 2, figsize=(10, 2.75 * k), sharex=True, squeeze=False)
    for ax, (arm, c, label) in zip(axs.ravel(), comps):
        _shade(ax, sc)
        for r in results:
            st = style(r.spec.name)
            tb, pred = envelope(r.t, r.internal[:, arm, c], _bins(r))
            _, meas = envelope(r.t, r.internal_measured[:, arm, c], _bins(r))
            ax.plot(tb, pred, label=f"{r.spec.name} predicted", **st)
            ax.plot(tb, meas, color=st.get("color"), ls=":", lw=1.0, label=f"{r.spec.name} measured (welds)")
        if lim is not None:
            bound = (lim[0] + lim[1])[c]
            if np.isfinite(bound):
                ax.axhline(bound, color="k", lw=1, ls="--", label="limit")
        ax.set_ylabel(f"|{label}|", fontsize=8)
        ax.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=6)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"{sc.name}: internal wrench (object axes), allocator prediction and MuJoCo weld forces (dotted)",
                 fontsize=9)
    fig.tight_layout()
    files = _save(fig, path)
    cap = (f"{sc.name}: |internal wrench| of each arm in object axes, f_z and m_y, max over each "
           f"{BIN_S * 1e3:g} ms: the allocator's prediction (I - G^W G)(F + F^ext) in the run's style "
           f"({_runs_text(results)}) and the one MuJoCo's grasp welds transmit (dotted, same colour)"
           + ("; dashed: the limit" if lim is not None else "") + "; push window shaded."
           + _coincide(results, "internal"))
    return {"files": files, "caption": cap}


def observer(sc, results, path) -> dict | None:
    r = next((x for x in results if x.tau_ext_true is not None), None)
    if r is None:
        return None
    fig, ax = plt.subplots(figsize=(8, 3.2))
    sl = (r.t >= sc.push_start - 1) & (r.t <= sc.push_start + 1.5)
    for j in range(4):
        c = JOINT_COLORS[j]
        ax.plot(r.t[sl], r.tau_ext_true[sl, j], color=c, lw=3, alpha=0.4, label=f"joint {j + 1} true")
        ax.plot(r.t[sl], r.tau_ext_est[sl, j], color=c, ls="--", lw=1, label=f"joint {j + 1} estimate")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("τ_ext [N m]")
    ax.set_title(f"momentum observer ({r.spec.name} run): true J_c^T f (wide) vs estimate (dashed)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    files = _save(fig, path)
    cap = (f"{sc.name}: the session's collision torque τ_coll (momentum observer, grasp load removed; dashed) against the true external joint torque "
           f"J_c^T f (wide, pale) on arm1's joints 1-4, from 1 s before to 1.5 s after the push starts "
           f"({r.spec.name} run, every tick).")
    return {"files": files, "caption": cap}


def montage(sc, frames: dict, times: dict, alpha_at, path) -> dict | None:
    """The paper's Fig. 2 from the saved frames: per camera (rows) the first run before the push, then each
    run during it. ``frames``: {file name: path}; ``times``: {"before": t, "during": t} [s];
    ``alpha_at(run, t)``: that run's alpha at tick time t."""
    names = [r.name for r in sc.runs]
    cams = [c for c in ("front", "side") if any(f.endswith(f"_{c}.png") for f in frames)]
    cols = [(names[0], "before")] + [(n, "during") for n in names]
    cells = [[(n, lab, c) for n, lab in cols] for c in cams]
    if not cams or not any(f"{n}_{lab}_{c}.png" in frames for row in cells for n, lab, c in row):
        return None
    fig, axs = plt.subplots(len(cams), len(cols), figsize=(3.2 * len(cols), 2.6 * len(cams) + 0.4), squeeze=False)
    used = []
    for row, cam_cells in zip(axs, cells):
        for ax, (n, lab, cam) in zip(row, cam_cells):
            ax.axis("off")
            f = f"{n}_{lab}_{cam}.png"
            if f not in frames:
                continue
            ax.imshow(plt.imread(frames[f]))
            t = times[lab]
            what = "before the push" if lab == "before" else "push"
            ax.set_title(f"{n}, {what}, t = {t:g} s, {cam}", fontsize=8)
            used.append(f)
    side = "front view: arm1, pushed (red arrow), on the right; " if "front" in cams else ""
    fig.suptitle(f"{sc.name}: the scene before and during the push ({side}"
                 f"{np.linalg.norm(sc.push_force):g} N at arm1's {'elbow' if sc.push_at == 'link4' else 'flange'})",
                 fontsize=9)
    fig.tight_layout()
    files = _save(fig, path)
    same = [n for n in names if n != names[0]]
    cap = (f"{sc.name}, the paper's Fig. 2: MuJoCo frames of the runs before (t = {times['before']:g} s) and "
           f"during (t = {times['during']:g} s) the push, front camera (from +y) and side camera; each frame "
           "carries its run's name, t and alpha.")
    by = {r: alpha_at(r, times["during"]) for r in names}
    if "analytic" in by and "qp" in by and by["analytic"] == by["qp"]:
        cap += (f" The analytic and QP frames show the same pose: both runs apply alpha = {by['qp']:.3f}, so "
                "their physics is identical; only the overlay differs.")
    return {"files": files, "caption": cap, "frames": sorted(set(used))}
