"""``coopload serve``: the HTTP service under uvicorn (registered by coopload/cli/main.py).

Workers always run under uvicorn's process supervisor, even with ``--workers 1``,
and nothing one request does stalls the service for long:

- ``--worker-timeout``: a worker whose request has been working for longer is killed
  (by its own watchdog thread, ``coopload/http/server.py``, or by the supervisor, which pings
  each worker every half second, when the request holds the GIL) and the supervisor
  starts a new one; that worker's open connections drop.
- expensive requests (capacity, robot registration, allocations with a long time limit) run on
  ``--expensive-threads`` threads per worker behind a queue of ``--expensive-queue``; a full queue
  answers 503 with Retry-After (``coopload/http/admission.py``);
- per worker at most ``--max-connections`` HTTP connections (503 beyond), ``--max-client-connections``
  from one client address (429 beyond) and ``--max-body-in-flight`` bytes of request bodies over
  64 KiB (503 beyond, the body unread);
- request heads over 16 KiB get 431; a head not complete within ``--header-timeout``
  gets 408 and the connection closes; a body not complete within ``--body-timeout``
  of its head closes it; an idle keep-alive connection closes after
  ``--keep-alive-timeout``.
"""

from __future__ import annotations

import enum
import ipaddress
import os
import sys

import typer

from coopload import settings

from coopload.http.admission import MAX_BODY_IN_FLIGHT, MAX_CLIENT_CONNECTIONS, MAX_CONNECTIONS
from coopload.http.security import (
    BODY_TIMEOUT,
    HEADER_TIMEOUT,
    KEEP_ALIVE_TIMEOUT,
    MAX_FRAME,
    MAX_HEAD,
    MAX_SESSIONS_PER_CLIENT,
    TOKEN_ENV,
    WORKER_TIMEOUT_ENV,
    set_edge_settings,
    token_from_env,
)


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
    """Run uvicorn's supervisor over ``config.workers`` worker processes. The workers are
    spawned: their watchdog reads the timeout from the environment they inherit."""
    from coopload.http.server import Supervisor

    os.environ[WORKER_TIMEOUT_ENV] = f"{config.timeout_worker_healthcheck:g}"
    os.environ[settings.EXPENSIVE_THREADS] = str(config.coopload_expensive_threads)
    os.environ[settings.EXPENSIVE_QUEUE] = str(config.coopload_expensive_queue)
    Supervisor(config, sockets=[config.bind_socket()]).run()


#: ``--session-transport``: the uvicorn WebSocket protocol each choice runs.
SESSION_TRANSPORTS = {"callback": "coopload.http.server:SessionWebSocketProtocol", "asgi": "websockets-sansio"}


def make_config(host: str = "127.0.0.1", port: int = 8000, workers: int = 1, worker_timeout: float = 10,
                header_timeout: float = HEADER_TIMEOUT, body_timeout: float = BODY_TIMEOUT,
                keep_alive_timeout: float = KEEP_ALIVE_TIMEOUT, access_log: bool = False,
                log_level: str = "warning", session_transport: str = "callback", *,
                max_connections: int = MAX_CONNECTIONS, max_client_connections: int = MAX_CLIENT_CONNECTIONS,
                max_body_in_flight: int = MAX_BODY_IN_FLIGHT, expensive_threads: int | None = None,
                expensive_queue: int | None = None):
    """The uvicorn Config of ``coopload serve``; the protocol (coopload/http/server.py) reads its
    settings from it in each worker. ``session_transport``: 'callback' (sessions stepped in the
    WebSocket read callback, coopload/http/server.py) or 'asgi' (uvicorn's own WebSocket protocol and the
    ASGI route: the comparison ``coopload bench stream`` makes)."""
    import uvicorn

    config = uvicorn.Config("coopload.http.server:create_app", factory=True, host=host, port=port, workers=workers,
                            http="coopload.http.server:BoundedHttpToolsProtocol", ws=SESSION_TRANSPORTS[session_transport],
                            log_level=log_level,
                            access_log=access_log, server_header=False, proxy_headers=False,
                            timeout_graceful_shutdown=5, timeout_keep_alive=keep_alive_timeout,
                            timeout_worker_healthcheck=worker_timeout,
                            # WebSocket /v1/sessions: frames capped by the protocol (1009), no deflate
                            ws_max_size=MAX_FRAME, ws_per_message_deflate=False)
    config.coopload_max_head = MAX_HEAD
    config.coopload_header_timeout = float(header_timeout)
    config.coopload_body_timeout = float(body_timeout)
    config.coopload_max_connections = int(max_connections)
    config.coopload_max_client_connections = int(max_client_connections)
    config.coopload_max_body_in_flight = int(max_body_in_flight)
    config.coopload_expensive_threads = _default(expensive_threads, settings.EXPENSIVE_THREADS)
    config.coopload_expensive_queue = _default(expensive_queue, settings.EXPENSIVE_QUEUE)
    return config


def _default(value, name: str):
    return settings.SETTINGS[name].default if value is None else value


def _robot_store(data_dir: str | None, database_url: str | None) -> None:
    """The workers inherit the store's location through the environment (coopload/robots/store.py)."""
    from coopload.robots import store as registry

    if data_dir:
        os.environ[registry.DATA_DIR_ENV] = os.path.abspath(data_dir)
        os.environ.pop(registry.DATABASE_URL_ENV, None)
    if database_url:
        os.environ[registry.DATABASE_URL_ENV] = database_url
    try:  # made here once, so a bad location fails before any worker starts
        registry.RobotStore(registry.database_url()).dispose()
    except Exception as exc:  # noqa: BLE001
        typer.echo(f"error: {'--database-url' if database_url else '--data-dir'}: cannot open the robot store: "
                   f"{exc}", err=True)
        raise typer.Exit(2)


def check_settings() -> None:
    """Every COOPLOAD_* setting valid, or one line naming the bad one and exit 2."""
    try:
        settings.check()
    except settings.SettingError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


SessionTransport = enum.Enum("SessionTransport", {name: name for name in SESSION_TRANSPORTS}, type=str)
LogLevel = enum.Enum("LogLevel", {name: name for name in ("critical", "error", "warning", "info", "debug", "trace")},
                     type=str)


def register(app: typer.Typer) -> None:
    @app.command()
    def serve(
        host: str = typer.Option("127.0.0.1", help="Address to bind (loopback by default)."),
        port: int = typer.Option(8000, min=1, max=65535, help="TCP port."),
        workers: int = typer.Option(1, min=1, max=64, help="Worker processes."),
        worker_timeout: float = typer.Option(10, min=0.1, help="Kill and replace a worker whose request has "
                                             "been working (not waiting on its client) for this many "
                                             "seconds, or that stops answering the supervisor's ping."),
        header_timeout: float = typer.Option(HEADER_TIMEOUT, min=0.1, help="Seconds a connection has to send "
                                             "a complete request head (request line and headers, at most "
                                             f"{MAX_HEAD // 1024} KiB): 408 and closed after."),
        body_timeout: float = typer.Option(BODY_TIMEOUT, min=0.1, help="Seconds a request body has to arrive "
                                           "after its head: closed after."),
        keep_alive_timeout: float = typer.Option(KEEP_ALIVE_TIMEOUT, min=0.1, help="Close a keep-alive "
                                                 "connection idle for this many seconds."),
        access_log: bool = typer.Option(False, help="Log every request (costs latency)."),
        log_level: LogLevel = typer.Option("warning", help="uvicorn log level."),
        data_dir: str = typer.Option(None, "--data-dir", help="Data directory of the robot registry (default: "
                                     "COOPLOAD_DATA_DIR, else ~/.local/share/coopload): <data dir>/robots.db."),
        database_url: str = typer.Option(None, "--database-url", help="SQLAlchemy URL of the robot registry "
                                         "(overrides --data-dir; e.g. a server database shared by replicas)."),
        session_transport: SessionTransport = typer.Option(
            "callback", help="How WebSocket /v1/sessions is served: 'callback' steps each session in the "
            "socket's read callback (the fast path); 'asgi' through uvicorn's own WebSocket protocol and the "
            "ASGI route (for comparison)."),
        max_connections: int = typer.Option(MAX_CONNECTIONS, min=0, help="HTTP connections one worker keeps "
                                            "open; more are answered 503 and closed (0: no cap)."),
        max_client_connections: int = typer.Option(MAX_CLIENT_CONNECTIONS, min=0, help="Of them, from one client "
                                                   "address; more are answered 429 and closed (0: no cap)."),
        max_body_in_flight: int = typer.Option(MAX_BODY_IN_FLIGHT, min=0, help="Bytes of request bodies over "
                                               "64 KiB one worker receives or serves at once; a body that would go "
                                               "over is answered 503 unread (0: no cap)."),
        expensive_threads: int = typer.Option(settings.SETTINGS[settings.EXPENSIVE_THREADS].default, min=1, max=64,
                                              help="Threads per worker for expensive requests (capacity, robot "
                                              "registration, allocations with a time limit over 20 ms)."),
        expensive_queue: int = typer.Option(settings.SETTINGS[settings.EXPENSIVE_QUEUE].default, min=0, max=10000,
                                            help="Expensive requests that may wait per worker; more are answered "
                                            "503 with Retry-After."),
        allowed_origin: list[str] = typer.Option([], "--allowed-origin", help="Origin (scheme://host[:port]) "
                                                 "whose pages may open sessions, besides the service's own "
                                                 "(repeatable; '*': any). Default: COOPLOAD_ALLOWED_ORIGINS."),
        allowed_host: list[str] = typer.Option([], "--allowed-host", help="Host name the service answers to "
                                               "besides loopback names (repeatable; '*': any). Default: "
                                               "COOPLOAD_ALLOWED_HOSTS."),
        max_sessions_per_client: int = typer.Option(None, min=1, help="Sessions one client address may hold "
                                                    f"per worker (default: COOPLOAD_MAX_SESSIONS_PER_CLIENT, "
                                                    f"else {MAX_SESSIONS_PER_CLIENT})."),
    ):
        """Start the HTTP service (FastAPI + uvicorn); OpenAPI docs at /docs."""
        check_settings()
        token = token_from_env()
        try:  # into the environment the workers inherit, checked before any worker starts
            set_edge_settings(allowed_origin, allowed_host, max_sessions_per_client)
        except ValueError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2)
        _robot_store(data_dir, database_url)
        if not _is_loopback(host) and token is None:
            typer.echo(f"warning: binding {host} without {TOKEN_ENV}: anyone who can reach it may call it",
                       err=True)
        base = _url(host, port)
        config = make_config(host, port, workers, worker_timeout, header_timeout, body_timeout,
                             keep_alive_timeout, access_log, log_level.value, session_transport.value,
                             max_connections=max_connections, max_client_connections=max_client_connections,
                             max_body_in_flight=max_body_in_flight, expensive_threads=expensive_threads,
                             expensive_queue=expensive_queue)
        typer.echo(f"coopload service on {base} (compare page: {base}/; docs: {base}/docs; auth: "
                   f"{'bearer token' if token else 'none'}; workers: {workers})")
        sys.stdout.flush()
        run_server(config)
