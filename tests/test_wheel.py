"""The wheel is one top-level package, ``coopload``, with its data; installed without the source
tree (non-editable), it serves the page, /docs, the example requests and the bundled robots."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SERVE_CHECK = r"""
import json, sys
import coopload
from fastapi.testclient import TestClient
from coopload.http.app import create_app

client = TestClient(create_app(token=None))
page, docs, ex, robots = (client.get(p) for p in ("/", "/docs", "/v1/examples", "/v1/robots"))
alloc = client.post("/v1/allocate", json=ex.json()["examples"][0]["request"]) if ex.status_code == 200 else None
print(json.dumps({
    "file": coopload.__file__,
    "page": [page.status_code, page.headers.get("content-type", ""), "<html" in page.text.lower()],
    "docs": [docs.status_code, "swagger" in docs.text.lower()],
    "examples": [ex.status_code, sorted(e["name"] for e in ex.json().get("examples", []))],
    "robots": [robots.status_code, sorted(r["name"] for r in robots.json().get("robots", []))],
    "allocate": [alloc.status_code, alloc.json().get("status")] if alloc is not None else None,
}))
"""


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
                    str(ROOT)], check=True, capture_output=True, timeout=600)
    (found,) = out.glob("coopload-*.whl")
    return found


@pytest.mark.timeout(900)
def test_the_wheel_holds_one_top_level_package_and_its_data(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"coopload", "coopload-0.1.0.dist-info"}, tops
    top_level = [n for n in names if n.endswith("top_level.txt")]
    if top_level:
        assert zipfile.ZipFile(wheel).read(top_level[0]).decode().split() == ["coopload"]
    for data in ("coopload/robots/models/iiwa14.xml", "coopload/http/static/index.html",
                 "coopload/http/static/app.js", "coopload/examples/paper.json",
                 # the registry's schema (alembic runs these from the installed package)
                 "coopload/robots/migrations/env.py", "coopload/robots/migrations/versions/0002_catalog_column.py"):
        assert data in names, data
    assert not [n for n in names if n.endswith(".c")], "the C sources stay out of the wheel"
    assert not [n for n in names if n.startswith(("coopload/benchmarks", "benchmarks/", "tests/"))]


@pytest.mark.timeout(900)
def test_a_non_editable_install_serves_the_page_docs_examples_and_robots(wheel, tmp_path):
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=600)
    run_dir = tmp_path / "elsewhere"  # not the source tree: nothing may come from the checkout
    run_dir.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "COOPLOAD_DATA_DIR": str(tmp_path / "data")}
    env.pop("COOPLOAD_TOKEN", None)
    res = subprocess.run([sys.executable, "-c", SERVE_CHECK], cwd=run_dir, env=env, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert Path(got["file"]).resolve().is_relative_to(site.resolve()), got["file"]
    assert got["page"][0] == 200 and "text/html" in got["page"][1] and got["page"][2]
    assert got["docs"] == [200, True]
    status, examples = got["examples"]
    assert status == 200 and {"paper", "paper_iiwa", "contact_two_pads"} <= set(examples), examples
    status, robots = got["robots"]
    assert status == 200 and {"iiwa14", "panda", "ur5"} <= set(robots), robots
    assert got["allocate"] == [200, "optimal"]
