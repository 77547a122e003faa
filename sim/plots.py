"""Plots of a scenario's runs (matplotlib, Agg; small PNGs)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .metrics import AXES  # noqa: E402

COLORS = {"none": "tab:red", "analytic": "tab:blue", "qp": "tab:green"}
UNITS = ("m", "m", "m", "rad", "rad", "rad")
STEP = 20  # plot every 20th tick (50 Hz): enough for the plots, small files


def _shade(ax, sc):
    ax.axvspan(sc.push_start, sc.push_end, color="0.85", zorder=0, lw=0)


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def errors(sc, results, path):
    """The paper's Fig. 3: COM pose error against time, six panels, one line per run."""
    fig, axs = plt.subplots(3, 2, figsize=(10, 7), sharex=True)
    for i, ax in enumerate(axs.T.ravel()):
        _shade(ax, sc)
        for r in results:
            ax.plot(r.t[::STEP], r.error[::STEP, i], color=COLORS.get(r.spec.name), lw=1.2, label=r.spec.name)
        ax.set_ylabel(f"{AXES[i]} error [{UNITS[i]}]")
        ax.grid(alpha=0.3)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    axs[0, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{sc.name}: COM pose error (push window shaded)")
    _save(fig, path)


def alpha(sc, results, path):
    fig, ax = plt.subplots(figsize=(8, 3))
    _shade(ax, sc)
    for r in results:
        ax.plot(r.t[::STEP], r.alpha[::STEP], color=COLORS.get(r.spec.name), label=r.spec.name)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("alpha")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path)


def torques(sc, results, limits, path):
    """|tau| / tau_max of the most loaded joint of each arm, commanded (solid) and applied (dotted)."""
    lim = np.concatenate([np.asarray(limits[0], float), np.asarray(limits[1], float)])
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.2), sharey=True)
    for a, ax in enumerate(axs):
        _shade(ax, sc)
        for r in results:
            ratio = np.abs(r.torque[::STEP, 7 * a : 7 * a + 7]) / lim[7 * a : 7 * a + 7]
            j = int(np.argmax(ratio.max(axis=0)))
            ax.plot(r.t[::STEP], ratio[:, j], color=COLORS.get(r.spec.name), label=f"{r.spec.name} (joint {j + 1})")
            app = np.abs(r.applied[::STEP, 7 * a + j]) / lim[7 * a + j]
            ax.plot(r.t[::STEP], app, color=COLORS.get(r.spec.name), ls=":", lw=1)
        ax.axhline(1.0, color="k", lw=1)
        ax.set_title(f"arm{a + 1}: |tau| / limit (solid commanded, dotted applied)", fontsize=9)
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    _save(fig, path)


def internal(sc, results, path):
    """Internal wrench of each arm (object axes) against the limit, the components the limit bounds:
    the allocator's prediction (solid) and the welds' measured wrench (dashed)."""
    lim = sc.internal_limit
    comps = [(0, 2, "arm1 f_z [N]"), (0, 4, "arm1 m_y [N m]"), (1, 2, "arm2 f_z [N]"), (1, 4, "arm2 m_y [N m]")]
    fig, axs = plt.subplots(2, 2, figsize=(10, 5), sharex=True)
    for ax, (arm, c, label) in zip(axs.ravel(), comps):
        _shade(ax, sc)
        for r in results:
            color = COLORS.get(r.spec.name)
            ax.plot(r.t[::STEP], np.abs(r.internal[::STEP, arm, c]), color=color, lw=1.5,
                    label=f"{r.spec.name} predicted")
            ax.plot(r.t[::STEP], np.abs(r.internal_measured[::STEP, arm, c]), color=color, ls="--", lw=1,
                    label=f"{r.spec.name} measured (welds)")
        if lim is not None:
            bound = (lim[0] + lim[1])[c]
            if np.isfinite(bound):
                ax.axhline(bound, color="k", lw=1, label="limit")
        ax.set_ylabel(f"|{label}|", fontsize=8)
        ax.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=6)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"{sc.name}: internal wrench, allocator prediction (solid) and MuJoCo weld forces (dashed)",
                 fontsize=9)
    _save(fig, path)


def observer(sc, results, path):
    r = next((x for x in results if x.tau_ext_true is not None), None)
    if r is None:
        return
    fig, ax = plt.subplots(figsize=(8, 3.2))
    sl = (r.t >= sc.push_start - 1) & (r.t <= sc.push_start + 1.5)
    for j in range(4):
        line, = ax.plot(r.t[sl], r.tau_ext_true[sl, j], lw=2, alpha=0.5, label=f"true joint {j + 1}")
        ax.plot(r.t[sl], r.tau_ext_est[sl, j], color=line.get_color(), ls="--", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tau_ext [N m]")
    ax.set_title(f"momentum observer ({r.spec.name} run): true J_c^T f (solid) vs estimate (dashed)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    _save(fig, path)
