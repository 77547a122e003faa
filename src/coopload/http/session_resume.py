"""Resume on the session transport: the ``checkpoint`` and ``resume`` frames and the key that signs
their tokens (``coopload.streaming.resume``).

- ``{"type": "checkpoint"}`` during a session -> ``{"type": "checkpoint", "seq", "t", "token"}``: the
  state after the newest tick served (sent after that tick's answer).
- ``{"type": "resume", "open": {...SessionOpen}, "token": "..." | null, "replay": [tick, ...]}`` as the
  first frame -> the ``opened`` frame with ``"resumed": {"seq", "ticks", "replayed", "restored"}``: the
  session opened with the token's state (``restored``: false when ``token`` is null), then stepped
  through ``replay`` (the ticks sent after the token's seq; answers dropped). A bad token gets an
  error frame naming ``token`` (the client may then resume with none).

The key: ``COOPLOAD_RESUME_SECRET``, else the first bearer token (``COOPLOAD_TOKEN`` or
``COOPLOAD_TOKEN_FILE``), else a random key of this process (``coopload serve`` hands its workers one
shared key then: ``worker_environment``), so tokens are taken by every replica with the same secret.
"""

from __future__ import annotations

import secrets

from coopload import settings
from coopload.http.security import tokens_from_env
from coopload.streaming import resume
from coopload.streaming.session import Session, SessionError

_PROCESS_KEY = secrets.token_bytes(32)


def key() -> bytes:
    secret = settings.get(settings.RESUME_SECRET)
    if secret:
        return secret.encode()
    tokens = tokens_from_env()
    return tokens[0].encode() if tokens else _PROCESS_KEY


def is_checkpoint(doc) -> bool:
    return isinstance(doc, dict) and doc.get("type") == "checkpoint"


def checkpoint(session: Session) -> dict:
    return {"type": "checkpoint", "seq": session.last_seq, "t": session.last_t,
            "token": resume.issue(session, key())}


def reopen(payload: dict) -> tuple[Session, dict]:
    """A session from a ``resume`` frame: opened, its token's state restored, the replay stepped."""
    spec = payload.get("open")
    if not isinstance(spec, dict):
        raise SessionError([{"field": "open", "message": "the session's open (the SessionOpen object it was "
                             "opened with)"}])
    session = Session(spec)
    token = payload.get("token")
    restored = token is not None
    if restored:
        resume.restore(session, resume.verify(token, key()))
    replayed = resume.replay(session, payload.get("replay"))
    return session, {"seq": session.last_seq, "ticks": session.ticks, "replayed": replayed, "restored": restored}
