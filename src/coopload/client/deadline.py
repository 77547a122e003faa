"""A streaming session for a control loop that must never wait: ``Client(url).session(spec,
deadline_ms=0.3)`` (a ``DeadlineSession``).

``step(tick)`` sends the tick and returns within ``deadline_ms`` of being called, whatever the network
or the service does. The answer is the service's when it came in time (``source == "service"``), else a
local one (``source == "fallback"``, ``age_ms``: how old the last service answer is):

- the last service answer (this tick's seq and t), while it is younger than ``hold_ms``;
- else the nominal share of this tick, computed in process from the same open
  (``coopload.streaming.nominal``: the session's allocation with no disturbance), reached from the last
  service answer by a linear ramp over ``ramp_ms`` (0: at once).

Requests are pipelined: a late answer is read on a later step (counted in ``late``) and never delays
one. The session counts ``late``, ``fallbacks`` and ``reconnects``; ``step_us`` holds the durations of
the last steps, as the session timed them itself.

Resume: every ``checkpoint_ms`` the session asks the server for a resume token (the observer state,
signed: ``coopload.streaming.resume``) and keeps the ticks sent since. When the connection is lost (a
drain's 1001, a crash, a cut, or no frame for ``stall_ms``), a background thread reconnects (backoff
up to 0.5 s) and resumes: the token's state, then the ticks since it replayed, so the observers go on
where they were, on any replica that holds the same key. A token the new server refuses (another key,
expired) reopens a fresh session (counted in ``resets``). Meanwhile ``step`` answers locally.

Threads: the caller's thread does the socket I/O of its steps itself (no hand-off per tick); the
background thread reconnects, and reads the socket only when no step has come for 50 ms (pings). The
session sets the calling thread's timer slack to 1 ns (Linux), so waits end at the deadline.
"""

from __future__ import annotations

import ctypes
import dataclasses
import gc
import re
import select
import ssl
import threading
import time
from collections import deque

import orjson

from coopload.streaming.frames import SessionError, TickResult

MAX_OUT = 4 << 20  # [bytes] unsent frames a link may hold (a stopped server) before it is dropped
REPLAY_BYTES = 200 << 10  # a resume frame's replay stays under the server's 256 KiB frame limit
REPLAY_TICKS = 1000  # the server's cap (coopload.streaming.resume.MAX_REPLAY)
STEP_HISTORY = 1 << 16  # step_us keeps this many


def _set_timer_slack(ns: int = 1) -> None:
    try:
        ctypes.CDLL(None, use_errno=True).prctl(29, ns, 0, 0, 0)  # PR_SET_TIMERSLACK, this thread
    except (OSError, AttributeError):
        pass


class _Lost(Exception):
    """The link is gone (close frame, EOF, socket error); ``code`` the close code."""

    def __init__(self, code: int | None):
        self.code = code


class _Link:
    """One open WebSocket (a ``_Direct`` after its handshake and open) on a non-blocking socket;
    frames sent through an output buffer, so no write ever blocks."""

    def __init__(self, direct):
        self.d = direct
        self.sock = direct.socket
        self.sock.setblocking(False)
        self.out = bytearray()
        self.last_rx = time.monotonic()
        self.text = True  # JSON frames go as text, msgpack ones as binary
        self.lost: int | None = None  # the close code once the link is gone

    def _flush(self) -> None:
        for data in self.d.protocol.data_to_send():
            self.out += data
        while self.out:
            try:
                n = self.sock.send(self.out)
            except (BlockingIOError, InterruptedError, ssl.SSLWantWriteError):
                break
            except OSError:
                raise _Lost(1006) from None
            del self.out[:n]
        if len(self.out) > MAX_OUT:
            raise _Lost(1006)

    def send(self, data: bytes) -> None:
        from websockets.protocol import State

        p = self.d.protocol
        if self.lost is not None or p.state is not State.OPEN:
            raise _Lost(self.lost or self._code())
        p.send_text(data) if self.text else p.send_binary(data)
        self._flush()

    def _code(self) -> int:
        rcvd = self.d.protocol.close_rcvd
        return rcvd.code if rcvd is not None else 1006

    def read(self, limit: int = 1 << 18) -> list:
        """The messages that have arrived (never waits; at most ``limit`` bytes read, the rest left for
        the next call); ``lost`` is set once the server closed or went away (after the messages before it)."""
        p = self.d.protocol
        while limit > 0:
            try:
                data = self.sock.recv(limit)
                limit -= len(data)
            except (BlockingIOError, InterruptedError, ssl.SSLWantReadError):
                break
            except OSError:
                data = b""
            if data:
                p.receive_data(data)
                self.last_rx = time.monotonic()
            else:
                p.receive_eof()
            self.d._take(p.events_received())
            if not data:
                break
        try:
            self._flush()  # pongs, the close reply
        except _Lost as exc:
            self.lost = exc.code
        if p.close_rcvd is not None or p.state.name == "CLOSED":
            self.lost = self._code()
        messages, self.d._messages = self.d._messages, []
        return messages

    def wait(self, timeout: float, spin: bool = False) -> None:
        """Until the socket is readable or ``timeout`` [s] is over; ``spin``: polling, never asleep."""
        if timeout <= 0:
            return
        if not spin:
            select.select([self.sock], [], [], timeout)
            return
        end = time.perf_counter() + timeout
        while not select.select([self.sock], [], [], 0)[0] and time.perf_counter() < end:
            pass

    def close(self, graceful: bool = False) -> None:
        """Close the socket; ``graceful``: the WebSocket close handshake first (up to 1 s)."""
        try:
            if graceful:
                self.sock.setblocking(True)
                self.d.close()
            else:
                self.sock.close()
        except OSError:
            pass


class DeadlineSession:
    """See the module docstring. Made by ``Client.session(spec, deadline_ms=...)``."""

    def __init__(self, connect, codec, timeout: float, spec: dict, deadline_ms: float, hold_ms: float = 10.0,
                 ramp_ms: float = 0.0, checkpoint_ms: float = 100.0, stall_ms: float = 2000.0, spin: bool = False):
        """``connect()``: a new WebSocket to the service after its handshake (``remote._Direct``);
        ``codec``: the frames' encoding (``remote._Codec``); ``timeout`` [s]: for an open or a resume."""
        from coopload.streaming.nominal import NominalShare

        if not deadline_ms > 0:
            raise ValueError(f"deadline_ms must be > 0, not {deadline_ms!r}")
        self._new_connection, self.timeout, self.spec = connect, timeout, dict(spec)
        self.spec.pop("type", None)
        self.codec = codec
        self.deadline, self.hold, self.ramp = deadline_ms * 1e-3, hold_ms * 1e-3, ramp_ms * 1e-3
        self.checkpoint_every, self.stall = checkpoint_ms * 1e-3, stall_ms * 1e-3
        self.spin = spin  # wait for the answer polling the socket (a core of its own), not asleep in select
        self.late = self.fallbacks = self.reconnects = self.resets = self.steps = 0
        self.held = self.nominal = 0  # fallbacks that held the last service answer; that gave the nominal share
        self.errors: list = []  # error frames that came after their tick's deadline
        self.close_codes: list[int | None] = []  # why each link ended
        self.last_error: str | None = None  # why the last reconnect failed
        self.step_us = deque(maxlen=STEP_HISTORY)
        self.token: str | None = None
        self.token_seq: int | None = None
        self._sent: deque = deque(maxlen=REPLAY_TICKS)  # (seq, encoded tick) since the token
        self._answers: dict = {}  # seq -> a result or an error frame, for the step waiting on it
        self._last = None  # the newest service answer (its frame, undecoded)
        self._held_raw = self._held_result = None  # the last one held, decoded
        self._held_at = 0.0  # when it came [s, perf_counter]
        self._ahead = None  # ((seq, t), its nominal share) computed before the step waited
        self.service_seq: int | None = None  # the seq of the newest service answer, in time or late
        self._last_at = 0.0  # when it came [s, perf_counter]
        try:  # the local answer needs the robots here; a robot only the service knows: hold only
            self._nominal, self.nominal_error = NominalShare(self.spec), None
        except SessionError as exc:
            self._nominal, self.nominal_error = None, str(exc)
        self._checkpoint_frame = _bytes(self.codec.encode({"type": "checkpoint"}))
        self._close_frame = _bytes(self.codec.encode({"type": "close"}))
        # [us] its recent costs (from its warm-up at first): whether it fits before a deadline
        self._nominal_us = deque((self._nominal.warm_us[-8:] if self._nominal else None) or [100.0], maxlen=32)
        self._decode_us = deque([30.0], maxlen=32)  # [us] decoding an answer, recently
        self._read_us = deque([20.0], maxlen=32)  # [us] reading the answer off the socket, recently
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._next_checkpoint = 0.0
        self._last_step = time.monotonic()
        self._link = self._connect(resume=False)
        self._warm_up()
        _set_timer_slack()
        gc.freeze()  # what exists now is never scanned again: the loop's collections stay short
        self._thread = threading.Thread(target=self._run, name="coopload-deadline-io", daemon=True)
        self._thread.start()

    def _warm_up(self) -> None:
        """The step's own code run a few times on the nominal share's warm-up tick (encode, decode,
        hold), so the first real steps do not pay for cold code paths."""
        tick = None if self._nominal is None else self._nominal.warm_tick
        if tick is None:
            return
        raw = self.codec.encode(self._nominal.answer(tick).to_dict())
        for _ in range(20):
            _bytes(self.codec.encode(tick))
            _HEAD.match(raw) if isinstance(raw, str) else None
            result = TickResult.from_dict(self.codec.decode(raw))
            dataclasses.replace(result, arms=list(result.arms))

    @property
    def opened(self) -> dict:
        """The server's 'opened' frame of the current connection (after a resume: with ``resumed``)."""
        return self._opened

    # -- the control loop's side --

    def step(self, tick: dict) -> TickResult:
        t0 = time.perf_counter()
        end = t0 + self.deadline
        seq = tick["seq"]
        data = _bytes(self.codec.encode(tick))
        answer = None
        if self._lock.acquire(timeout=max(0.0, self.deadline * 0.5)):
            try:
                self._sent.append((seq, data))
                self._last_step = time.monotonic()
                answer = self._exchange(seq, data, end, tick)
            finally:
                self._lock.release()
        if answer is not None and answer[0] == "error":
            raise SessionError(self.codec.decode(answer[1])["detail"])
        result = self._service(answer[1]) if answer is not None else self._fallback(tick, end)
        self.steps += 1
        self.step_us.append((time.perf_counter() - t0) * 1e6)
        return result

    def _exchange(self, seq, data, end, tick) -> tuple | None:
        link = self._link
        if link is None:
            return None
        try:
            until = end - self._reserve()
            link.send(data)  # the tick goes out first
            if time.monotonic() >= self._next_checkpoint:
                self._next_checkpoint = time.monotonic() + self.checkpoint_every
                link.send(self._checkpoint_frame)
            # the answers to earlier steps (the newest is the one to hold): a few at least, more if time
            self._pump(link, (8 << 10) if until - time.perf_counter() > 2e-6 * _recent(self._read_us) else 4 << 10)
            self._all_late(keep=seq)  # this tick's answer may be among them already
            if self._stale() and time.perf_counter() + 1.2e-6 * _recent(self._nominal_us) <= end:
                self._nominal_answer(tick)  # the service is late already: the nominal share now, while it may come
            while True:
                answer = self._answers.pop(seq, None)
                if answer is not None:
                    self._all_late()
                    return answer
                left = until - time.perf_counter()
                if left <= 0:
                    return None
                link.wait(left, self.spin)
                t1 = time.perf_counter()
                if t1 >= until:  # woken late (the thread had no CPU): no work past it
                    return self._answers.pop(seq, None)
                self._pump(link)
                if seq in self._answers:
                    self._read_us.append((time.perf_counter() - t1) * 1e6)
        except _Lost as exc:
            self._drop(link, exc.code)
            return None

    def _pump(self, link: _Link, limit: int = 16 << 10) -> None:
        """Sort what has arrived: answers kept undecoded by seq (only the one a step returns, or the one
        it holds, is decoded: after a stall many come at once), checkpoints taken."""
        for m in link.read(limit):
            head = _HEAD.match(m) if isinstance(m, str) else None
            if head is not None and head[1] != "checkpoint":
                kind, seq = head[1], None if head[2] == "null" else int(head[2])
            else:  # msgpack, or a checkpoint
                frame = self.codec.decode(m)
                kind, seq = frame.get("type"), frame.get("seq")
                if kind == "checkpoint":
                    self.token, self.token_seq = frame["token"], seq
                    while self._sent and seq is not None and self._sent[0][0] <= seq:
                        self._sent.popleft()
                    continue
            if kind in ("result", "error"):
                self._answers[seq] = (kind, m)
        if link.lost is not None:
            raise _Lost(link.lost)

    def _reserve(self) -> float:
        """[s] kept before the deadline for the answer's own work: reading and decoding it (or the held
        one), and the nominal share once the last service answer is too old to hold (their recent costs)."""
        keep = _recent(self._read_us) + _recent(self._decode_us)
        return min(0.7 * self.deadline, 1.5e-6 * keep)

    def _stale(self) -> bool:
        """Whether this step's fallback would be the nominal share (the last answer too old to hold)."""
        return self._nominal is not None and (self._last is None or
                                              time.perf_counter() - self._last_at + self.deadline > self.hold)

    def _nominal_answer(self, tick) -> TickResult:
        """The nominal share of ``tick``, computed once per tick (ahead, while waiting, or on demand)."""
        key = (tick["seq"], tick["t"])  # not the dict itself: a loop may reuse one
        if self._ahead is not None and self._ahead[0] == key:
            return self._ahead[1]
        t1 = time.perf_counter()
        out = self._nominal.answer(tick)
        self._nominal_us.append((time.perf_counter() - t1) * 1e6)
        self._ahead = (key, out)
        return out

    def _all_late(self, keep=None) -> None:
        """Answers whose step has returned (all but ``keep``'s): counted late; the newest result is the
        one to hold."""
        for seq in sorted(self._answers, key=lambda s: -1 if s is None else s):
            if seq == keep and keep is not None:
                continue
            kind, raw = self._answers.pop(seq)
            self.late += 1
            if kind == "result":
                self._last, self._last_at, self.service_seq = raw, time.perf_counter(), seq
            else:
                self.errors.append(self.codec.decode(raw))

    def _service(self, raw) -> TickResult:
        t1 = self._last_at = time.perf_counter()
        self._last = raw
        result = TickResult.from_dict(self.codec.decode(raw))
        self.service_seq = result.seq
        self._decode_us.append((time.perf_counter() - t1) * 1e6)
        result.age_ms = 0.0
        return result

    def _fallback(self, tick: dict, end: float) -> TickResult:
        self.fallbacks += 1
        self._all_late()  # an answer read while waiting, to an earlier tick: the one to hold
        last = self._last
        now = time.perf_counter()
        age = None if last is None else now - self._last_at
        # the nominal share once the held answer is too old: computed while waiting, or here if it fits
        ahead = self._ahead is not None and self._ahead[0] == (tick["seq"], tick["t"])
        fits = self._nominal is not None and (ahead or now + 1.2e-6 * _recent(self._nominal_us) <= end)
        if last is not None and (age <= self.hold or not fits):
            self.held += 1
            out, age = self._held_answer(last, end, now, age)
            out.seq, out.t, out.compute_us, out.skipped = tick["seq"], float(tick["t"]), 0.0, 0
        elif self._nominal is not None:
            self.nominal += 1
            out = self._nominal_answer(tick)
            if last is not None and self.ramp > 0 and age - self.hold < self.ramp:
                _blend(TickResult.from_dict(self.codec.decode(last)), out, (age - self.hold) / self.ramp)
        else:
            raise SessionError([{"field": "(session)", "message": "no answer yet, and no local one: "
                                 f"{self.nominal_error}"}])
        out.source, out.age_ms = "fallback", None if age is None else age * 1e3
        return out

    def _held_answer(self, raw, end: float, now: float, age: float) -> tuple[TickResult, float]:
        """The held answer (a copy: this tick's seq and t) and its age [s]: the newest service answer,
        decoded once, or the one decoded before it where decoding would not fit before the deadline."""
        if self._held_raw is not raw and (self._held_raw is None or now + 1.5e-6 * _recent(self._decode_us) <= end):
            t1 = time.perf_counter()
            self._held_result, self._held_raw = TickResult.from_dict(self.codec.decode(raw)), raw
            self._held_at = self._last_at
            self._decode_us.append((time.perf_counter() - t1) * 1e6)
        elif self._held_raw is not raw:
            age = now - self._held_at
        return dataclasses.replace(self._held_result, arms=list(self._held_result.arms)), age

    # -- the connection --

    def _connect(self, resume: bool):
        d = self._new_connection()
        try:
            if resume:
                opened = self._resume(d)
            else:
                d.send(orjson.dumps({**self.spec, "type": "open"}).decode())
                opened = self.codec.decode(d.recv(self.timeout))
                if opened.get("type") == "error":
                    raise SessionError(opened["detail"])
        except BaseException:
            d.close()
            raise
        self._opened = opened
        link = _Link(d)
        link.text = not self.codec.binary
        return link

    def _resume(self, d) -> dict:
        with self._lock:
            token, sent = self.token, list(self._sent)
        replay, size = [], 0
        for _, data in reversed(sent):  # the newest ticks that fit in one frame
            size += len(data) + 1
            if size > REPLAY_BYTES:
                break
            replay.append(data)
        replay.reverse()
        for attempt in (token, None) if token is not None else (None,):
            frame = self._resume_frame(attempt, replay)
            d.send(frame if self.codec.binary else frame.decode())
            answer = self.codec.decode(d.recv(self.timeout))
            if answer.get("type") == "opened":
                self.resets += attempt is None and token is not None
                return answer
            detail = answer.get("detail") or [{"field": "(frame)", "message": f"unexpected frame {answer!r:.80}"}]
            if detail[0].get("field") != "token":
                raise SessionError(detail)
        raise SessionError(detail)

    def _resume_frame(self, token, replay: list[bytes]) -> bytes:
        """The resume frame, the encoded ticks spliced in (not decoded and encoded again)."""
        if not self.codec.binary:
            return (b'{"type":"resume","open":' + orjson.dumps(self.spec) + b',"token":' + orjson.dumps(token)
                    + b',"replay":[' + b",".join(replay) + b"]}")
        import ormsgpack
        head = ormsgpack.packb({"type": "resume", "open": self.spec, "token": token})  # a fixmap of 3
        n = len(replay)
        array = bytes([0x90 | n]) if n < 16 else b"\xdc" + n.to_bytes(2, "big")
        return bytes([0x84]) + head[1:] + ormsgpack.packb("replay") + array + b"".join(replay)

    def _drop(self, link: _Link, code) -> None:
        if self._link is link:
            self._link = None
            self.close_codes.append(code)
            self._wake.set()
        link.close()

    def _run(self) -> None:
        backoff = 0.02
        while not self._stop.is_set():
            # a step that loses the link wakes it; otherwise rarely (each wake takes the GIL from the loop)
            self._wake.wait(0.02 if self._link is None else 1.0)
            self._wake.clear()
            if self._stop.is_set():
                break
            link = self._link
            if link is None:
                try:
                    link = self._connect(resume=True)
                except Exception as exc:  # the server is not back yet, or refused: said in last_error
                    self.last_error = f"{type(exc).__name__}: {exc}"
                    self._stop.wait(backoff)
                    backoff = min(0.5, backoff * 2)
                    continue
                backoff = 0.02
                self._install(link)
            elif time.monotonic() - self._last_step > 0.05 and self._lock.acquire(blocking=False):
                try:  # no step for a while: answer pings, see a close
                    self._pump(link, 1 << 18)
                    self._all_late()
                except _Lost as exc:
                    self._drop(link, exc.code)
                finally:
                    self._lock.release()
            elif time.monotonic() - link.last_rx > self.stall and time.monotonic() - self._last_step < self.stall:
                with self._lock:
                    self._drop(link, None)  # ticks go out, nothing comes back: a new connection

    def _install(self, link: _Link) -> None:
        resumed = self._opened.get("resumed") or {}
        with self._lock:
            last = resumed.get("seq")
            try:  # the ticks sent while the resume was under way: a batch, the newest served
                for seq, data in self._sent:
                    if last is None or seq > last:
                        link.send(data)
            except _Lost:
                link.close()
                return
            self._answers.clear()
            self._link = link
            self._next_checkpoint = 0.0
            self.reconnects += 1

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        with self._lock:
            link, self._link = self._link, None
        if link is not None:
            try:
                link.send(self._close_frame)
            except _Lost:
                pass
            link.close(graceful=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_HEAD = re.compile(r'\{"type":"(\w+)","seq":(-?\d+|null)')  # a JSON frame's start, as the server writes it


def _recent(costs: deque) -> float:
    """A recent cost, high but not the worst (a step that lost the CPU): the 4th largest of the last 32."""
    return sorted(costs)[-4] if len(costs) >= 4 else max(costs)


def _bytes(x) -> bytes:
    return x.encode() if isinstance(x, str) else x


def _blend(last: TickResult, out: TickResult, w: float) -> None:
    """out <- last + w (out - last), arm by arm (wrench, torque, internal wrench) and the object wrench."""
    w = min(max(w, 0.0), 1.0)
    for a, b in zip(last.arms, out.arms):
        b.wrench = a.wrench + w * (b.wrench - a.wrench)
        b.torque = a.torque + w * (b.torque - a.torque)
        b.internal_wrench = a.internal_wrench + w * (b.internal_wrench - a.internal_wrench)
    desired = out.object_wrench - out.residual
    out.object_wrench = last.object_wrench + w * (out.object_wrench - last.object_wrench)
    out.residual = out.object_wrench - desired


__all__ = ["DeadlineSession"]
