import os

os.environ.setdefault("MUJOCO_GL", "egl")
# The robot registry (allocator/registry.py) of the test run: a fresh folder, never ~/.local/share.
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
