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

import ipaddress
import logging
import os
import shutil
import sys
import tempfile

import click
import typer

from coopload import settings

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
    hand_to_workers(config)
    os.environ[settings.WORKER_TIMEOUT] = f"{config.timeout_worker_healthcheck:g}"
    os.environ[settings.EXPENSIVE_THREADS] = str(config.coopload_expensive_threads)
    os.environ[settings.EXPENSIVE_QUEUE] = str(config.coopload_expensive_queue)
    # prometheus-client's multiprocess mode: a private directory for this run, set before any process
    # of the service imports prometheus-client (it reads the variable at import), removed at exit
    run_dir = tempfile.mkdtemp(prefix="coopload-metrics-")
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = run_dir
    try:
        _metrics_apart(config.host)
        from coopload.http.server import Supervisor

        Supervisor(config, sockets=[config.bind_socket()]).run()
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def _metrics_apart(host: str) -> None:
    """GET /metrics on COOPLOAD_METRICS_PORT (if set), served by this process, the supervisor."""
    port = settings.get(settings.METRICS_PORT)
    if not port:
        return
    from coopload.http import metrics, readiness

    try:
        metrics.serve_apart(host, port, readiness.count_robots)
    except OSError as exc:
        _fail(f"{settings.METRICS_PORT} (--metrics-port): cannot listen on {host}:{port}: {exc.strerror or exc}")


def hand_to_workers(config) -> None:
    """The resolved settings into the environment the spawned workers inherit (None: removed)."""
    for name, value in getattr(config, "coopload_environment", {}).items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value


def make_config(host: str = "127.0.0.1", port: int = 8000, workers: int = 1, worker_timeout: float = 10,
                header_timeout: float | None = None, body_timeout: float | None = None,
                keep_alive_timeout: float | None = None, access_log: bool = False,
                log_level: str = "warning", session_transport: str = "callback", *, log_format: str = "text",
                max_connections: int | None = None, max_client_connections: int | None = None,
                max_body_in_flight: int | None = None, expensive_threads: int | None = None,
                expensive_queue: int | None = None, graceful_timeout: float | None = None,
                forwarded_allow_ips: tuple[str, ...] = ()):
    """The uvicorn Config of ``coopload serve``; the protocol (coopload/http/server.py) reads its
    settings from it in each worker. ``session_transport``: 'callback' (sessions stepped in the
    WebSocket read callback, coopload/http/server.py) or 'asgi' (uvicorn's own WebSocket protocol and the
    ASGI route: the comparison ``coopload bench stream`` makes). None: the default of ``Settings``
    (coopload/http/settings.py)."""
    import uvicorn

    from coopload.http.logs import log_config
    from coopload.http.security import MAX_FRAME, MAX_HEAD
    from coopload.http.settings import SESSION_TRANSPORTS, Settings

    def default(value, name):
        return Settings.model_fields[name].default if value is None else value

    config = uvicorn.Config("coopload.http.server:create_app", factory=True, host=host, port=port, workers=workers,
                            http="coopload.http.server:BoundedHttpToolsProtocol", ws=SESSION_TRANSPORTS[session_transport],
                            log_level=log_level, log_config=log_config(log_format, log_level, bool(access_log)),
                            access_log=access_log, server_header=False,
                            # X-Forwarded-For/-Proto only from the proxies named (uvicorn's middleware)
                            proxy_headers=bool(forwarded_allow_ips),
                            forwarded_allow_ips=list(forwarded_allow_ips) or None,
                            timeout_graceful_shutdown=default(graceful_timeout, "graceful_timeout"),
                            timeout_keep_alive=default(keep_alive_timeout, "keep_alive_timeout"),
                            timeout_worker_healthcheck=worker_timeout,
                            # WebSocket /v1/sessions: frames capped by the protocol (1009), no deflate
                            ws_max_size=MAX_FRAME, ws_per_message_deflate=False)
    config.coopload_max_head = MAX_HEAD
    config.coopload_header_timeout = float(default(header_timeout, "header_timeout"))
    config.coopload_body_timeout = float(default(body_timeout, "body_timeout"))
    config.coopload_max_connections = int(default(max_connections, "max_connections"))
    config.coopload_max_client_connections = int(default(max_client_connections, "max_client_connections"))
    config.coopload_max_body_in_flight = int(default(max_body_in_flight, "max_body_in_flight"))
    config.coopload_expensive_threads = default(expensive_threads, "expensive_threads")
    config.coopload_expensive_queue = default(expensive_queue, "expensive_queue")
    return config


def config_of(s) -> object:
    """The uvicorn Config of resolved ``Settings``."""
    return make_config(s.host, s.port, s.workers, s.worker_timeout, s.header_timeout, s.body_timeout,
                       s.keep_alive_timeout, s.request_log(), s.log_level, s.session_transport, log_format=s.log_format,
                       max_connections=s.max_connections, max_client_connections=s.max_client_connections,
                       max_body_in_flight=s.max_body_in_flight, expensive_threads=s.expensive_threads,
                       expensive_queue=s.expensive_queue, graceful_timeout=s.graceful_timeout,
                       forwarded_allow_ips=s.forwarded_allow_ips)


def _fail(message: str):
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


def check_settings() -> None:
    """Every COOPLOAD_* setting of the library valid, or one line naming the bad one and exit 2."""
    try:
        settings.check()
    except settings.SettingError as exc:
        _fail(str(exc))


def _robot_store(s) -> None:
    """Made here once, so a bad location fails before any worker starts (the workers find it through
    the environment, coopload/robots/store.py)."""
    from coopload.robots import store as registry

    url = s.database_url or f"sqlite:///{os.path.join(s.data_dir, 'robots.db')}"
    try:
        registry.RobotStore(url, listen=False).dispose()  # the schema made or upgraded here, once
    except Exception as exc:  # noqa: BLE001
        what = "COOPLOAD_DATABASE_URL (--database-url)" if s.database_url else "COOPLOAD_DATA_DIR (--data-dir)"
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        _fail(f"{what}: cannot open the robot store: {first}")


def _start(**given) -> None:
    """``coopload serve`` with the flags given (None or (): not given)."""
    from coopload.http import settings as service

    check_settings()
    notes: list[str] = []
    try:
        s = service.load({k: v for k, v in given.items() if v is not None and v != ()}, notes=notes)
    except service.SettingsError as exc:
        _fail(str(exc))
    say = _teller(s.log_format)
    for name in service.unknown_variables():
        say("warning", f"{name} is not a setting of coopload (coopload serve --help lists them)")
    for note in notes:
        say("note", note)
    _robot_store(s)
    tokens = s.tokens()
    if not _is_loopback(s.host) and not tokens:
        say("warning", f"binding {s.host} without {settings.TOKEN} or {settings.TOKEN_FILE}: anyone who can reach "
                       "it may call it")
    base = _url(s.host, s.port)
    config = config_of(s)
    config.coopload_environment = service.worker_environment(s)  # set by run_server
    auth = "none" if not tokens else "bearer token" if len(tokens) == 1 else f"bearer token ({len(tokens)} accepted)"
    typer.echo(f"coopload service on {base} (compare page: {base}/; docs: {base}/docs; auth: {auth}; "
               f"workers: {s.workers})")
    sys.stdout.flush()
    run_server(config)


def _teller(log_format: str):
    """What the start tells on stderr, in the log's format (JSON logs: every stderr line is an object)."""
    from coopload.http.logs import JsonFormatter

    def say(level: str, message: str) -> None:
        if log_format == "json":
            record = logging.LogRecord("coopload.serve", logging.WARNING if level == "warning" else logging.INFO,
                                       __file__, 0, message, (), None)
            typer.echo(JsonFormatter().format(record), err=True)
        else:
            typer.echo(f"{level}: {message}", err=True)
    return say


def _shown(value) -> str:
    if value in (None, ()):
        return "none"
    return f"{value:g}" if isinstance(value, float) else str(value).lower() if isinstance(value, bool) else str(value)


def command() -> click.Command:
    """``coopload serve`` as a click command, its options made from ``Settings`` (one source of truth:
    flag, variable, config key, help and default)."""
    from coopload.http import settings as service

    params = [click.Option(["config", "--config"], metavar="FILE", help="TOML file of settings, keys as in "
                           "[config: ...] below; the environment and the flags override it "
                           f"[{service.CONFIG_ENV}]")]
    for name in service.fields():
        i = service.info(name)
        if i["flag"] is None:
            continue
        help = f"{i['help']} [{i['env']}; config: {name}; default: {_shown(i['default'])}]"
        if i["kind"] == "bool":
            params.append(click.Option([name, f"{i['flag']}/--no-{i['flag'][2:]}"], default=None, help=help))
        else:
            params.append(click.Option([name, i["flag"]], metavar=i["metavar"], multiple=i["kind"] == "list",
                                       help=help))
    return click.Command("serve", params=params, callback=_start, help=_HELP, epilog=_epilog(service))


_HELP = """Start the HTTP service (FastAPI + uvicorn); OpenAPI docs at /docs.

Each setting comes from, highest first: its flag, its environment variable, the config file (--config),
its default. A bad value stops the start with one line naming it."""


def _epilog(service) -> str:
    secrets = [n for n in service.fields() if service.info(n)["flag"] is None]
    fields = {service.env_name(n) for n in service.fields()}
    others = [s for name, s in settings.SETTINGS.items() if name not in fields]
    lines = ["\b", "Secrets, from the environment only (never a flag: a command line shows in ps):"]
    lines += [f"  {service.env_name(n)}: {service.info(n)['help']}" for n in secrets]
    lines += ["", "\b", "Read by coopload in any process (environment only):"]
    lines += [f"  {s.name}: {s.help}" for s in others]
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    # the options are made from the Settings when `serve` runs, so other commands never import
    # pydantic-settings: typer hands every argument through
    @app.command(context_settings={"ignore_unknown_options": True, "allow_extra_args": True},
                 add_help_option=False, help="Start the HTTP service (FastAPI + uvicorn); OpenAPI docs at /docs. "
                 "Every flag has an environment variable and a config-file key: coopload serve --help.")
    def serve(ctx: typer.Context):
        command().main(ctx.args, prog_name=ctx.command_path, standalone_mode=True)
