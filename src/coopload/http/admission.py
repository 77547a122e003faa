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

Where the work runs (``COOPLOAD_EXPENSIVE_ISOLATION``): by default (``process``) each expensive thread
hands its job to a pool of as many processes of the worker's own (spawned, niced by
``COOPLOAD_EXPENSIVE_NICE``, killed with the worker; started at its first expensive request, whose
wait for them is queue time), so the event loop that steps the worker's
sessions never waits on their GIL and the kernel gives the sessions the CPU first. The functions and
their arguments are picklable and their answers are bytes, the same as on a thread; a job whose process
died answers 500 and the pool is made again. ``thread``: on the threads themselves, in the worker's
process. A robot registration always runs in the worker (it writes the registry this process serves).
"""

from __future__ import annotations

import asyncio
import ctypes
import importlib
import logging
import math
import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool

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
#: what an expensive process imports before it reports ready (the functions its jobs name)
PROCESS_MODULES = ("coopload.http.routes.capacity", "coopload.http.routes.placements",
                   "coopload.http.routes.allocation")
PR_SET_PDEATHSIG = 1  # prctl(2)
_now = time.monotonic
log = logging.getLogger("coopload.api")


def _process_init(parent: int, nice: int, modules: tuple[str, ...]) -> None:
    """An expensive process's start: gone with its worker, in a process group of its own (the worker
    stops it), at niceness ``nice``, the job functions imported."""
    try:  # Linux: killed when the worker (the thread that spawned it, _spawn) dies, even by SIGKILL
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the worker died before the line above
        os._exit(0)
    os.setpgrp()  # out of the service's process group: a stop signal to it (Ctrl-C) reaches the worker,
    # which drains (the job in flight finishes) and then ends this pool
    _renice(nice)
    for name in modules:
        importlib.import_module(name)


def _renice(nice: int) -> None:
    """This thread (and what it starts) at niceness ``nice`` at least."""
    try:
        now = os.getpriority(os.PRIO_PROCESS, 0)  # Linux: the calling thread's
        if nice > now:
            os.nice(nice - now)
    except OSError:  # a sandbox that filters setpriority(2): the worker's priority
        pass


def _ready() -> int:
    return os.getpid()


class _Processes:
    """``size`` spawned processes for expensive jobs, started at the first job (a worker's start is not
    slowed by them); ``call`` waits for them to be ready first (a start is queue time, not work: the
    watchdog does not count it). They are spawned by a thread of their own at their niceness, so even
    their interpreter's start yields to the worker."""

    def __init__(self, size: int, nice: int):
        self.size, self.nice = size, nice
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None
        self._ready = threading.Event()
        self._done = threading.Event()  # set when the pool is given up: its spawning thread ends

    def start(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._ready, self._done = ready, done = threading.Event(), threading.Event()
                target = min(19, os.getpriority(os.PRIO_PROCESS, 0) + self.nice)
                self._pool = pool = ProcessPoolExecutor(
                    self.size, mp_context=multiprocessing.get_context("spawn"), initializer=_process_init,
                    initargs=(os.getpid(), target, PROCESS_MODULES))
                threading.Thread(target=_spawn, args=(pool, self.size, target, ready, done), daemon=True,
                                 name="coopload-expensive-start").start()
            return self._pool

    def wait_ready(self) -> None:
        self.start()
        self._ready.wait()

    def call(self, fn, *args):
        pool = self.start()
        self._ready.wait()
        try:
            return pool.submit(fn, *args).result()
        except BrokenProcessPool:  # the process died (a crash, the OOM killer): a new pool for the next job
            log.error("an expensive request's process ended unexpectedly; starting new ones")
            with self._lock:
                if self._pool is pool:
                    self._pool = None
                    self._done.set()
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _spawn(pool: ProcessPoolExecutor, size: int, nice: int, ready: threading.Event, done: threading.Event) -> None:
    """Start ``pool``'s processes from this thread, niced first (a process inherits its creator's
    niceness), set ``ready`` when they answer (or failed to start: the next job raises it), then live
    until ``done``: the processes' death signal (PR_SET_PDEATHSIG) follows the thread that made them."""
    _renice(nice)
    try:
        for ping in [pool.submit(_ready) for _ in range(size)]:  # one process each
            ping.result()
    except Exception:  # noqa: BLE001 (a broken start: the next call's submit raises it)
        pass
    ready.set()
    done.wait()


class Busy(Exception):
    """This worker's expensive queue is full: answer 503 with ``Retry-After: retry_after``."""

    def __init__(self, retry_after: int, message: str):
        super().__init__(message)
        self.retry_after, self.message = retry_after, message

    def response(self) -> tuple[int, bytes, list]:
        return 503, error_body("(server)", self.message), [(b"retry-after", b"%d" % self.retry_after)]


class Admission:
    """``threads`` threads for expensive work and room for ``queue`` more jobs waiting; with ``processes``,
    each thread runs its job in one of ``threads`` processes at niceness ``nice`` (``_Processes``)."""

    def __init__(self, threads: int = 1, queue: int = 4, processes: bool = False, nice: int = 10):
        self.threads, self.queue = int(threads), int(queue)
        self._executor = ThreadPoolExecutor(self.threads, thread_name_prefix="coopload-expensive")
        self.processes = _Processes(self.threads, int(nice)) if processes else None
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

    async def run(self, scope, bound_s: float, fn, *args, here: bool = False):
        """``fn(*args)`` on the expensive threads (in their processes, unless ``here`` or none) -> (its
        result, the Server-Timing header). ``bound_s``: how long it may work at most [s] (for
        Retry-After). Raises ``Busy`` when the queue is full."""
        self.admit()
        self.pending += 1
        self._bound += bound_s
        entry = scope.get(WATCH_KEY)  # the watchdog times the work, not the wait
        if entry is not None:
            entry[0] = None
        submitted, times = _now(), []

        processes = None if here else self.processes

        def job():
            if processes is not None:
                processes.wait_ready()  # a start is waiting, not work
            start = _now()
            times.append(start)
            if entry is not None:
                entry[0] = start
            return fn(*args) if processes is None else processes.call(fn, *args)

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
    """This worker's admission (``COOPLOAD_EXPENSIVE_THREADS``, ``_QUEUE``, ``_ISOLATION``, ``_NICE``)."""
    global _admission
    if _admission is None:
        _admission = Admission(settings.get(settings.EXPENSIVE_THREADS), settings.get(settings.EXPENSIVE_QUEUE),
                               settings.get(settings.EXPENSIVE_ISOLATION) == "process",
                               settings.get(settings.EXPENSIVE_NICE))
    return _admission

