"""Resume tokens: a session's observer state as a signed, compact blob, so a client that lost its
connection (a drain's 1001, a crash, a network cut) reopens on any replica and goes on where it was.

A token is ``base64url(msgpack payload) + "." + base64url(HMAC-SHA256(key, payload))``. The payload
holds what the next tick needs that the open does not give: per arm the observer's residual r, its
integral and p_0, the detection flag, the last commanded, grasp-load and disturbance wrenches, tau_coll
and the last q, dq; and the session's last t, seq and tick count. It is bound to the open (a SHA-256
of the validated ``SessionOpen``), so a token restores only a session of the same structure, and it
expires (``COOPLOAD_RESUME_TTL_S``). Nothing is kept on the server: every replica that holds the same
key takes the token (the key: ``COOPLOAD_RESUME_SECRET``, else the service's bearer token; see
``coopload.http.routes.sessions``).

The payload is data the server wrote and signed; it is still checked (shapes, finite numbers) before
it is used, and any fault is one ``SessionError`` naming ``token``.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import time

import numpy as np
import ormsgpack

from coopload import settings
from coopload.streaming.frames import SessionError

VERSION = 1
MAX_TOKEN = 64 << 10  # [bytes] a token is ~0.5 KiB per 7-joint arm
_ARM_VECTORS = ("r", "integral", "commanded", "grasp_load", "disturbance", "tau_coll", "q", "dq")
_SIX = ("commanded", "grasp_load", "disturbance")


def spec_digest(session) -> bytes:
    """What binds a token to its session's structure: SHA-256 of the validated open (its JSON)."""
    return hashlib.sha256(session.spec.model_dump_json(exclude={"encoding"}).encode()).digest()[:16]


def _b64(b: bytes) -> str:
    return base64.urlsafe_b64encode(b).rstrip(b"=").decode()


def _unb64(s: str) -> bytes:
    return base64.urlsafe_b64decode(s + "=" * (-len(s) % 4))


def snapshot(session) -> dict:
    """The state a resumed session needs (plain msgpack types: floats as float64 bytes)."""
    arms = []
    for a in session._arms:
        o = a.observer
        vec = {"r": o.r, "integral": o.integral, "commanded": a.commanded, "grasp_load": a.grasp_load,
               "disturbance": a.disturbance, "tau_coll": a.tau_coll, "q": a.q, "dq": a.dq}
        arm = {k: np.ascontiguousarray(v, dtype="<f8").tobytes() for k, v in vec.items()}
        arm["p0"] = None if o.p0 is None else np.ascontiguousarray(o.p0, dtype="<f8").tobytes()
        arm["hit"] = bool(a.hit)
        arms.append(arm)
    return {"v": VERSION, "spec": spec_digest(session), "iat": time.time(), "t": session.last_t,
            "seq": session.last_seq, "ticks": session.ticks, "arms": arms}


def issue(session, key: bytes) -> str:
    """A signed token of the session's state now."""
    payload = ormsgpack.packb(snapshot(session))
    return _b64(payload) + "." + _b64(hmac.new(key, payload, hashlib.sha256).digest())


def _bad(message: str) -> SessionError:
    return SessionError([{"field": "token", "message": message}])


def verify(token, key: bytes, ttl_s: float | None = None) -> dict:
    """The token's payload once its signature, age and version check; SessionError naming 'token'."""
    if type(token) is not str or len(token) > MAX_TOKEN or token.count(".") != 1:
        raise _bad("not a resume token (a string from a 'checkpoint' frame)")
    body, mac = token.split(".")
    try:
        payload, mac = _unb64(body), _unb64(mac)
    except (ValueError, TypeError):
        raise _bad("not a resume token (not base64url)") from None
    if not hmac.compare_digest(mac, hmac.new(key, payload, hashlib.sha256).digest()):
        raise _bad("the token's signature does not check: it was issued by a server with another key "
                   f"({settings.RESUME_SECRET}), or altered")
    try:
        state = ormsgpack.unpackb(payload)
    except ormsgpack.MsgpackDecodeError:
        raise _bad("the token's payload is not valid") from None
    if type(state) is not dict or state.get("v") != VERSION:
        raise _bad(f"a token of another version (this server reads version {VERSION})")
    ttl = settings.get(settings.RESUME_TTL_S) if ttl_s is None else ttl_s
    age = time.time() - float(state.get("iat", 0.0))
    if not -60.0 <= age <= ttl:  # a minute of clock skew between replicas
        raise _bad(f"the token is {age:.0f} s old; tokens are taken for {ttl:g} s ({settings.RESUME_TTL_S})")
    return state


def restore(session, state: dict) -> None:
    """Put a verified token's state into a freshly opened ``session`` of the same structure."""
    if state.get("spec") != spec_digest(session):
        raise _bad("the token belongs to a session with another structure (arms, robots, limits or observer)")
    arms = state.get("arms")
    if type(arms) is not list or len(arms) != len(session._arms):
        raise _bad("the token's arms do not match the session's")
    values = [_arm_state(s, a.n, i) for i, (s, a) in enumerate(zip(arms, session._arms))]
    for a, (vec, p0, hit) in zip(session._arms, values):  # all checked: now change the session
        o = a.observer
        o.r, o.integral, o.p0 = vec["r"], vec["integral"], p0
        a.commanded, a.grasp_load, a.disturbance = vec["commanded"], vec["grasp_load"], vec["disturbance"]
        a.tau_coll, a.q, a.dq, a.hit = vec["tau_coll"], vec["q"], vec["dq"], hit
    t, seq, ticks = state.get("t"), state.get("seq"), state.get("ticks")
    session.last_t = None if t is None else float(t)
    session.last_seq = seq if type(seq) is int else None
    session.ticks = ticks if type(ticks) is int and ticks >= 0 else 0


def _arm_state(s, n: int, i: int) -> tuple[dict, np.ndarray | None, bool]:
    if type(s) is not dict:
        raise _bad(f"arm {i} of the token is not a record")
    vec = {}
    for k in _ARM_VECTORS:
        vec[k] = _floats(s.get(k), 6 if k in _SIX else n, f"arm {i}'s {k}")
    p0 = s.get("p0")
    return vec, None if p0 is None else _floats(p0, n, f"arm {i}'s p0"), bool(s.get("hit"))


def _floats(raw, n: int, what: str) -> np.ndarray:
    if type(raw) is not bytes or len(raw) != 8 * n:
        raise _bad(f"{what} in the token does not have {n} entries")
    v = np.frombuffer(raw, dtype="<f8").astype(float)
    if not np.isfinite(v).all():
        raise _bad(f"{what} in the token is not finite")
    return v


MAX_REPLAY = 1000  # ticks a resume may replay (each is a full step on the server)


def replay(session, ticks) -> int:
    """Step ``session`` through the ticks the client sent after its token's state (those it had
    no answer to, and those of the time it was cut off), answers dropped; ticks the state already
    took (t not after its last) and bad ones are passed over. Returns how many were stepped."""
    from coopload.errors import RequestError

    if ticks is None:
        return 0
    if type(ticks) is not list or len(ticks) > MAX_REPLAY:
        raise SessionError([{"field": "replay", "message": f"a list of at most {MAX_REPLAY} ticks"}])
    stepped = 0
    for tick in ticks:
        t = tick.get("t") if type(tick) is dict else None
        if type(t) not in (int, float) or (session.last_t is not None and not t > session.last_t):
            continue
        try:
            session.step(tick)
        except RequestError:  # SessionError included: the tick was refused live as well
            continue
        stepped += 1
    return stepped
