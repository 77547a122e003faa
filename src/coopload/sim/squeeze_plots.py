"""Figures of the squeeze scenario (coopload/sim/scenarios/squeeze.py): each pad's slip on the box, and its normal force.

Same conventions as coopload/sim/plots.py (PNG at plots.DPI and a PDF, a caption); the
common figures (errors, alpha, torques, internal) come from coopload/sim/plots.py.
"""

from __future__ import annotations

import numpy as np

from coopload.sim.plots import BIN_S, _bins, _save, _shade, envelope, plt, style

SLIP_FLOOR_MM = 1e-9  # slip below this is drawn at it (log axes) [mm]
CLIP = 6.0  # the normal-force axes end at CLIP x the largest force held before the push
SETTLE_PLOT_S = 1.0  # [s] after the start's preload transient


def squeeze_slip(sc, sims, results, path) -> dict:
    """Each pad's slip relative to the box [mm] against time (log axes), one panel per pad."""
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.4), sharey=True)
    for i, ax in enumerate(axs):
        _shade(ax, sc)
        for s, r in zip(sims, results):
            tb, sb = envelope(r.t, s.series.slip[:, i], _bins(r))
            ax.semilogy(tb, np.maximum(sb, SLIP_FLOOR_MM), label=r.spec.name, **style(r.spec.name))
        ax.set_title(f"pad {i + 1} (arm{i + 1}{', pushed' if i == 0 else ''})", fontsize=9)
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3, which="major")
        ax.set_xlim(sc.push_start - 2.0, sc.duration)
    axs[0].set_ylabel("slip on the box [mm]")
    axs[0].legend(fontsize=8)
    fig.tight_layout()
    files = _save(fig, path)
    win = {r.spec.name: max(float(np.max(s.series.slip[(r.t >= sc.push_start) & (r.t < sc.push_end)]))
                            if len(r.t) else 0.0, 0.0) for s, r in zip(sims, results)}
    cap = (f"{sc.name}: each pad's slip relative to the box, the tangential displacement of the pad's centre "
           f"in the box frame from the push's start ({sc.push_start:g} s; push window shaded), max over each "
           f"{BIN_S * 1e3:g} ms, log axes (below {SLIP_FLOOR_MM:g} mm drawn at it). Largest over the window: "
           + ", ".join(f"{k} {v:.3g} mm" for k, v in win.items()) + ". The rest run has no push: its slip is "
           "MuJoCo's creep.")
    return {"files": files, "caption": cap}


def squeeze_normal(sc, sims, results, path) -> dict:
    """Each pad's normal force, measured (MuJoCo) and commanded (allocator), against the minimum."""
    fmin = sc.squeeze_config.min_normal_force
    fig, axs = plt.subplots(len(results), 1, figsize=(8, 2.2 * len(results) + 0.4), sharex=True, squeeze=False)
    for ax, s, r in zip(axs[:, 0], sims, results):
        _shade(ax, sc)
        step = _bins(r)
        for i, color in enumerate(("tab:blue", "tab:orange")):
            ax.plot(r.t[::step], s.series.measured[::step, i, 2], color=color, lw=2.4, alpha=0.45,
                    label=f"pad {i + 1} measured")
            ax.plot(r.t[::step], s.series.commanded[::step, i, 2], color=color, lw=1.0, ls="--",
                    label=f"pad {i + 1} commanded")
        ax.axhline(fmin, color="k", lw=0.9, ls=":", label="min_normal_force")
        # a dropped box's force spikes would flatten the rest: the axis stops at CLIP x the held forces
        held = s.series.commanded[(r.t >= SETTLE_PLOT_S) & (r.t < sc.push_start), :, 2]
        top = CLIP * max(fmin, float(np.max(held)) if held.size else fmin)
        both = np.concatenate([s.series.measured[:, :, 2].ravel(), s.series.commanded[:, :, 2].ravel()])
        ax.set_ylim(0.0, min(1.1 * float(np.max(both)), top) if both.size else top)
        ax.set_ylabel(f"{r.spec.name}\nf_n [N]")
        ax.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=7, ncol=5, loc="upper left")
    axs[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    files = _save(fig, path)
    cap = (f"{sc.name}: each pad's normal force f_n (contact axes z, from the pad into the box) per run: "
           f"measured from MuJoCo's contact forces (wide, pale) and commanded by the allocator (dashed), against "
           f"min_normal_force = {fmin:g} N (dotted); push window shaded. A measured f_n of 0 is a lost contact; the "
           f"axes stop at {CLIP:g}x the largest force held before the push (a dropped box's spikes go beyond).")
    return {"files": files, "caption": cap}
