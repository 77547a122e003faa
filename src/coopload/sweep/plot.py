"""Heatmaps of 2D slices of a sweep (matplotlib, Agg): s_full_min and alpha* over two grid axes
(the first on the horizontal), the other axes held at their middle value (the first disturbed arm).
Blank cells have no finite value: out of reach, infeasible, or no limit binds (inf)."""

from __future__ import annotations

import re
from itertools import combinations
from pathlib import Path

import numpy as np

from coopload.sweep.dimensions import dimensions
from coopload.sweep.schema import Sweep

#: most slice images one sweep writes
MAX_SLICES = 6
LABELS = {"pos_x": "object x [m]", "pos_y": "object y [m]", "pos_z": "object z [m]", "roll": "roll [rad]",
          "pitch": "pitch [rad]", "yaw": "yaw [rad]", "spread": "grasp spread s", "orientation": "orientation #"}


def _file_part(name: str) -> str:
    """An axis name as part of a file name: an arm's name may hold '/' or '..'."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", name)


#: a map whose values spread less than this fraction of their magnitude is drawn as flat (one colour, the
#: value said in the title): a colour scale over a 0.002 N spread of 23 N would show rounding as structure
FLAT_RELATIVE = 1e-3


def flat_note(data: np.ndarray, unit: str) -> str | None:
    """What the title says of a map with (nearly) one value: "flat: 23.169 to 23.171 N (spread 0.002 N)",
    "uniformly 1" (every finite cell exactly 1, as alpha* is when the full compensation fits); None when the
    finite values spread by FLAT_RELATIVE of their magnitude or more, or there are none."""
    v = data[np.isfinite(data)]
    if not v.size:
        return None
    lo, hi = float(v.min()), float(v.max())
    u = f" {unit}" if unit else ""
    if lo == hi:
        return f"uniformly {lo:.6g}{u}"
    if hi - lo < FLAT_RELATIVE * max(abs(lo), abs(hi)):
        return f"flat: {lo:.6g} to {hi:.6g}{u} (spread {hi - lo:.2g}{u})"
    return None


def panel(fig, ax, x, y, data, title: str, unit: str, cmap: str):
    """One heatmap of ``data`` (len(x), len(y)) with its colourbar in absolute values (never an offset:
    "+2.317e1" over a 0.002 spread reads as a real variation); a flat map in one colour, its title saying
    so (``flat_note``). Non-finite cells are blank. Returns the colourbar."""
    from matplotlib.ticker import ScalarFormatter

    grid = np.where(np.isfinite(data), data, np.nan)
    note = flat_note(grid, unit)
    kw = {}
    if note is not None:
        v = grid[np.isfinite(grid)]
        mid = 0.5 * (float(v.min()) + float(v.max()))
        half = max(abs(mid), 1.0) * FLAT_RELATIVE  # the colour scale spans 0.1 % of the value: one colour
        kw = {"vmin": mid - half, "vmax": mid + half}
    img = ax.pcolormesh(x, y, grid.T, shading="nearest", cmap=cmap, **kw)
    bar = fig.colorbar(img, ax=ax, label=f"[{unit}]" if unit else None)
    fmt = ScalarFormatter(useOffset=False)
    fmt.set_scientific(False)
    bar.formatter = fmt
    if note is not None:
        bar.set_ticks([mid], labels=[f"{mid:.6g}"])
    else:
        bar.update_ticks()
    head = f"{title} [{unit}]" if unit else title
    ax.set_title(head + (f"\n{note}" if note else ""), fontsize=10)
    return bar


def heatmaps(sweep: Sweep, table, out) -> list[Path]:
    """PNGs of ``table`` (the sweep's pyarrow Table) written into ``out`` (engine.OutDir)."""
    import io

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dims = dimensions(sweep)
    shape = tuple(len(d.values) for d in dims)
    axes = [i for i, d in enumerate(dims) if d.numeric and len(d.values) >= 2]
    if len(axes) < 2:
        return []
    table = table.select(["cell", "s_full_min", "alpha_star"]).to_pydict()
    order = np.argsort(table["cell"])
    s = np.asarray(table["s_full_min"], dtype=float)[order].reshape(shape)
    a = np.asarray(table["alpha_star"], dtype=float)[order].reshape(shape)
    paths = []
    for i, j in list(combinations(axes, 2))[:MAX_SLICES]:
        index = [len(d.values) // 2 if d.numeric else 0 for d in dims]
        index[i] = index[j] = slice(None)
        held = ", ".join(f"{d.name} = {d.values[index[k]]:.3g}" if d.numeric else f"{d.name} = {d.values[0]}"
                         for k, d in enumerate(dims) if k not in (i, j))
        xi, yj = np.asarray(dims[i].values, dtype=float), np.asarray(dims[j].values, dtype=float)
        fig, panels = plt.subplots(1, 2, figsize=(9.5, 3.8), constrained_layout=True)
        m = sweep.spec.disturbance_magnitude
        panel(fig, panels[0], xi, yj, s[tuple(index)], "min s_full over directions", "N", "viridis")
        panel(fig, panels[1], xi, yj, a[tuple(index)], f"alpha* at {m:g} N along it", "", "magma")
        for ax in panels:
            ax.set_xlabel(LABELS.get(dims[i].name, dims[i].name))
            ax.set_ylabel(LABELS.get(dims[j].name, dims[j].name))
        fig.suptitle((held + "; " if held else "") + "blank: no value (grasp out of reach, or no limit binds)",
                     fontsize=9)
        name = f"heatmap_{_file_part(dims[i].name)}_{_file_part(dims[j].name)}.png"
        png = io.BytesIO()
        fig.savefig(png, format="png", dpi=90)
        plt.close(fig)
        out.write(name, png.getvalue())
        paths.append(out.path / name)
    return paths
