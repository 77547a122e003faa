import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
# The robot registry (coopload/robots/store.py) of the test run: a fresh folder, never ~/.local/share.
if not os.environ.get("COOPLOAD_DATA_DIR"):
    import tempfile

    os.environ["COOPLOAD_DATA_DIR"] = tempfile.mkdtemp(prefix="coopload-test-data-")

# CI fails on a skip that tests/skipguard.py does not allow (its hooks, imported as this conftest's own)
from .skipguard import (  # noqa: E402,F401
    pytest_collectreport,
    pytest_runtest_logreport,
    pytest_sessionfinish,
    pytest_terminal_summary,
)


@pytest.fixture(scope="module")
def chrome():
    """A headless Debian Chromium driven by Playwright (tests/test_page.py, tests/test_edge_web.py)."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("playwright is not installed (scripts/setup.sh installs it with the 'test' extra)")
    from benchmarks.page_latency import browser, find_chromium

    executable = find_chromium()
    if executable is None:
        pytest.skip("no system chromium (scripts/setup.sh installs Debian's 'chromium' when run as root)")
    with browser(executable) as b:
        yield b


@pytest.fixture(scope="session")
def postgres():
    """A throwaway PostgreSQL cluster (benchmarks/postgres.py), started once per run and removed at its end."""
    from benchmarks.postgres import Cluster, bin_dir

    try:
        import psycopg  # noqa: F401
    except ImportError:
        pytest.skip("PostgreSQL: psycopg is not installed (the 'postgres' extra; scripts/setup.sh installs it)")
    bindir = bin_dir()
    if bindir is None:
        pytest.skip("PostgreSQL is not installed (scripts/setup.sh installs Debian's 'postgresql' when run as root)")
    cluster = Cluster(bindir)
    try:
        cluster.start()
        yield cluster
    finally:
        cluster.remove()


@pytest.fixture
def pg_url(postgres):
    """The URL of a fresh, empty database on the test cluster."""
    return postgres.new_database()
