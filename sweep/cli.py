"""``coopload sweep SPEC``: registered by coopload/cli.py when sweep/ is installed."""

from __future__ import annotations

from pathlib import Path

import typer


def sweep(spec: Path = typer.Argument(..., help="Sweep spec, YAML or JSON (see sweep/spec.py)."),
          out: Path = typer.Option(None, "--out", help="Output directory (default: ./<spec name>-sweep). "
                                   "Re-running on it skips the finished chunks."),
          engine: str = typer.Option("ray", "--engine", help="'ray' (default) or 'local' (in process, no Ray)."),
          address: str = typer.Option(None, "--address", help="Address of an existing Ray cluster "
                                      "(default: start one on this machine)."),
          workers: int = typer.Option(None, "--workers", help="Ray actors (default: every CPU of the cluster)."),
          chunk_size: int = typer.Option(None, "--chunk-size", help="Cells per task (default: the spec's, "
                                         "else up to 64)."),
          progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar on stderr."),
          plots: bool = typer.Option(True, "--plots/--no-plots", help="Heatmap PNGs of the 2D slices.")):
    """Map the full-compensation capacity over a grid: Parquet table + heatmaps in --out."""
    from .engine import SweepError, run_sweep
    from .spec import SpecError, load_spec

    def fail(errors):
        for field, message in errors:
            typer.echo(f"error: {field}: {message}", err=True)
        raise typer.Exit(2)

    problems = []
    if engine not in ("ray", "local"):
        problems.append(("--engine", f"{engine!r}; 'ray' or 'local'"))
    if workers is not None and workers < 1:
        problems.append(("--workers", f"{workers}; at least 1"))
    if chunk_size is not None and chunk_size < 1:
        problems.append(("--chunk-size", f"{chunk_size}; at least 1"))
    if address is not None and engine == "local":
        problems.append(("--address", "is for --engine ray"))
    if problems:
        fail(problems)
    try:
        checked = load_spec(spec)
    except SpecError as exc:
        fail(exc.errors)
    out = out or Path(f"{spec.stem}-sweep")
    try:
        r = run_sweep(checked, out, engine=engine, address=address, workers=workers, chunk_size=chunk_size,
                      progress=progress, plots=plots)
    except SpecError as exc:
        fail(exc.errors)
    except SweepError as exc:
        typer.echo(f"error: {exc.where}: {exc.message} (the finished chunks are kept: re-run to resume)", err=True)
        raise typer.Exit(1)
    busy = r.seconds - r.startup_s
    rate = f", {r.lps / busy:.0f} s_full evaluations/s after it" if r.ran and busy > 0 else ""
    typer.echo(f"sweep: {r.cells} cells in {r.chunks} chunks of {r.chunk_size}: skipped {r.skipped} finished "
               f"chunks, computed {r.ran} on {r.engine} ({r.workers} workers) in {r.seconds:.1f} s "
               f"({r.startup_s:.1f} s starting the workers{rate})")
    typer.echo(f"wrote {r.table}" + "".join(f", {p}" for p in r.pngs))


def register(app: typer.Typer) -> None:
    app.command(name="sweep")(sweep)
