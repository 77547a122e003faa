"""``coopload serve``: the HTTP service under uvicorn (registered by coopload/cli.py).

Workers always run under uvicorn's process supervisor, even with ``--workers 1``:
it pings each worker every half second and kills and restarts one that does not
answer within ``--worker-timeout`` seconds. A backend that holds the GIL in a
runaway solve (see the README's API section) therefore costs at most that long,
and never leaves the service without a worker.
"""

from __future__ import annotations

import ipaddress
import sys

import typer

from .security import TOKEN_ENV, token_from_env


def _url(host: str, port: int) -> str:
    shown = "127.0.0.1" if host in ("0.0.0.0", "") else "::1" if host == "::" else host
    if ":" in shown:
        shown = f"[{shown}]"
    return f"http://{shown}:{port}"


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def run_server(config) -> None:
    """Run uvicorn's supervisor over ``config.workers`` worker processes."""
    from uvicorn.supervisors import Multiprocess

    Multiprocess(config, sockets=[config.bind_socket()]).run()


def register(app: typer.Typer) -> None:
    @app.command()
    def serve(
        host: str = typer.Option("127.0.0.1", help="Address to bind (loopback by default)."),
        port: int = typer.Option(8000, min=1, max=65535, help="TCP port."),
        workers: int = typer.Option(1, min=1, max=64, help="Worker processes."),
        worker_timeout: int = typer.Option(10, min=1, help="Restart a worker that stops answering for this "
                                           "many seconds."),
        access_log: bool = typer.Option(False, help="Log every request (costs latency)."),
        log_level: str = typer.Option("warning", help="uvicorn log level."),
    ):
        """Start the HTTP service (FastAPI + uvicorn); OpenAPI docs at /docs."""
        import uvicorn

        token = token_from_env()
        if not _is_loopback(host) and token is None:
            typer.echo(f"warning: binding {host} without {TOKEN_ENV}: anyone who can reach it may call it",
                       err=True)
        base = _url(host, port)
        config = uvicorn.Config("api.app:create_app", factory=True, host=host, port=port, workers=workers,
                                log_level=log_level, access_log=access_log, server_header=False,
                                proxy_headers=False, timeout_graceful_shutdown=5,
                                timeout_worker_healthcheck=worker_timeout)
        typer.echo(f"coopload service on {base} (docs: {base}/docs; auth: "
                   f"{'bearer token' if token else 'none'}; workers: {workers})")
        sys.stdout.flush()
        run_server(config)
