"""The CI skip guard (tests/skipguard.py) on a throwaway suite run in a subprocess: under CI=true an
unexpected skip, at run time or at collection, fails the run and is named; an allowed one does not."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SUITE = {
    "test_runs.py": "def test_ok():\n    assert 1 + 1 == 2\n",
    "test_skips.py": "import pytest\n\ndef test_needs_a_browser():\n    pytest.skip('no system chromium')\n",
    "test_module_skip.py": "import pytest\npytest.importorskip('no_such_module_for_the_guard')\n",
    "test_allowed.py": ("import pytest\n\ndef test_compiled():\n"
                        "    pytest.skip('COOPLOAD_NO_KERNEL, or no C compiler built the extension')\n"),
    "test_xfail.py": "import pytest\n\n@pytest.mark.xfail(reason='known')\ndef test_known():\n    assert False\n",
}


def _run(tmp_path: Path, files: list[str], **env) -> subprocess.CompletedProcess:
    (tmp_path / "pytest.ini").write_text("[pytest]\n")
    for name in files:
        (tmp_path / name).write_text(SUITE[name])
    base = {k: v for k, v in os.environ.items() if k not in ("CI", "COOPLOAD_STRICT_SKIPS", "COOPLOAD_NO_KERNEL")}
    base["PYTHONPATH"] = str(ROOT)
    base["PYTEST_DISABLE_PLUGIN_AUTOLOAD"] = "1"  # the guard alone: a faster start
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "tests.skipguard", "-p", "no:cacheprovider",
                           str(tmp_path)], cwd=tmp_path, env={**base, **env}, capture_output=True, text=True,
                          timeout=120)


def test_an_unexpected_skip_fails_ci_and_is_named(tmp_path):
    r = _run(tmp_path, ["test_runs.py", "test_skips.py", "test_module_skip.py", "test_xfail.py"], CI="true")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "UNEXPECTED SKIP test_skips.py::test_needs_a_browser: no system chromium" in r.stdout, r.stdout
    assert "UNEXPECTED SKIP test_module_skip.py" in r.stdout, r.stdout
    assert "2 skipped, 0 allowed, 2 unexpected" in r.stdout, r.stdout  # the xfail is no skip
    assert "allowed skips (tests/skipguard.py ALLOWED):" in r.stdout  # the allow-list is printed


def test_outside_ci_a_skip_is_only_reported(tmp_path):
    r = _run(tmp_path, ["test_runs.py", "test_skips.py"])
    assert r.returncode == 0, r.stdout + r.stderr
    assert "skip guard" not in r.stdout and "1 skipped" in r.stdout


@pytest.mark.parametrize("no_kernel", [True, False])
def test_an_allowed_skip_passes_only_where_its_entry_applies(tmp_path, no_kernel):
    env = {"CI": "true", **({"COOPLOAD_NO_KERNEL": "1"} if no_kernel else {})}
    r = _run(tmp_path, ["test_runs.py", "test_allowed.py"], **env)
    assert r.returncode == (0 if no_kernel else 1), r.stdout + r.stderr
    assert ("1 skipped, 1 allowed, 0 unexpected" if no_kernel else "1 skipped, 0 allowed, 1 unexpected") in r.stdout
