"""The ``coopload`` command. Subcommands of coopload/sim/, coopload/http/ and benchmarks/ are
registered when those packages are installed; coopload/core/ never imports them."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import typer
from pydantic import ValidationError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Load distribution for cooperative manipulation (SI units, world axes).")


@app.command()
def allocate(source: str = typer.Argument(..., help="Request JSON file, or - for stdin. One request "
                                          "object or a JSON list of them.")):
    """Allocate one request (or a list) and print the response(s) as JSON."""
    from coopload.service.errors import format_validation_error
    from coopload.service.schemas.allocation import AllocationRequest
    from coopload.service.allocate import RequestError, allocate as run

    from coopload.cli.input import read_json

    data = read_json(source)
    batch = isinstance(data, list)
    items = data if batch else [data]
    if not items:
        typer.echo("error: (request): an empty list holds no request", err=True)
        raise typer.Exit(2)
    errors, requests = [], []
    for i, item in enumerate(items):
        try:
            requests.append(AllocationRequest.model_validate(item))
        except ValidationError as exc:
            errors += format_validation_error(exc, prefix=str(i) if batch else "")
    if errors:
        for e in errors:
            typer.echo(f"error: {e['field']}: {e['message']}", err=True)
        raise typer.Exit(2)
    responses = []
    for i, req in enumerate(requests):
        try:
            responses.append(run(req).model_dump(mode="json"))
        except RequestError as exc:
            typer.echo(f"error: {f'{i}.' if batch else ''}{exc.field}: {exc.message}", err=True)
            raise typer.Exit(2)
    json.dump(responses if batch else responses[0], sys.stdout, indent=2)
    sys.stdout.write("\n")


@app.command()
def solvers():
    """List the QP backends, their versions and stated accuracy, and whether the
    allocator's per-tick arithmetic runs compiled."""
    from coopload.core.native import kernel_file, kernel_state
    from coopload.core.solvers import solver_info

    for s in solver_info():
        state = f"{s['package']} {s['version']}, tol {s['tolerance']:.0e}" if s["available"] \
            else f"unavailable: {s['error']}"
        typer.echo(f"{s['name']:<10} {state}")
    kernel = kernel_state()
    if kernel == "compiled":
        kernel = f"compiled ({kernel_file()})"
    typer.echo(f"{'hot path':<10} {kernel}")


def _find_benchmarks() -> None:
    """benchmarks/ stays in the repository, not in the package: from a checkout (an editable
    install), ``coopload bench`` finds it beside src/."""
    root = Path(__file__).resolve().parents[3]
    if (root / "benchmarks" / "cli.py").is_file() and str(root) not in sys.path:
        sys.path.append(str(root))


_find_benchmarks()
for _module in ("coopload.cli.simulate", "coopload.cli.serve", "benchmarks.cli", "coopload.cli.sweep", "coopload.cli.capacity",
                "coopload.cli.robots", "coopload.cli.place", "coopload.cli.replay"):
    try:
        importlib.import_module(_module).register(app)
    except ModuleNotFoundError as _exc:
        if _exc.name not in (_module, _module.split(".")[0]):
            print(f"warning: {_module} commands unavailable: {_exc}", file=sys.stderr)
    except Exception as _exc:  # noqa: BLE001 - a broken plugin must not take 'allocate' down
        print(f"warning: {_module} commands unavailable: {_exc}", file=sys.stderr)


# top-level module -> the extra that installs it (pyproject.toml), for a command run without it
EXTRAS = {"fastapi": "api", "fastapi_offline": "api", "starlette": "api", "uvicorn": "api", "httptools": "api",
          "uvloop": "api", "mujoco": "sim", "matplotlib": "sim,bench", "tqdm": "sim,bench", "httpx": "bench",
          "ray": "sweep", "pyarrow": "sweep", "yaml": "sweep", "pink": "place",
          "mcap": "record", "mcap_ros2": "record"}  # coopload replay, simulate --record, "record": true


def main():
    from coopload import settings

    try:  # every COOPLOAD_* setting, before any command runs
        settings.check()
    except settings.SettingError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    try:
        app()
    except ModuleNotFoundError as exc:
        extra = EXTRAS.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        print(f"error: {exc}: this command needs an optional part of coopload; "
              f"install it with: pip install 'coopload[{extra}]'", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
