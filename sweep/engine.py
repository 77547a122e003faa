"""Run a sweep's chunks on Ray (default) or in process, resumably.

Output directory layout:
  manifest.json               the spec (request inline), its fingerprint, cells, chunk size, columns
  parts/chunk-NNNNNN.parquet  one finished chunk each, written to a temp name and renamed (atomic)
  sweep.parquet               every cell, sorted by cell, once all chunks are done
  heatmap_*.png               2D slices (sweep.plot)

A re-run on the same directory with the same spec skips every chunk whose part file exists;
each Ray worker has one chunk in flight, so a killed sweep loses at most one chunk per worker.
Both engines run the same ChunkWorker code on the same chunks, so their numbers are identical.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .cells import RESULT_COLUMNS, ChunkStats, ChunkWorker, arrow_schema, column_names
from .grid import dimensions
from .spec import SpecError, Sweep

MANIFEST = "manifest.json"
PARTS = "parts"
TABLE = "sweep.parquet"
MANIFEST_VERSION = 1


class SweepError(RuntimeError):
    """A sweep that stopped while running (a worker died, the cluster went away); ``where`` names
    the chunk. The chunks already on disk stay: re-running resumes."""

    def __init__(self, where: str, message: str):
        super().__init__(f"{where}: {message}")
        self.where, self.message = where, message


@dataclass
class SweepResult:
    """What a run did. ``skipped``: chunks found finished on disk; ``ran``: chunks computed now;
    ``seconds``: wall time of the chunk phase [s], ``startup_s`` the part of it spent starting
    Ray and building the workers; ``write_s``: the driver's time writing part files;
    ``lps``: s_full evaluations computed now; ``stats``: per chunk computed now (its worker's
    wall and CPU time, and pid)."""

    out: Path
    engine: str
    workers: int
    cells: int
    chunks: int
    chunk_size: int
    skipped: int
    ran: int
    seconds: float
    lps: int
    table: Path | None
    startup_s: float = 0.0
    write_s: float = 0.0
    pngs: list[Path] = field(default_factory=list)
    stats: list[ChunkStats] = field(default_factory=list)


def fingerprint(document: dict) -> str:
    """SHA-256 of what decides the numbers (the spec less its max_cells cap)."""
    doc = {k: v for k, v in document.items() if k != "max_cells"}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    """Write to a temp name, then rename: a killed process leaves the old file or the whole new
    one. (No fsync: the sweep survives a killed process, not a lost disk cache; a power cut costs
    at most the parts the kernel had not flushed, and the reader rejects a damaged part.)"""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def write_part(path: Path, data: bytes) -> None:
    _atomic_write(path, data)


def _part(out: Path, chunk: int) -> Path:
    return out / PARTS / f"chunk-{chunk:06d}.parquet"


def finished_chunks(out: Path, n_chunks: int) -> set[int]:
    """Chunks whose part file is on disk and readable (a part is renamed into place whole)."""
    import pyarrow.parquet as pq

    done = set()
    for c in range(n_chunks):
        p = _part(out, c)
        if p.exists():
            try:
                pq.read_metadata(p)
            except Exception:  # noqa: BLE001 - a damaged part is recomputed
                continue
            done.add(c)
    return done


def prepare(sweep: Sweep, out: Path, chunk_size: int | None, workers: int) -> tuple[int, int]:
    """Check or write the manifest; (chunk size, number of chunks). Raises SpecError when ``out``
    holds another sweep, or was chunked differently."""
    from .grid import cell_count

    doc = sweep.document()
    cells = cell_count(sweep)
    mpath = out / MANIFEST
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise SpecError([("--out", f"{mpath} is not a sweep manifest ({exc})")]) from None
        if old.get("fingerprint") != fingerprint(doc):
            raise SpecError([("--out", f"{out} holds the results of a different spec; use another directory")])
        if chunk_size is not None and chunk_size != old["chunk_size"]:
            raise SpecError([("--chunk-size", f"{out} was written with chunk size {old['chunk_size']}; "
                                              "resume with that size or use another directory")])
        return int(old["chunk_size"]), int(old["chunks"])
    size = chunk_size or sweep.spec.chunk_size or max(1, min(64, math.ceil(cells / (4 * max(1, workers)))))
    chunks = math.ceil(cells / size)
    (out / PARTS).mkdir(parents=True, exist_ok=True)
    manifest = {"version": MANIFEST_VERSION, "fingerprint": fingerprint(doc), "cells": cells, "chunk_size": size,
                "chunks": chunks, "columns": column_names(dimensions(sweep)),
                "units": {n: u for n, (_, u) in RESULT_COLUMNS.items()}, "spec": doc}
    _atomic_write(mpath, json.dumps(manifest, indent=1).encode())
    return size, chunks


def _ranges(cells: int, size: int, todo: list[int]) -> list[tuple[int, range]]:
    return [(c, range(c * size, min(cells, (c + 1) * size))) for c in todo]


def _bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, desc="sweep", unit="cell", file=sys.stderr,
                disable=None if enabled else True, dynamic_ncols=True)


def run_sweep(sweep: Sweep, out: Path, *, engine: str = "ray", address: str | None = None,
              workers: int | None = None, chunk_size: int | None = None, progress: bool = True,
              plots: bool = True) -> SweepResult:
    """Run (or resume) ``sweep`` into ``out``; see the module docstring."""
    from .grid import cell_count

    if engine not in ("ray", "local"):
        raise SpecError([("--engine", f"{engine!r}; 'ray' or 'local'")])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cells = cell_count(sweep)
    n_workers = 1 if engine == "local" else (workers or os.cpu_count() or 1)
    size, n_chunks = prepare(sweep, out, chunk_size, n_workers)
    for stale in (out / PARTS).glob(".chunk-*.tmp"):  # a killed run's half-written part
        stale.unlink(missing_ok=True)
    done = finished_chunks(out, n_chunks)
    todo = [c for c in range(n_chunks) if c not in done]
    schema = arrow_schema(sweep)
    doc = sweep.document()
    skipped_cells = sum(len(r) for _, r in _ranges(cells, size, sorted(done)))
    stats: list[ChunkStats] = []
    t0 = time.perf_counter()
    startup = 0.0
    written = [0.0]
    with _bar(cells, skipped_cells, progress) as bar:
        def finished(chunk: int, data: bytes, st: ChunkStats):
            tw = time.perf_counter()
            write_part(_part(out, chunk), data)
            written[0] += time.perf_counter() - tw
            stats.append(st)
            bar.update(st.cells)

        if todo and engine == "local":
            worker = ChunkWorker(doc)
            startup = time.perf_counter() - t0
            for chunk, rng in _ranges(cells, size, todo):
                finished(chunk, *worker.run(chunk, rng))
        elif todo:
            n_workers, startup = _run_ray(doc, _ranges(cells, size, todo), address, workers, finished)
    seconds = time.perf_counter() - t0
    table = combine(out, n_chunks, schema)
    pngs = []
    if plots:
        from .plot import heatmaps
        pngs = heatmaps(sweep, out / TABLE, out)
    return SweepResult(out, engine, n_workers, cells, n_chunks, size, len(done), len(todo), seconds,
                       sum(s.lps for s in stats), table, startup, written[0], pngs, stats)


def _run_ray(doc: dict, work: list[tuple[int, range]], address: str | None, workers: int | None,
             finished) -> tuple[int, float]:
    """Run the chunks on Ray actors, one chunk in flight per actor; returns the actor count and
    the seconds until every actor was built."""
    import ray

    t0 = time.perf_counter()
    started = False
    if not ray.is_initialized():
        kwargs = {"include_dashboard": False, "configure_logging": False, "log_to_driver": False}
        if address:
            ray.init(address=address, **kwargs)
        else:
            # the workers of a local cluster import sweep/ and allocator/ from this checkout
            root = str(Path(__file__).resolve().parent.parent)
            path = os.environ.get("PYTHONPATH", "")
            if root not in path.split(os.pathsep):
                os.environ["PYTHONPATH"] = root + (os.pathsep + path if path else "")
            ray.init(num_cpus=workers or os.cpu_count() or 1, **kwargs)
        started = True
    try:
        n = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        n = min(n, len(work))
        actor_cls = ray.remote(num_cpus=1)(ChunkWorker)
        actors = [actor_cls.remote(doc) for _ in range(n)]
        ray.get([a.ready.remote() for a in actors])
        startup = time.perf_counter() - t0
        queue = list(work)
        pending = {}
        for a in actors:
            if queue:
                chunk, rng = queue.pop(0)
                pending[a.run.remote(chunk, rng)] = (a, chunk)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            actor, chunk = pending.pop(ref)
            try:
                data, st = ray.get(ref)
            except ray.exceptions.RayError as exc:
                raise SweepError(f"chunk {chunk}", f"a worker failed: {exc}") from None
            # on disk before the actor gets more: a kill loses at most the chunk each actor is on
            # (the write is a rename of bytes the actor encoded, so the actor barely waits)
            finished(chunk, data, st)
            if queue:
                nxt, rng = queue.pop(0)
                pending[actor.run.remote(nxt, rng)] = (actor, nxt)
        for a in actors:
            ray.kill(a)
        return n, startup
    finally:
        if started:
            ray.shutdown()


def combine(out: Path, n_chunks: int, schema) -> Path:
    """Concatenate the part files into sweep.parquet, sorted by cell."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tables = [pq.read_table(_part(out, c), schema=schema) for c in range(n_chunks)]
    table = pa.concat_tables(tables).sort_by("cell")
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    _atomic_write(out / TABLE, sink.getvalue().to_pybytes())
    return out / TABLE
