"""What the routers need to know about the app they are part of, set once by ``create_app``."""

from __future__ import annotations

from dataclasses import dataclass

from starlette.requests import HTTPConnection


@dataclass(frozen=True)
class Settings:
    auth: bool  # /v1 needs a bearer token
    hot_path: str  # coopload.core.native.kernel_state() at start-up
    offload: bool  # allocations in the threadpool rather than on the event loop


def settings(conn: HTTPConnection) -> Settings:
    """The settings of the app serving ``conn`` (a Request or a WebSocket)."""
    return conn.app.state.settings
