"""Capacity sweeps: the full-compensation capacity of a cooperative set-up, mapped over a grid of
object poses, grasp spreads, base poses and disturbed arms (``coopload sweep SPEC``).

``spec`` (the pydantic spec), ``grid`` (cells -> allocation requests, IK for robot arms),
``cells`` (one chunk of cells -> a typed result table), ``engine`` (Ray or in-process, resumable
Parquet output), ``plot`` (heatmaps of 2D slices), ``cli``. Imports coopload/core/, never coopload/sim/ or api/.
"""

from coopload.sweep.spec import SpecError, SweepSpec, load_spec

__all__ = ["SpecError", "SweepSpec", "load_spec"]
