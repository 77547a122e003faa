"""``RequestError``: a request that is inconsistent, naming the field (standard library only, so that
the service, the sessions' ``SessionError`` and the client share it without importing each other)."""

from __future__ import annotations


class RequestError(ValueError):
    """A request that passed the schema but is inconsistent; ``field`` is its path."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message
