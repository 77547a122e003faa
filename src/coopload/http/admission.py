"""Admission control of expensive requests, per worker process: a bounded queue before a few threads.

A capacity query, a robot registration (URDF/MJCF parsing, Pinocchio) and an allocation that asks for a
time limit over ``INLINE_TIME_LIMIT_MS`` run on ``COOPLOAD_EXPENSIVE_THREADS`` threads of their own
(default 1: the work holds the GIL for most of its time, so more threads share one core and stretch
each other past their time limits), never on the event loop, which keeps serving plain allocations.
At most ``COOPLOAD_EXPENSIVE_QUEUE`` more wait; beyond that the answer is 503 with ``Retry-After``
(seconds until the admitted work is done, at most). Every admitted answer reports its wait in
``Server-Timing: queue;dur=<ms>, work;dur=<ms>`` (the worker's monotonic clock), so a client can
check it against its own time limit: the work is bounded by the time limit, the wait is not part of
it. The worker's watchdog (``coopload/http/server.py``) counts only the work, not the wait.
"""

from __future__ import annotations

import asyncio
import math
import time
from concurrent.futures import ThreadPoolExecutor

from coopload import settings

from coopload.http.security import error_body

# What one worker process takes in at most (``coopload serve`` options; 0: no cap); the HTTP protocol
# (coopload/http/server.py) enforces them
MAX_CONNECTIONS = 512  # HTTP connections open
MAX_CLIENT_CONNECTIONS = 64  # of them from one client address
MAX_BODY_IN_FLIGHT = 32 << 20  # bytes of request bodies over 64 KiB being received or served

#: allocations and comparisons asking for a longer time limit [ms] than this are expensive
INLINE_TIME_LIMIT_MS = 20.0
#: [s] what a robot registration (parsing, Pinocchio) is counted as, for Retry-After
REGISTER_BOUND_S = 2.0
#: the ASGI scope key of the watchdog's entry for a request (coopload/http/server.py): [start or None, method, path]
WATCH_KEY = "coopload.watch"
_now = time.monotonic


class Busy(Exception):
    """This worker's expensive queue is full: answer 503 with ``Retry-After: retry_after``."""

    def __init__(self, retry_after: int, message: str):
        super().__init__(message)
        self.retry_after, self.message = retry_after, message

    def response(self) -> tuple[int, bytes, list]:
        return 503, error_body("(server)", self.message), [(b"retry-after", b"%d" % self.retry_after)]


class Admission:
    """``threads`` threads for expensive work and room for ``queue`` more jobs waiting."""

    def __init__(self, threads: int = 1, queue: int = 4):
        self.threads, self.queue = int(threads), int(queue)
        self._executor = ThreadPoolExecutor(self.threads, thread_name_prefix="coopload-expensive")
        self.pending = 0  # admitted and not finished: running or waiting
        self._bound = 0.0  # the admitted jobs' time bounds, summed [s]

    def retry_after(self) -> int:
        """[s] until the admitted work is done at the latest (at least 1)."""
        return max(1, math.ceil(self._bound / self.threads))

    def admit(self) -> None:
        """Raise ``Busy`` when no place is left (before any parsing: a refusal costs next to nothing)."""
        if self.pending >= self.threads + self.queue:
            raise Busy(self.retry_after(), f"this worker is running or queueing {self.pending} expensive requests, "
                       f"its most (--expensive-threads {self.threads} + --expensive-queue {self.queue}); "
                       f"retry after {self.retry_after()} s")

    async def run(self, scope, bound_s: float, fn, *args):
        """``fn(*args)`` on the expensive threads -> (its result, the Server-Timing header). ``bound_s``:
        how long it may work at most [s] (for Retry-After). Raises ``Busy`` when the queue is full."""
        self.admit()
        self.pending += 1
        self._bound += bound_s
        entry = scope.get(WATCH_KEY)  # the watchdog times the work, not the wait
        if entry is not None:
            entry[0] = None
        submitted, times = _now(), []

        def job():
            start = _now()
            times.append(start)
            if entry is not None:
                entry[0] = start
            return fn(*args)

        def done(_future) -> None:  # the place frees when the work ends, even if its request was cancelled
            self.pending -= 1
            self._bound -= bound_s

        loop = asyncio.get_running_loop()
        future = self._executor.submit(job)
        future.add_done_callback(lambda f: loop.call_soon_threadsafe(done, f))
        result = await asyncio.wrap_future(future)
        start = times[0]
        return result, server_timing(start - submitted, _now() - start)


def server_timing(wait_s: float, work_s: float) -> tuple[bytes, bytes]:
    """The ``Server-Timing`` header of an admitted answer: its queue wait and its work [ms]."""
    return b"server-timing", b"queue;dur=%.3f;desc=\"admission queue\", work;dur=%.3f" % (wait_s * 1e3, work_s * 1e3)


def text_headers(headers) -> dict[str, str]:
    """ASGI headers (bytes pairs) as a Starlette Response's ``headers=``."""
    return {k.decode("latin-1"): v.decode("latin-1") for k, v in headers}


_admission: Admission | None = None


def admission() -> Admission:
    """This worker's admission (``COOPLOAD_EXPENSIVE_THREADS``, ``COOPLOAD_EXPENSIVE_QUEUE``)."""
    global _admission
    if _admission is None:
        _admission = Admission(settings.get(settings.EXPENSIVE_THREADS), settings.get(settings.EXPENSIVE_QUEUE))
    return _admission
