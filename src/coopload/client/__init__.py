"""coopload's client: HTTP requests and streaming sessions from a robot's control PC."""

from coopload.client.deadline import DeadlineSession
from coopload.client.remote import (
    AsyncClient,
    AsyncSession,
    Client,
    Session,
    SessionClosed,
    SessionError,
    TickResult,
)

__all__ = ["Client", "AsyncClient", "Session", "AsyncSession", "DeadlineSession", "SessionError", "SessionClosed",
           "TickResult"]
