"""``coopload sweep SPEC``: registered by coopload/cli/main.py when coopload/sweep/ is installed."""

from __future__ import annotations

from pathlib import Path

import typer

#: most error lines printed for one spec (a huge bad list would print one per element)
MAX_ERROR_LINES = 20
MAX_WORKERS = 10_000


def sweep(*, spec: Path = typer.Argument(..., help="Sweep spec, YAML or JSON (see coopload/sweep/schema.py)."),
          out: Path = typer.Option(None, "--out", help="Output directory (default: ./<spec name>-sweep). "
                                   "Re-running on it skips the finished chunks."),
          engine: str = typer.Option("ray", "--engine", help="'ray' (default) or 'local' (in process, no Ray)."),
          address: str = typer.Option(None, "--address", help="Address of an existing Ray cluster "
                                      "(default: start one on this machine)."),
          workers: int = typer.Option(None, "--workers", help="Ray actors (default: every CPU of the cluster)."),
          chunk_size: int = typer.Option(None, "--chunk-size", help="Cells per task (default: the spec's, "
                                         "else up to 64)."),
          progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar on stderr."),
          plots: bool = typer.Option(True, "--plots/--no-plots", help="Heatmap PNGs of the 2D slices."),
          max_cells: int = typer.Option(None, "--max-cells", help="Refuse a grid with more cells (default "
                                        "100000, at most 1000000; a spec's max_cells can only lower it)."),
          allow_outside: bool = typer.Option(False, "--allow-outside", help="Let the spec's request name a file "
                                             "outside the spec's directory (still a regular file under the "
                                             "size cap).")):
    """Map the full-compensation capacity over a grid: Parquet table + heatmaps in --out."""
    from coopload.cli.input import shown

    from coopload.sweep.engine import SweepError, run_sweep
    from coopload.sweep.spec import DEFAULT_MAX_CELLS, SpecError, load_spec

    problems = _option_problems(engine, address, workers, chunk_size, max_cells)
    if problems:
        _fail(problems)
    try:
        checked = load_spec(spec, allow_outside=allow_outside, max_cells=max_cells or DEFAULT_MAX_CELLS)
    except SpecError as exc:
        _fail(exc.errors)
    out = out or Path(f"{spec.stem}-sweep")
    try:
        r = run_sweep(checked, out, engine=engine, address=address, workers=workers, chunk_size=chunk_size,
                      progress=progress, plots=plots)
    except SpecError as exc:
        _fail(exc.errors)
    except SweepError as exc:
        typer.echo(f"error: {exc.where}: {exc.message} (the finished chunks are kept: re-run to resume)", err=True)
        raise typer.Exit(1)
    except OSError as exc:  # a full disk, a file put in the way: said in one line, the parts kept
        typer.echo(f"error: --out: {shown(exc.filename or out)}: {exc.strerror or exc} (the finished chunks are "
                   "kept: re-run to resume)", err=True)
        raise typer.Exit(1)
    busy = r.seconds - r.startup_s
    rate = f", {r.lps / busy:.0f} s_full evaluations/s after it" if r.ran and busy > 0 else ""
    typer.echo(f"sweep: {r.cells} cells in {r.chunks} chunks of {r.chunk_size}: skipped {r.skipped} finished "
               f"chunks, computed {r.ran} on {r.engine} ({r.workers} workers) in {r.seconds:.1f} s "
               f"({r.startup_s:.1f} s starting the workers{rate})")
    typer.echo(f"wrote {r.table}" + "".join(f", {p}" for p in r.pngs))


def _fail(errors):
    for field, message in errors[:MAX_ERROR_LINES]:
        typer.echo(f"error: {field}: {message}", err=True)
    if len(errors) > MAX_ERROR_LINES:
        typer.echo(f"error: (spec): {len(errors) - MAX_ERROR_LINES} more problems not shown", err=True)
    raise typer.Exit(2)


def _option_problems(engine: str, address, workers, chunk_size, max_cells) -> list[tuple[str, str]]:
    """(option, problem) for every option out of range, in the order the options are listed."""
    from coopload.sweep.spec import MAX_CELLS

    problems = []
    if engine not in ("ray", "local"):
        problems.append(("--engine", f"{engine!r}; 'ray' or 'local'"))
    if workers is not None and not 1 <= workers <= MAX_WORKERS:
        problems.append(("--workers", f"{workers}; from 1 to {MAX_WORKERS}"))
    if chunk_size is not None and not 1 <= chunk_size <= MAX_CELLS:
        problems.append(("--chunk-size", f"{chunk_size}; from 1 to {MAX_CELLS}"))
    if max_cells is not None and not 1 <= max_cells <= MAX_CELLS:
        problems.append(("--max-cells", f"{max_cells}; from 1 to {MAX_CELLS}"))
    if address is not None and engine == "local":
        problems.append(("--address", "is for --engine ray"))
    return problems


def register(app: typer.Typer) -> None:
    app.command(name="sweep")(sweep)
