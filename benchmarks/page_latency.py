"""Update latency of the compare page (GET /), in a real headless Chromium.

Starts ``coopload serve`` on a free loopback port, opens the page with Playwright's sync API
pointed at the system's Chromium (no browser download), and moves the disturbance's
magnitude slider. The page records, for each input event, the time until the frame showing
the answer of ``POST /v1/compare`` has been painted (``window.coopload.samples``), and the
request's round trip. Two runs:

- ``paced``: one key press on the slider, then wait for its update (a user stepping);
- ``drag``: a mouse drag across the slider, events back to back (the page sends one request
  at a time and the inputs that arrive meanwhile with the next one, so none piles up).

Prints median / p95 / max and writes results/page.json.

    .venv/bin/python -m benchmarks.page_latency [--moves 50]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import time
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

from coopload import settings
from benchmarks.api_latency import serve

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_ENV = settings.CHROMIUM
VIEWPORT = {"width": 1366, "height": 768}  # a laptop screen


def find_chromium() -> str | None:
    """The system Chromium (``COOPLOAD_CHROMIUM``, else chromium on PATH; Debian: /usr/bin/chromium)."""
    named = settings.get(CHROMIUM_ENV)
    if named:
        return named if Path(named).exists() else None
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


@contextmanager
def browser(executable: str | None = None):
    """A headless Chromium driven by Playwright (the system's executable, never a download)."""
    from playwright.sync_api import sync_playwright

    executable = executable or find_chromium()
    if executable is None:
        raise RuntimeError(f"no chromium found (install Debian's chromium or set {CHROMIUM_ENV})")
    with sync_playwright() as pw:
        chrome = pw.chromium.launch(executable_path=executable, headless=True)
        try:
            yield chrome
        finally:
            chrome.close()


def wait_idle(page, after: int, timeout_ms: float = 10_000) -> int:
    """Wait until the page has rendered more than ``after`` updates and has nothing in flight."""
    page.wait_for_function(
        "n => document.body.dataset.busy === '0' && Number(document.body.dataset.updates) > n",
        arg=after, timeout=timeout_ms)
    return int(page.evaluate("Number(document.body.dataset.updates)"))


def updates(page) -> int:
    return int(page.evaluate("Number(document.body.dataset.updates || 0)"))


def open_page(chrome, base: str):
    page = chrome.new_page(viewport=VIEWPORT)
    page.goto(base + "/")
    wait_idle(page, 0, timeout_ms=30_000)
    return page


def _stats(xs: list[float]) -> dict:
    xs = sorted(xs)
    p95 = xs[min(len(xs) - 1, int(round(0.95 * (len(xs) - 1))))]
    return {"n": len(xs), "median_ms": round(statistics.median(xs), 2), "p95_ms": round(p95, 2),
            "max_ms": round(xs[-1], 2)}


def _samples(page, start: int) -> list[dict]:
    return page.evaluate("n => window.coopload.samples.slice(n)", start)


def paced(page, moves: int) -> list[dict]:
    """Key presses on the magnitude slider, one at a time (each waits for its update)."""
    start = page.evaluate("window.coopload.samples.length")
    slider = page.locator("#magnitude")
    slider.focus()
    done = updates(page)
    for i in range(moves):
        page.keyboard.press("ArrowRight" if (i // 10) % 2 == 0 else "ArrowLeft")
        done = wait_idle(page, done)
    return _samples(page, start)


def drag(page, moves: int) -> list[dict]:
    """One mouse drag across the magnitude slider, ``moves`` mouse moves back to back."""
    start = page.evaluate("window.coopload.samples.length")
    box = page.locator("#magnitude").bounding_box()
    y = box["y"] + box["height"] / 2
    x0, x1 = box["x"] + 0.15 * box["width"], box["x"] + 0.85 * box["width"]
    done = updates(page)
    page.mouse.move(x0, y)
    page.mouse.down()
    page.mouse.move(x1, y, steps=moves)
    page.mouse.up()
    wait_idle(page, done)
    return _samples(page, start)


def measure(moves: int = 50) -> dict:
    load_before = os.getloadavg()
    with serve() as port, browser() as chrome:
        base = f"http://127.0.0.1:{port}"
        page = open_page(chrome, base)
        paced(page, 5)  # warm-up: first requests load the robot models
        runs = {"paced": paced(page, moves), "drag": drag(page, moves)}
        version = chrome.version
    load_after = os.getloadavg()
    result = {"when": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
              "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
              "load_average_before": [round(x, 2) for x in load_before],
              "load_average_after": [round(x, 2) for x in load_after],
              "chromium": version, "viewport": VIEWPORT, "example": "paper_iiwa_limits",
              "definition": "input event to the painted frame showing the answer of POST /v1/compare"}
    for name, samples in runs.items():
        result[name] = {"update": _stats([s["latency_ms"] for s in samples]),
                        "round_trip": _stats([s["rtt_ms"] for s in samples])}
    result["paced"]["moves"] = moves
    result["drag"]["mouse_moves"] = moves
    return result


def report(res: dict) -> str:
    lines = [f"compare page, {res['when']}, chromium {res['chromium']}, load average "
             f"{', '.join(map(str, res['load_average_before']))} -> {', '.join(map(str, res['load_average_after']))}"]
    for name in ("paced", "drag"):
        u, r = res[name]["update"], res[name]["round_trip"]
        lines.append(f"  {name:6s} update median {u['median_ms']} / p95 {u['p95_ms']} / max {u['max_ms']} ms "
                     f"(n={u['n']}); round trip median {r['median_ms']} / p95 {r['p95_ms']} / max {r['max_ms']} ms")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--moves", type=int, default=50)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "page.json")
    args = parser.parse_args(argv)
    t0 = time.monotonic()
    res = measure(args.moves)
    res["wall_s"] = round(time.monotonic() - t0, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(report(res))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
