"""The service's logs: one line per record on stderr, human-readable text (the default) or JSON
(``--log-format json`` / ``COOPLOAD_LOG_FORMAT=json``: one object per line).

Every line has ``timestamp`` (UTC, ISO 8601, milliseconds), ``level``, ``event`` (the message) and
``logger``; a record logged with ``extra={...}`` adds those fields (requests: ``request_id``, ``method``,
``route``, ``path``, ``status``, ``latency_ms``, ``client``; sessions: ``session``, ``close_code``, ``ticks``...),
and a record logged while a request is served carries its ``request_id`` (a context variable set by
``coopload/http/observe.py``). uvicorn's own loggers go through the same handler.

Levels: ``--log-level`` sets uvicorn's and coopload's; the request log (``coopload.request``) is on with
``--access-log`` (default: on with JSON, off with text) and session open and close (``coopload.session``)
are logged at info whatever the level (they are few, and say why a session ended).
"""

from __future__ import annotations

import contextvars
import logging
import time

import orjson

FORMATS = ("text", "json")
REQUEST_LOGGER, SESSION_LOGGER = "coopload.request", "coopload.session"
request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("coopload_request_id", default=None)

#: LogRecord attributes that are not fields of their own
_STANDARD = frozenset(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime",
                                                                              "color_message"}


def _timestamp(created: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(created)) + f".{int(created % 1 * 1000):03d}Z"


def fields(record: logging.LogRecord) -> dict:
    """A record as the fields of its line."""
    out = {"timestamp": _timestamp(record.created), "level": record.levelname.lower(),
           "event": record.getMessage(), "logger": record.name}
    rid = request_id.get()
    if rid is not None:
        out["request_id"] = rid
    for key, value in vars(record).items():
        if key not in _STANDARD and not key.startswith("_"):
            out[key] = value
    if record.exc_info:
        out["exception"] = logging.Formatter().formatException(record.exc_info)
    elif record.exc_text:
        out["exception"] = record.exc_text
    return out


class JsonFormatter(logging.Formatter):
    """One JSON object per record (values orjson cannot write are written as text)."""

    def format(self, record: logging.LogRecord) -> str:
        return orjson.dumps(fields(record), default=str).decode()


class TextFormatter(logging.Formatter):
    """``<timestamp> <LEVEL> <logger>: <event> key=value ...`` (the exception's lines after)."""

    def format(self, record: logging.LogRecord) -> str:
        f = fields(record)
        head = f"{f.pop('timestamp')} {f.pop('level').upper():7} {f.pop('logger')}: {f.pop('event')}"
        exc = f.pop("exception", None)
        line = " ".join([head, *(f"{k}={v}" for k, v in f.items())])
        return line if exc is None else f"{line}\n{exc}"


def log_config(fmt: str = "text", level: str = "warning", access_log: bool = False) -> dict:
    """The ``logging.config.dictConfig`` of ``coopload serve`` (uvicorn applies it in every process)."""
    level = "TRACE" if level == "trace" else level.upper()  # uvicorn names the level below debug
    session_level = level if level in ("DEBUG", "TRACE") else "INFO"
    handler = {"class": "logging.StreamHandler", "formatter": fmt, "stream": "ext://sys.stderr"}
    return {
        "version": 1, "disable_existing_loggers": False,
        "formatters": {"text": {"()": TextFormatter}, "json": {"()": JsonFormatter}},
        "handlers": {"stderr": handler},
        "loggers": {
            "uvicorn": {"handlers": ["stderr"], "level": level, "propagate": False},
            "uvicorn.error": {"level": level},
            "uvicorn.access": {"handlers": [], "level": "CRITICAL", "propagate": False},  # coopload.request instead
            "coopload": {"handlers": ["stderr"], "level": level, "propagate": False},
            REQUEST_LOGGER: {"level": "INFO" if access_log else "CRITICAL"},
            SESSION_LOGGER: {"level": session_level},
        },
        "root": {"handlers": ["stderr"], "level": "WARNING"},
    }
