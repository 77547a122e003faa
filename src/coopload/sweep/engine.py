"""Run a sweep's chunks on Ray (default) or in process, resumably.

Output directory layout:
  manifest.json               the spec (request inline), its fingerprint, cells, chunk size, columns
  parts/chunk-NNNNNN.parquet  one finished chunk each, written to a temp name and renamed (atomic)
  sweep.parquet               every cell, sorted by cell, once all chunks are done
  heatmap_*.png               2D slices (coopload.sweep.plot)

A re-run on the same directory with the same spec skips every chunk whose part file exists;
each Ray worker has one chunk in flight, so a killed sweep loses at most one chunk per worker.
Both engines run the same ChunkWorker code on the same chunks, so their numbers are identical.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import stat
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from coopload.documents import MAX_INPUT_BYTES, InputError, decode, parse_json, read_bytes, shown

from coopload.sweep.cells import RESULT_COLUMNS, ChunkStats, ChunkWorker, arrow_schema, column_names
from coopload.sweep.dimensions import dimensions
from coopload.sweep.schema import SpecError, Sweep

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


_NOFOLLOW = os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
#: largest manifest read back (it holds the spec, whose file is at most MAX_INPUT_BYTES)
MAX_MANIFEST_BYTES = 16 * MAX_INPUT_BYTES


class OutDir:
    """OUT and OUT/parts as open directories: every file in them is opened relative to these
    descriptors with O_NOFOLLOW, so a symbolic link put there (OUT/parts itself, a part, a temp
    name, sweep.parquet) is refused or replaced, never followed. OUT itself is the user's path."""

    def __init__(self, out: Path):
        self.path = Path(out)
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self.fd = os.open(self.path, os.O_RDONLY | os.O_DIRECTORY | getattr(os, "O_CLOEXEC", 0))
        except OSError as exc:
            raise SpecError([("--out", f"{shown(self.path)}: cannot use it as the output directory: "
                                       f"{exc.strerror or exc}")]) from None
        self.parts = None

    def open_parts(self) -> None:
        try:
            os.mkdir(PARTS, dir_fd=self.fd)
        except FileExistsError:
            pass
        try:
            self.parts = os.open(PARTS, os.O_RDONLY | os.O_DIRECTORY | _NOFOLLOW, dir_fd=self.fd)
        except OSError as exc:
            why = exc.strerror
            if exc.errno in (errno.ELOOP, errno.ENOTDIR):  # Linux says ENOTDIR for a link to a directory
                link = stat.S_ISLNK(os.stat(PARTS, dir_fd=self.fd, follow_symlinks=False).st_mode)
                why = "a symbolic link (not followed)" if link else "not a directory"
            raise SpecError([("--out", f"{shown(self.path / PARTS)}: {why}; remove it or use another "
                                       "directory")]) from None

    def close(self) -> None:
        for fd in (self.fd, self.parts):
            if fd is not None:
                os.close(fd)
        self.fd = self.parts = None

    def write(self, name: str, data: bytes, parts: bool = False) -> None:
        """Write to a temp name (created new, never through a link), then rename over ``name``: a
        killed process leaves the old file or the whole new one. (No fsync: the sweep survives a
        killed process, not a lost disk cache; a power cut costs at most the parts the kernel had
        not flushed, and the reader rejects a damaged part.)"""
        if os.sep in name or name.startswith("."):
            raise ValueError(f"not a plain file name: {name!r}")
        d = self.parts if parts else self.fd
        tmp = f".{name}.{os.getpid()}.tmp"
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW
        try:
            fd = os.open(tmp, flags, 0o644, dir_fd=d)
        except FileExistsError:  # a dead process's temp file (or a link planted at the name)
            os.unlink(tmp, dir_fd=d)
            fd = os.open(tmp, flags, 0o644, dir_fd=d)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, name, src_dir_fd=d, dst_dir_fd=d)

    def read_part(self, chunk: int):
        """The part file of ``chunk`` opened for reading, or None when it is not a regular file."""
        try:
            fd = os.open(_part(chunk), os.O_RDONLY | os.O_NONBLOCK | _NOFOLLOW, dir_fd=self.parts)
        except OSError:
            return None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            return None
        return os.fdopen(fd, "rb")

    def clear_temps(self) -> None:
        """A killed run's half-written parts (unlinking a name never follows it)."""
        for name in os.listdir(self.parts):
            if name.startswith(".chunk-") and name.endswith(".tmp"):
                os.unlink(name, dir_fd=self.parts)


def _part(chunk: int) -> str:
    return f"chunk-{chunk:06d}.parquet"


def finished_chunks(out: OutDir, n_chunks: int) -> set[int]:
    """Chunks whose part file is a regular file and readable (a part is renamed into place whole)."""
    import pyarrow.parquet as pq

    done = set()
    for c in range(n_chunks):
        f = out.read_part(c)
        if f is None:
            continue
        with f:
            try:
                pq.read_metadata(f)
            except Exception:  # noqa: BLE001 - a damaged part is recomputed
                continue
        done.add(c)
    return done


def _old_manifest(out: OutDir) -> dict | None:
    try:
        os.stat(MANIFEST, dir_fd=out.fd, follow_symlinks=False)
    except FileNotFoundError:
        return None
    try:
        old = parse_json(decode(read_bytes(MANIFEST, MAX_MANIFEST_BYTES, under=out.path), MANIFEST), MANIFEST)
    except InputError as exc:
        raise SpecError([("--out", f"{shown(out.path / MANIFEST)} is not a sweep manifest ({exc.problem})")]) from None
    if not (isinstance(old, dict) and isinstance(old.get("chunk_size"), int) and isinstance(old.get("chunks"), int)):
        raise SpecError([("--out", f"{shown(out.path / MANIFEST)} is not a sweep manifest")])
    return old


def prepare(sweep: Sweep, out: OutDir, chunk_size: int | None, workers: int) -> tuple[int, int]:
    """Check or write the manifest; (chunk size, number of chunks). Raises SpecError when ``out``
    holds another sweep, or was chunked differently."""
    from coopload.sweep.dimensions import cell_count

    doc = sweep.document()
    cells = cell_count(sweep)
    old = _old_manifest(out)
    if old is not None:
        if old.get("fingerprint") != fingerprint(doc):
            raise SpecError([("--out", f"{shown(out.path)} holds the results of a different spec; use another "
                                       "directory")])
        if old["chunk_size"] < 1 or old["chunks"] != math.ceil(cells / old["chunk_size"]):  # edited by hand
            raise SpecError([("--out", f"{shown(out.path / MANIFEST)}: its chunking does not fit this spec's "
                                       f"{cells} cells; use another directory")])
        if chunk_size is not None and chunk_size != old["chunk_size"]:
            raise SpecError([("--chunk-size", f"{shown(out.path)} was written with chunk size {old['chunk_size']}; "
                                              "resume with that size or use another directory")])
        out.open_parts()
        return int(old["chunk_size"]), int(old["chunks"])
    size = chunk_size or sweep.spec.chunk_size or max(1, min(64, math.ceil(cells / (4 * max(1, workers)))))
    chunks = math.ceil(cells / size)
    out.open_parts()
    manifest = {"version": MANIFEST_VERSION, "fingerprint": fingerprint(doc), "cells": cells, "chunk_size": size,
                "chunks": chunks, "columns": column_names(dimensions(sweep)),
                "units": {n: u for n, (_, u) in RESULT_COLUMNS.items()}, "spec": doc}
    out.write(MANIFEST, json.dumps(manifest, indent=1).encode())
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

    if engine not in ("ray", "local"):
        raise SpecError([("--engine", f"{engine!r}; 'ray' or 'local'")])
    out_dir = OutDir(out)
    try:
        return _run(sweep, out_dir, engine, address, workers, chunk_size, progress, plots)
    finally:
        out_dir.close()


def _run(sweep: Sweep, out: OutDir, engine: str, address: str | None, workers: int | None,
         chunk_size: int | None, progress: bool, plots: bool) -> SweepResult:
    from coopload.sweep.dimensions import cell_count

    cells = cell_count(sweep)
    n_workers = 1 if engine == "local" else (workers or os.cpu_count() or 1)
    size, n_chunks = prepare(sweep, out, chunk_size, n_workers)
    out.clear_temps()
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
            out.write(_part(chunk), data, parts=True)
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
        from coopload.sweep.plot import heatmaps
        pngs = heatmaps(sweep, table, out)
    return SweepResult(out.path, engine, n_workers, cells, n_chunks, size, len(done), len(todo), seconds,
                       sum(s.lps for s in stats), out.path / TABLE, startup, written[0], pngs, stats)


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
            # the workers of a local cluster import coopload/sweep/ and coopload/core/ from this checkout
            root = str(Path(__file__).resolve().parents[2])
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


def combine(out: OutDir, n_chunks: int, schema):
    """Concatenate the part files into sweep.parquet, sorted by cell; the table."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tables = []
    for c in range(n_chunks):
        f = out.read_part(c)
        if f is None:
            raise SweepError(f"chunk {c}", f"{shown(out.path / PARTS / _part(c))} is gone or not a regular file")
        with f:
            tables.append(pq.read_table(f, schema=schema))
    table = pa.concat_tables(tables).sort_by("cell")
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    out.write(TABLE, sink.getvalue().to_pybytes())
    return table
