"""The grid's dimensions: what each axis of the Cartesian product of a checked spec holds.

A cell is one point of that product, numbered in C order (the last dimension varies fastest);
``cell_count`` is how many there are (coopload/sweep/spec.py caps it, coopload/sweep/grid.py
builds each cell's request).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from coopload.sweep.schema import OrientationGrid, Sweep, axis_values


@dataclass(frozen=True)
class Dimension:
    """One grid axis. ``values`` (m, rad, dimensionless or an arm name) are what the result
    table's column ``name`` holds per index; ``extra`` are further columns per index (the
    quaternion of an orientation, the position of a base pose), each a list of len(values)."""

    name: str
    values: list
    extra: dict = field(default_factory=dict)
    numeric: bool = True


def dimensions(sweep: Sweep) -> list[Dimension]:
    g = sweep.spec.grid
    dims: list[Dimension] = []
    if g.object_position is not None:
        for axis in "xyz":
            a = getattr(g.object_position, axis)
            if a is not None:
                dims.append(Dimension(f"pos_{axis}", axis_values(a).tolist()))
    if g.object_orientation is not None:
        o: OrientationGrid = g.object_orientation
        if o.quaternions is not None:
            q = np.array(o.quaternions)
            dims.append(Dimension("orientation", list(range(len(q))),
                                  {f"q{c}": q[:, i].tolist() for i, c in enumerate("wxyz")}))
        else:
            for angle in ("roll", "pitch", "yaw"):
                a = getattr(o.rpy, angle)
                if a is not None:
                    dims.append(Dimension(angle, axis_values(a).tolist()))
    if g.grasp_spread is not None:
        dims.append(Dimension("spread", axis_values(g.grasp_spread.scale).tolist()))
    if g.base is not None:
        for key, poses in g.base.items():
            name = key
            dims.append(Dimension(f"base_{name}", list(range(len(poses))),
                                  {f"base_{name}_{c}": [p.position[i] for p in poses] for i, c in enumerate("xyz")}))
    if g.disturbed is not None or len(sweep.disturbed) == 1:
        dims.append(Dimension("disturbed", [sweep.names[i] for i in sweep.disturbed], numeric=False))
    return dims


def cell_count(sweep: Sweep) -> int:
    # Python ints: six axes of MAX_AXIS values overflow int64 (and would slip past the cap)
    return math.prod(len(d.values) for d in dimensions(sweep))
