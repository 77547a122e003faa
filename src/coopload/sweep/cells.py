"""One chunk of cells -> one result table (the unit of work of both engines).

Per cell: the minimum over the spec's directions of s_full (coopload.capacity.polytope.CapacityModel), the
direction attaining it (the first, in the spec's order, on a tie), s_any and the binding rows
along it, and alpha* (the QP's answer, through the request's warm Allocator) for a disturbance
of ``disturbance_magnitude`` along that direction.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

import numpy as np

from coopload.capacity.polytope import CapacityModel
from coopload.service.allocate import RequestError

from coopload.sweep.dimensions import dimensions
from coopload.sweep.grid import CellBuilder
from coopload.sweep.spec import MAX_CELLS, Sweep, load_spec

#: result columns after the grid's, in order: name -> (Arrow type, unit / meaning)
RESULT_COLUMNS = {
    "status": ("string", "ok; unreachable (IK found no grasp pose); nominal_infeasible (the nominal "
                         "share already breaks a limit); no_capacity (no s >= 0 is feasible); invalid "
                         "(the cell's request is refused); failed (an LP backend gave up)"),
    "problem": ("string", "why, when status is not ok"),
    "ik_error": ("float64", "largest grasp-frame pose error left by IK [m, rad]"),
    "s_full_min": ("float64", "min over directions of s_full [N, or the 6-vector's norm]; inf: never binds"),
    "u_fx": ("float64", "direction of s_full_min, force x (world, unit vector)"),
    "u_fy": ("float64", "force y"), "u_fz": ("float64", "force z"),
    "u_tx": ("float64", "torque x"), "u_ty": ("float64", "torque y"), "u_tz": ("float64", "torque z"),
    "s_any": ("float64", "s_any along that direction [N]; inf: never binds"),
    "binding": ("string", "rows at their bound at s_full_min, comma-separated"),
    "alpha_star": ("float64", "QP alpha for disturbance_magnitude along that direction; nan: infeasible"),
}


@dataclass(frozen=True)
class ChunkStats:
    """What one chunk cost: cells, s_full evaluations (one per cell and direction), wall and CPU
    time [s] inside the worker, and the worker's process id."""

    chunk: int
    cells: int
    lps: int
    seconds: float
    pid: int
    cpu_seconds: float = 0.0


class ChunkWorker:
    """Evaluates chunks of one sweep. Keeps the cell builder (robot kinematics) warm; the
    allocators behind the capacity models are allocator.service's per-thread cache (one warm
    Allocator per problem structure). One per process or thread."""

    def __init__(self, document: dict):
        # the driver checked the cell count against its caller's cap; a document holds no paths
        self.sweep: Sweep = load_spec(document, max_cells=MAX_CELLS)
        self.builder = CellBuilder(self.sweep)
        self.directions = self.sweep.directions[:, :3] if self.sweep.force_only else self.sweep.directions
        self.schema = arrow_schema(self.sweep)

    def cell(self, cell: int) -> dict:
        """One cell's result row (column name -> value)."""
        built = self.builder.build(cell)
        row = {"cell": cell, **built.coords, "status": "ok", "problem": None, "ik_error": built.ik_error,
               "s_full_min": math.nan, "s_any": math.nan, "binding": "", "alpha_star": math.nan}
        row.update({c: math.nan for c in ("u_fx", "u_fy", "u_fz", "u_tx", "u_ty", "u_tz")})
        if built.request is None:
            row["status"], row["problem"] = "unreachable", built.problem
            return row
        try:
            return self._capacity(row, built)
        except RequestError as exc:
            row["status"], row["problem"] = "invalid", f"{exc.field}: {exc.message}"
        except Exception as exc:  # noqa: BLE001 - an LP backend giving up on one cell must not end the sweep
            row["status"], row["problem"] = "failed", f"{type(exc).__name__}: {exc}"
        return row

    def _capacity(self, row: dict, built) -> dict:
        sweep = self.sweep
        model = CapacityModel(built.request, built.disturbed)
        caps = model.evaluate(self.directions, s_any=False)
        s = np.array([c.s_full for c in caps])
        failed = [c for c in caps if c.status == "solver_failed"]
        if failed:  # a direction the LP could not settle would hide the true minimum: no number at all
            row["status"] = "failed"
            row["problem"] = f"{len(failed)} of {len(caps)} directions: {failed[0].message}"
            return row
        if np.all(np.isnan(s)):
            row["status"] = "nominal_infeasible" if not model.nominal_feasible else "no_capacity"
            row["problem"] = "no disturbance along any direction can be fully compensated"
            return row
        k = int(np.nanargmin(s))
        u = self.directions[k]
        best = model.evaluate(u[None, :], s_any=True)[0]
        row.update({"s_full_min": float(s[k]), "s_any": best.s_any, "binding": ",".join(caps[k].binding),
                    "alpha_star": float(model.alpha(u[None, :], sweep.spec.disturbance_magnitude)[0])})
        u6 = np.concatenate([u, np.zeros(6 - len(u))])
        row.update(dict(zip(("u_fx", "u_fy", "u_fz", "u_tx", "u_ty", "u_tz"), map(float, u6))))
        if not model.nominal_feasible:
            row["status"], row["problem"] = "nominal_infeasible", "the nominal share breaks a limit"
        return row

    def ready(self) -> int:
        """This worker's process id, once it is built (the engines wait for it before timing)."""
        return os.getpid()

    def run(self, chunk: int, cells: range) -> tuple[bytes, ChunkStats]:
        """(the chunk's Parquet file as bytes, ChunkStats) for ``cells`` (a range of cell numbers).
        The worker encodes the part, so the driver only writes bytes."""
        t0, c0 = time.perf_counter(), time.process_time()
        rows = [self.cell(c) for c in cells]
        stats = ChunkStats(chunk, len(rows), len(rows) * len(self.directions), time.perf_counter() - t0,
                           os.getpid(), time.process_time() - c0)
        return encode(columns(rows, self.builder.dims), self.schema), stats


def column_names(dims) -> list[str]:
    names = ["cell"]
    for d in dims:
        names.append(d.name)
        names += list(d.extra)
    return names + list(RESULT_COLUMNS)


def columns(rows: list[dict], dims) -> dict:
    return {name: [r[name] for r in rows] for name in column_names(dims)}


def arrow_schema(sweep: Sweep):
    """The result table's Arrow schema: cell, the grid's columns, RESULT_COLUMNS."""
    import pyarrow as pa

    fields = [pa.field("cell", pa.int64())]
    for d in dimensions(sweep):
        index = d.name == "orientation" or d.name.startswith("base_")
        fields.append(pa.field(d.name, pa.string() if not d.numeric else pa.int64() if index else pa.float64()))
        fields += [pa.field(c, pa.float64()) for c in d.extra]
    fields += [pa.field(n, pa.string() if t == "string" else pa.float64()) for n, (t, _) in RESULT_COLUMNS.items()]
    return pa.schema(fields)


def encode(cols: dict, schema) -> bytes:
    """One Parquet file (bytes) holding ``cols``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    pq.write_table(pa.Table.from_pydict(cols, schema=schema), sink)
    return sink.getvalue().to_pybytes()
