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
        for ax, data, title, cmap in ((panels[0], s[tuple(index)], "min s_full over directions [N]", "viridis"),
                                      (panels[1], a[tuple(index)], f"alpha* at {m:g} N along it", "magma")):
            grid = np.where(np.isfinite(data), data, np.nan)
            img = ax.pcolormesh(xi, yj, grid.T, shading="nearest", cmap=cmap)
            fig.colorbar(img, ax=ax)
            ax.set_xlabel(LABELS.get(dims[i].name, dims[i].name))
            ax.set_ylabel(LABELS.get(dims[j].name, dims[j].name))
            ax.set_title(title, fontsize=10)
        fig.suptitle((held + "; " if held else "") + "blank: no value (grasp out of reach, or no limit binds)",
                     fontsize=9)
        name = f"heatmap_{_file_part(dims[i].name)}_{_file_part(dims[j].name)}.png"
        png = io.BytesIO()
        fig.savefig(png, format="png", dpi=90)
        plt.close(fig)
        out.write(name, png.getvalue())
        paths.append(out.path / name)
    return paths
