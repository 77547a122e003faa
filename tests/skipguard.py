"""CI's skip guard (a pytest plugin, loaded by tests/conftest.py): under CI=true (.ci/run sets it), a
skipped test fails the run unless an entry of ALLOWED names it. The README's test command
(scripts/test.sh) installs every extra, the system Chromium and EGL/OSMesa, and builds the compiled
extensions, so a skip there means a group of tests silently did not run (no compiler, no browser, no
offscreen GL, a renderer failure turned into a warning). COOPLOAD_STRICT_SKIPS=1 turns it on outside CI,
COOPLOAD_STRICT_SKIPS=0 off."""

from __future__ import annotations

import os
import shutil

import pytest

#: (text in the skip's reason, when the entry applies, why that skip is no lost coverage). Short on
#: purpose: add an entry only for a real platform limit or a configuration the run asked for.
ALLOWED = (
    ("COOPLOAD_NO_KERNEL", lambda: bool(os.environ.get("COOPLOAD_NO_KERNEL")),
     "COOPLOAD_NO_KERNEL is set: this run asked for the numpy path alone, so the compiled-path tests skip"),
    ("systemd-analyze is not installed", lambda: shutil.which("systemd-analyze") is None,
     "a host without systemd: the unit (deploy/coopload.service) cannot be verified where it cannot run"),
)

_skips: list[tuple[str, str, str | None]] = []  # (test id, reason, the allowing entry's why or None)


def active() -> bool:
    flag = os.environ.get("COOPLOAD_STRICT_SKIPS")
    if flag is not None:
        return flag.strip().lower() not in ("", "0", "false", "no")
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def allowed(reason: str) -> str | None:
    """The why of the ALLOWED entry that excuses this skip reason now, or None."""
    for text, applies, why in ALLOWED:
        if text in reason and applies():
            return why
    return None


def _record(report) -> None:
    if report.skipped and not hasattr(report, "wasxfail"):
        reason = str(report.longrepr[2]) if isinstance(report.longrepr, tuple) else str(report.longrepr)
        reason = reason.removeprefix("Skipped: ")
        _skips.append((report.nodeid, reason, allowed(reason)))


def pytest_runtest_logreport(report):
    _record(report)


def pytest_collectreport(report):  # a module-level importorskip skips at collection
    _record(report)


def pytest_sessionfinish(session, exitstatus):
    if active() and any(why is None for _, _, why in _skips) and exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter):
    if not active():
        return
    tr = terminalreporter
    tr.section("skip guard (CI)")
    tr.write_line("allowed skips (tests/skipguard.py ALLOWED):")
    for text, applies, why in ALLOWED:
        tr.write_line(f"  '{text}' ({'applies' if applies() else 'does not apply'} in this run): {why}")
    unexpected = [(node, reason) for node, reason, why in _skips if why is None]
    tr.write_line(f"{len(_skips)} skipped, {len(_skips) - len(unexpected)} allowed, {len(unexpected)} unexpected")
    for node, reason in unexpected:
        tr.write_line(f"UNEXPECTED SKIP {node}: {reason}", red=True)
    if unexpected:
        tr.write_line("the run fails: each of these tests is meant to run where scripts/test.sh set things up",
                      red=True)
