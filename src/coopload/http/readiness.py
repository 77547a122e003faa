"""What ``GET /readyz`` checks: this worker is not draining, the service's workers are all serving,
and the robot registry answers.

- Draining: set by the protocols when uvicorn starts this worker's shutdown (``coopload/http/server.py``).
- Workers: ``coopload serve``'s supervisor writes ``workers.json`` (``{"workers", "serving"}``) in its
  private run directory (``PROMETHEUS_MULTIPROC_DIR``) when the count changes; without it (an app made
  in-process) this check is left out.
- Registry: one ``count()`` of the store at a time, in a thread, bounded by ``REGISTRY_TIMEOUT``
  (a database that does not answer makes /readyz say so, not hang); its answer is reused for
  ``REGISTRY_TTL`` seconds so probes and scrapes together cost at most one query per second.
  The reason names what failed; the database's own error goes to the log, not to the unauthenticated
  answer.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import time

from coopload.http.metrics import MULTIPROC_ENV

WORKERS_FILE = "workers.json"
REGISTRY_TIMEOUT = 2.0  # [s]
REGISTRY_TTL = 1.0  # [s]
log = logging.getLogger("coopload.ready")


class _State:
    draining = False
    checked = -float("inf")  # monotonic time of the last registry answer
    robots: int | None = None
    problem: str | None = None
    pending: asyncio.Future | None = None


state = _State()


def start_draining() -> None:
    state.draining = True


def workers_problem() -> str | None:
    """Why the workers are not all serving, or None (also when no supervisor wrote the file)."""
    path = os.environ.get(MULTIPROC_ENV)
    if not path:
        return None
    try:
        with open(os.path.join(path, WORKERS_FILE), "rb") as f:
            note = json.loads(f.read(4096))
        workers, serving = int(note["workers"]), int(note["serving"])
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError):
        return "the supervisor's note of its workers cannot be read"
    return None if serving >= workers else f"{serving} of {workers} workers serving"


def write_workers(path: str, workers: int, serving: int) -> None:
    """The supervisor's note, replaced atomically."""
    tmp = os.path.join(path, f".{WORKERS_FILE}.tmp")
    with open(tmp, "w") as f:
        json.dump({"workers": workers, "serving": serving}, f)
    os.replace(tmp, os.path.join(path, WORKERS_FILE))


def count_robots() -> int:
    """The robots registered (one query of the store)."""
    from coopload.robots.store import default_store

    return default_store().count()


_count = count_robots


async def registry() -> tuple[int | None, str | None]:
    """(robots registered, None) or (None, why the registry is unreachable)."""
    if time.monotonic() - state.checked < REGISTRY_TTL:
        return state.robots, state.problem
    if state.pending is None:
        state.pending = asyncio.ensure_future(_probe())
    try:
        return await asyncio.shield(state.pending)
    finally:
        if state.pending is not None and state.pending.done():
            state.pending = None


async def _probe() -> tuple[int | None, str | None]:
    loop, error = asyncio.get_running_loop(), None
    try:
        robots, problem = await asyncio.wait_for(loop.run_in_executor(None, _count), REGISTRY_TIMEOUT), None
    except asyncio.TimeoutError:
        robots, problem = None, (f"the robot registry did not answer within {REGISTRY_TIMEOUT:g} s: registering "
                                 "and removing robots may answer 503; registered robots are served from the catalog")
    except Exception as exc:  # noqa: BLE001 - any failure of the database is an unready service
        robots, problem, error = None, (f"the robot registry is unreachable ({type(exc).__name__}): registering and "
                                        "removing robots answer 503; registered robots are served from the "
                                        "catalog"), exc
    if problem != state.problem:  # logged when it changes, not per probe
        if problem:
            log.warning("readiness: %s", problem, exc_info=error)
        else:
            log.info("readiness: the robot registry answers")
    state.robots, state.problem, state.checked = robots, problem, time.monotonic()
    return robots, problem


async def problems() -> list[str]:
    """Why this worker should not be sent work now (empty: ready)."""
    out = []
    if state.draining:
        out.append("draining: this worker is shutting down")
    workers = workers_problem()
    if workers:
        out.append(workers)
    _, registry_problem = await registry()
    if registry_problem:
        out.append(registry_problem)
    return out
