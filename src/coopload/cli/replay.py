"""``coopload replay FILE.mcap``: a recorded session re-run offline (coopload/streaming/replay.py)."""

from __future__ import annotations

import json
import os

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def replay(
        *,
        file: str = typer.Argument(..., help="A session's record (.mcap): \"record\": true at the open, "
                                   "record_session in process, or coopload simulate --session --record."),
        method: str = typer.Option(None, "--method", help="qp | analytic (default: the recorded session's)."),
        solver: str = typer.Option(None, "--solver", help="QP backend (default: the recorded session's)."),
        out: str = typer.Option(None, "--out", help="The comparison figure (.png; default: FILE's name with "
                                "-replay.png, beside it)."),
        tol: float = typer.Option(1e-9, "--tol", help="A tick differs when alpha or a commanded wrench "
                                  "component moves by more than this [-, N, N*m], or its status changes."),
        as_json: bool = typer.Option(False, "--json", help="Also print the summary as one JSON line."),
    ):
        """Re-run a recorded session offline and say where the answers differ from the recorded ones."""
        from coopload.streaming import record as records
        from coopload.streaming import replay as rp
        from coopload.streaming.session import SessionError

        if not os.path.isfile(file):
            _fail(f"FILE: {file}: no such file")
        if method is not None and method not in ("qp", "analytic"):
            _fail(f"--method: {method!r}: use qp or analytic")
        if not tol >= 0:
            _fail("--tol: must be a number >= 0")
        try:
            comparison = rp.replay(records.read(file), method, solver, tol)
        except records.RecordError as exc:
            _fail(f"FILE: {exc}")
        except SessionError as exc:
            field = {"solver": "--solver", "method": "--method"}.get(exc.field, f"the recorded open: {exc.field}")
            _fail(f"{field}: {exc.message}")
        for line in comparison.lines():
            typer.echo(line)
        path = out or os.path.splitext(file)[0] + "-replay.png"
        try:
            rp.figure(comparison, path)
        except OSError as exc:
            _fail(f"--out: {path}: {exc.strerror or exc}")
        typer.echo(f"wrote {path}")
        if as_json:
            typer.echo(json.dumps(comparison.to_dict() | {"figure": path}))


def _fail(message: str):
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)
