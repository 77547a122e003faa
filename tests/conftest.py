import os

os.environ.setdefault("MUJOCO_GL", "egl")
# The robot registry (allocator/registry.py) of the test run: a fresh folder, never ~/.local/share.
if not os.environ.get("COOPLOAD_DATA_DIR"):
    import tempfile

    os.environ["COOPLOAD_DATA_DIR"] = tempfile.mkdtemp(prefix="coopload-test-data-")
