"""``coopload capacity REQUEST.json``: s_full / s_any per direction and the force polytope, as JSON;
``--plot out.png`` draws the polytope in 3D with its slices through the origin (matplotlib, Agg)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import typer

from coopload.cli.input import fail, read_json, validated


def capacity(source: str = typer.Argument(..., help="Capacity request JSON (an allocation request, plus "
                                          "optional disturbed, directions, n_directions, polytope), or - for stdin."),
             directions: int | None = typer.Option(None, "--directions", help="Probe N force directions on a "
                                                    "Fibonacci sphere (replaces the file's directions)."),
             disturbed: str | None = typer.Option(None, "--disturbed", help="Disturbed arm: index (0-based) or "
                                                  "name (default: the file's, or the arm with a disturbance)."),
             plot: Path | None = typer.Option(None, "--plot", help="Write the polytope figure (PNG) here."),
             polytope: bool = typer.Option(True, "--polytope/--no-polytope", help="Compute the force polytope.")):
    """How large a disturbance on one arm the others absorb: s_full and s_any per direction [N], the
    binding limits, and the exact polytope of fully compensable forces (JSON on stdout)."""

    from coopload.capacity.polytope import capacity as run
    from coopload.service.schemas.capacity import CapacityRequest
    from coopload.service.allocate import RequestError

    data = read_json(source)
    if not isinstance(data, dict):
        fail("(request)", "one capacity request (a JSON object) expected")
    if directions is not None:
        data.pop("directions", None)
        data["n_directions"] = directions
    if disturbed is not None:
        data["disturbed"] = int(disturbed) if disturbed.lstrip("-").isdigit() else disturbed
    data["polytope"] = polytope if plot is None else True
    request = validated(CapacityRequest, data)
    try:
        response = run(request)
    except RequestError as exc:
        fail(exc.field, exc.message)
    if plot is not None:
        plot_capacity(response, plot)
    json.dump(response.model_dump(mode="json"), sys.stdout, indent=2)
    sys.stdout.write("\n")


def _slice(vertices: np.ndarray, faces, axis: int) -> np.ndarray:
    """The polygon where the plane f[axis] = 0 cuts the polytope, in the other two coordinates (ccw)."""
    keep = [k for k in range(3) if k != axis]
    pts = []
    for face in faces:
        idx = face.vertices
        for a, b in zip(idx, idx[1:] + idx[:1]):
            p, q = vertices[a], vertices[b]
            if p[axis] == 0.0:
                pts.append(p[keep])
            if (p[axis] < 0) != (q[axis] < 0) and p[axis] != q[axis]:
                t = p[axis] / (p[axis] - q[axis])
                pts.append((p + t * (q - p))[keep])
    if len(pts) < 3:
        return np.zeros((0, 2))
    pts = np.array(pts)
    centre = pts.mean(axis=0)
    order = np.argsort(np.arctan2(pts[:, 1] - centre[1], pts[:, 0] - centre[0]))
    return pts[order]


def plot_capacity(response, path: Path) -> None:
    """The polytope (3D, faces coloured by the limit that makes them) and its three slices through the
    origin, with the probed directions' s_full u as points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    poly = response.polytope
    v = np.array(poly.vertices, dtype=float).reshape(-1, 3)
    fig = plt.figure(figsize=(14, 4.4))
    grid = fig.add_gridspec(1, 4, width_ratios=(1.5, 1, 1, 1))
    ax = fig.add_subplot(grid[0, 0], projection="3d")
    rows = sorted({r for f in poly.faces for r in (f.rows or ["box"])})
    colours = {r: plt.cm.tab10(i % 10) for i, r in enumerate(rows)}
    for f in poly.faces:
        if len(f.vertices) >= 3:
            key = f.rows[0] if f.rows else "box"
            ax.add_collection3d(Poly3DCollection([v[f.vertices]], alpha=0.35, facecolor=colours[key],
                                                 edgecolor="k", linewidth=0.4))
    pts = np.array([np.array(d.direction[:3]) * d.s_full for d in response.directions
                    if d.s_full is not None and not any(d.direction[3:])]).reshape(-1, 3)
    if len(pts):
        ax.scatter(*pts.T, s=6, c="k")
    if poly.least_s_full is not None:  # the weakest direction: the nearest face
        tip = np.array(poly.least_direction) * poly.least_s_full
        ax.plot([0, tip[0]], [0, tip[1]], [0, tip[2]], "r-", lw=1.5)
        ax.scatter(*tip, c="r", s=12)
    if len(v):  # each axis to the set's own extent (not to scale: such sets are often flat)
        lo, hi = v.min(axis=0), v.max(axis=0)
        pad = 0.05 * (hi - lo).max()
        ax.set_xlim(lo[0] - pad, hi[0] + pad), ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_zlim(lo[2] - pad, hi[2] + pad)
    ax.set_xlabel("f_x [N]"), ax.set_ylabel("f_y [N]"), ax.set_zlabel("f_z [N]")
    ax.set_title(f"fully compensable forces at {response.disturbed} (axes not to scale)", fontsize=9)
    labels = ("x", "y", "z")
    for i, axis in enumerate((2, 1, 0)):
        a2 = fig.add_subplot(grid[0, i + 1])
        keep = [k for k in range(3) if k != axis]
        poly2 = _slice(v, poly.faces, axis)
        if len(poly2):
            closed = np.vstack([poly2, poly2[:1]])
            a2.fill(closed[:, 0], closed[:, 1], alpha=0.3)
            a2.plot(closed[:, 0], closed[:, 1], "k-", lw=0.8)
        on = pts[np.abs(pts[:, axis]) < 1e-9 * max(1.0, float(np.abs(pts).max(initial=0)))] if len(pts) else pts
        if len(on):
            a2.plot(on[:, keep[0]], on[:, keep[1]], "k.", ms=3)
        a2.axhline(0, color="0.7", lw=0.5), a2.axvline(0, color="0.7", lw=0.5)
        a2.set_aspect("equal", adjustable="datalim")
        a2.set_xlabel(f"f_{labels[keep[0]]} [N]"), a2.set_ylabel(f"f_{labels[keep[1]]} [N]")
        a2.set_title(f"slice f_{labels[axis]} = 0", fontsize=9)
    if rows:
        handles = [plt.Rectangle((0, 0), 1, 1, color=colours[r], alpha=0.5) for r in rows]
        fig.legend(handles, rows, loc="lower center", ncol=min(6, len(rows)), fontsize=7, frameon=False)
    if not len(v):
        ax.text2D(0.5, 0.5, "no fully compensable force" if poly.status == "empty" else poly.status,
                  transform=ax.transAxes, ha="center")
    note = "" if poly.bounded else f" (unbounded: clipped by |f| <= {poly.box:g} N)"
    if poly.least_s_full is not None:
        d = ", ".join(f"{x:.2f}" for x in poly.least_direction)
        note += f"; least s_full {poly.least_s_full:.2f} N along ({d}) (red), {', '.join(poly.least_rows)}"
    fig.suptitle(f"capacity polytope: {len(v)} vertices, {len(poly.faces)} faces, status {poly.status}{note}",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def register(app: typer.Typer) -> None:
    app.command(name="capacity")(capacity)
