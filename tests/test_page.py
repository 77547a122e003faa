"""The compare page (GET /): its assets and GET /v1/examples in process, then the page itself
in a real headless Chromium (the system's, driven by Playwright; scripts/setup.sh installs both)
against the real service started with `coopload serve`.

Timing is not asserted here: benchmarks/page_latency.py measures the update latency.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from coopload.service.schemas.allocation import AllocationRequest
from coopload.http.app import create_app
from coopload.http.routes.page import ASSETS, CSP, DEFAULT_EXAMPLE, STATIC
from benchmarks.api_latency import serve
from benchmarks.page_latency import VIEWPORT, open_page, updates, wait_idle

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
ARTIFACTS = Path(os.environ.get("COOPLOAD_ARTIFACTS", ROOT / "results" / "artifacts"))
TOKEN = "page-token-456"


# -- in process: what the service serves ---------------------------------------------------

def test_page_and_assets_are_served_without_a_token():
    with TestClient(create_app(token=TOKEN)) as client:
        r = client.get("/")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert r.headers["content-security-policy"] == CSP
        checked = 0
        for name, media in ASSETS.items():
            asset = client.get(f"/page/{name}")
            assert asset.status_code == 200 and asset.headers["content-type"] == media, name
            assert f"/page/{name}" in r.text, name  # the page loads it
            checked += 1
        assert checked == len(ASSETS) == 2
        missing = client.get("/page/..%2Fapp.py")
        assert missing.status_code == 404 and missing.json()["detail"][0]["field"] == "(request)"
        assert client.get("/v1/examples").status_code == 401  # /v1 keeps its token
        assert client.get("/v1/examples", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200


def test_page_names_no_other_host():
    checked = 0
    for path in sorted(STATIC.iterdir()):
        text = path.read_text()
        assert not re.search(r"https?://|url\(", text), f"{path.name} names an external URL"
        checked += 1
    assert checked == 3  # index.html, app.js, style.css
    html = (STATIC / "index.html").read_text()
    links = re.findall(r'(?:src|href)="([^"]*)"', html)
    assert links and all(re.match(r"/[a-z]|data:", link) for link in links), links  # this origin only
    fetched = re.findall(r'(?:api|fetch)\("([^"]*)"', (STATIC / "app.js").read_text())
    assert len(fetched) >= 5 and all(re.match(r"/[a-z]", p) for p in fetched), fetched


def test_examples_endpoint_lists_every_example_file():
    with TestClient(create_app(token=None)) as client:
        body = client.get("/v1/examples").json()
        spec = client.get("/openapi.json").json()
    files = sorted(p.stem for p in EXAMPLES.glob("*.json"))
    assert [e["name"] for e in body["examples"]] == files and len(files) >= 3
    assert body["default"] == DEFAULT_EXAMPLE
    for e in body["examples"]:
        assert e["request"] == json.loads((EXAMPLES / f"{e['name']}.json").read_text())
        AllocationRequest.model_validate(e["request"])  # each one a valid request
    assert spec["paths"]["/v1/examples"]["get"]["operationId"] == "list_examples"
    assert "/" not in spec["paths"] and not any(p.startswith("/page") for p in spec["paths"])


# -- in a real browser -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def base():
    with serve() as port:
        yield f"http://127.0.0.1:{port}"


class Watch:
    """Console errors, uncaught exceptions, failed loads and every URL the page requests."""

    def __init__(self, page):
        self.errors, self.requests = [], []
        page.on("console", lambda m: self.errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
        page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        page.on("requestfailed", lambda r: self.errors.append(f"failed: {r.url} {r.failure}"))
        page.on("request", lambda r: self.requests.append((r.url, r.headers.get("authorization"))))

    def assert_local(self, base: str) -> int:
        outside = [u for u, _ in self.requests if not u.startswith(base + "/")]
        assert not outside, f"requests left {base}: {outside}"
        return len(self.requests)


def expected_request(page, example: dict) -> dict:
    """The request the controls stand for, computed here from the sliders' values as the page's
    documentation says (the disturbance's force on the chosen arm, magnitude x direction)."""
    magnitude, azimuth, elevation = (float(page.input_value(f"#{i}")) for i in ("magnitude", "azimuth", "elevation"))
    az, el = azimuth * math.pi / 180, elevation * math.pi / 180

    def clean(c):
        return 0.0 if abs(c) < 1e-12 else c

    direction = [clean(math.cos(el) * math.cos(az)), clean(math.cos(el) * math.sin(az)), clean(math.sin(el))]
    request = json.loads(json.dumps(example))
    arm = request["arms"][0]  # the examples push arm1, and the page starts on the pushed arm
    arm["disturbance"] = {"torque": [0.0, 0.0, 0.0], **(arm.get("disturbance") or {}),
                          "force": [c * magnitude for c in direction]}
    return request


def shown_alpha(page, method: str):
    return json.loads(page.get_attribute(f"#alpha-{method}", "data-alpha"))


@pytest.mark.timeout(120)
def test_page_loads_without_console_errors(chrome, base):
    page = chrome.new_page(viewport=VIEWPORT)
    watch = Watch(page)
    response = page.goto(base + "/")
    assert response.status == 200 and response.headers["content-security-policy"] == CSP
    wait_idle(page, 0, timeout_ms=30_000)
    assert page.input_value("#example") == DEFAULT_EXAMPLE
    assert page.is_hidden("#token-form") and page.is_hidden("#error")
    assert page.is_hidden("#capacity") == ("/v1/capacity" not in httpx.get(base + "/openapi.json").json()["paths"])
    assert page.locator("#col-qp .bar-row").count() == page.locator("#col-analytic .bar-row").count() == 2 * (7 + 6)
    assert not watch.errors, watch.errors
    assert watch.assert_local(base) >= 6  # page, 2 assets, healthz, openapi, robots, examples, compare
    page.close()


@pytest.mark.timeout(120)
def test_magnitude_control_shows_the_alpha_of_compare(chrome, base):
    example = json.loads((EXAMPLES / f"{DEFAULT_EXAMPLE}.json").read_text())
    page = open_page(chrome, base)
    watch = Watch(page)
    start = shown_alpha(page, "qp")
    seen, checked = {start}, 0
    with httpx.Client(base_url=base, timeout=10) as client:
        slider = page.locator("#magnitude")
        # keyboard steps, then a mouse click far along the slider: real input events both
        def click(fraction):
            box = slider.bounding_box()
            slider.click(position={"x": fraction * box["width"], "y": box["height"] / 2})

        # keyboard steps and a mouse click on the slider: real input events. 22 N and 27 N bind a
        # limit; about 95 N is past what the limits allow even uncompensated (this example: about
        # 36 N), so the QP says infeasible; 0 N is no disturbance (alpha 1)
        moves = [lambda: [page.keyboard.press("ArrowLeft") for _ in range(30)],
                 lambda: [page.keyboard.press("ArrowRight") for _ in range(50)], lambda: click(0.9),
                 lambda: page.keyboard.press("Home")]
        slider.focus()
        for move in moves:
            before, done = page.input_value("#magnitude"), updates(page)
            move()
            wait_idle(page, done)
            assert page.input_value("#magnitude") != before
            request = expected_request(page, example)
            sent = page.evaluate("window.coopload.lastRequest")
            assert sent["arms"][0]["disturbance"]["force"] == pytest.approx(request["arms"][0]["disturbance"]["force"],
                                                                            abs=1e-9)
            answer = client.post("/v1/compare", json=request).json()
            for method in ("analytic", "qp"):
                assert shown_alpha(page, method) == pytest.approx(answer[method]["alpha"], abs=1e-9), method
            alpha = answer["qp"]["alpha"]
            assert page.text_content("#alpha-qp") == ("– (infeasible)" if alpha is None else f"{alpha:.4f}")
            assert page.text_content("#status-qp") == answer["qp"]["status"]
            seen.add(alpha)
            checked += 1
    assert checked == len(moves) == 4
    assert len(seen) == 5 and None in seen, f"alpha did not change with the magnitude: {seen}"  # start + 4 moves
    assert not watch.errors, watch.errors
    watch.assert_local(base)
    page.close()


@pytest.mark.timeout(120)
def test_a_limit_broken_by_the_analytic_answer_is_marked(chrome, base):
    example = json.loads((EXAMPLES / f"{DEFAULT_EXAMPLE}.json").read_text())
    page = open_page(chrome, base)
    answer = httpx.post(base + "/v1/compare", json=expected_request(page, example), timeout=10).json()
    broken = [v["name"] for v in answer["analytic"]["violations"]]
    assert broken and not answer["qp"]["violations"]  # this example: the analytic breaks limits, the QP none
    # a broken limit is never shown as "optimal": the analytic column says limit_violated, in red
    assert answer["analytic"]["status"] == "limit_violated" and answer["qp"]["status"] == "optimal"
    assert page.text_content("#status-analytic") == "limit_violated"
    assert "limit_violated" in page.get_attribute("#status-analytic", "class")
    assert "do not command" in page.get_attribute("#status-analytic", "title")
    checked = 0
    for name in broken:
        row = page.locator(f'#col-analytic .bar-row[data-limit="{name}"]')
        assert row.count() == 1 and "over" in row.get_attribute("class"), name
        assert "over" not in page.locator(f'#col-qp .bar-row[data-limit="{name}"]').get_attribute("class"), name
        assert name in page.text_content("#violations-analytic")
        checked += 1
    assert checked == len(broken) == page.locator("#col-analytic .bar-row.over").count()
    assert page.locator("#col-qp .bar-row.over").count() == 0
    assert page.text_content("#violations-qp") == "every limit kept"
    page.close()


def _object_axes(quaternion, v):
    """v (world axes) in object axes: R^T v, R the object's orientation (w, x, y, z), computed here."""
    w, x, y, z = np.asarray(quaternion, dtype=float) / np.linalg.norm(quaternion)
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return rot.T @ np.asarray(v, dtype=float)


@pytest.mark.timeout(240)
def test_the_place_step_places_the_arms_and_loads_their_q_into_the_request(chrome, base):
    page = open_page(chrome, base)
    watch = Watch(page)
    assert page.is_visible("#place-step")
    request, answer = page.evaluate("[window.coopload.lastRequest, window.coopload.lastResponse]")
    done = updates(page)
    page.click("#place")
    page.wait_for_function("() => document.body.dataset.placements === '1'", timeout=180_000)
    wait_idle(page, done, timeout_ms=30_000)
    sent, placed = (page.evaluate(f"window.coopload.lastPlacement.{k}") for k in ("request", "response"))
    assert sent is not None and placed is not None, page.text_content("#place-report")
    # the placement request: each arm's robot and base, its grasp where it holds the object now (object
    # axes), no q
    checked = 0
    for arm, asked, now in zip(request["arms"], sent["arms"], answer["qp"]["arms"]):
        assert "q" not in asked and asked["robot"] == arm["robot"] and asked["base"] == arm["base"]
        assert asked["grasp"] == pytest.approx(_object_axes(request["object_orientation"], now["grasp"]), abs=1e-9)
        checked += 1
    assert checked == len(request["arms"]) == 2
    # the service's own answer to that request, and the page's request now holds its q
    direct = httpx.post(base + "/v1/placements", json=sent, timeout=120).json()
    shown = json.loads(page.input_value("#request-text"))
    compared = page.evaluate("window.coopload.lastRequest")
    for i, arm in enumerate(direct["arms"]):
        assert placed["arms"][i]["q"] == pytest.approx(arm["q"], abs=1e-9)
        assert shown["arms"][i]["q"] == compared["arms"][i]["q"] == placed["arms"][i]["q"]
        assert arm["placement"]["position_error"] <= 1e-3
    lines = page.locator("#place-report .placed-arm").all_text_contents()
    assert len(lines) == 2 and all("position error" in t and "mm" in t and "manipulability" in t for t in lines)
    assert page.input_value("#example") == ""  # the request is the placed one, no longer the example
    assert not watch.errors, watch.errors
    watch.assert_local(base)
    page.close()


@pytest.mark.timeout(180)
def test_the_capacity_inset_has_axes_in_newtons(chrome, base):
    if "/v1/capacity" not in httpx.get(base + "/openapi.json").json()["paths"]:
        pytest.skip("this service lists no POST /v1/capacity")
    page = open_page(chrome, base)
    page.wait_for_selector("#capacity-body svg", timeout=60_000)
    labels = page.locator("#capacity-body svg .axis-label").all_text_contents()
    assert labels == ["Fx [N]", "Fz [N]"]
    assert page.locator("#capacity-body svg .axis").count() == 2
    ticks = {axis: [float(t.replace("\u2212", "-")) for t in
                    page.locator(f"#capacity-body svg .tick-label[data-axis={axis}]").all_text_contents()]
             for axis in ("x", "z")}
    assert ticks["x"] == ticks["z"] and len(ticks["x"]) >= 2 and min(ticks["x"]) < 0 < max(ticks["x"])
    assert "[N], world axes, projected on x–z" in page.text_content("#capacity-body figcaption")
    page.close()


@pytest.mark.timeout(120)
def test_screenshot_on_a_laptop_screen(chrome, base):
    page = open_page(chrome, base)
    # everything fits a 1366 x 768 screen: no scrolling needed for two arms
    size = page.evaluate("[document.documentElement.scrollWidth, document.documentElement.scrollHeight]")
    assert size[0] <= VIEWPORT["width"] and size[1] <= VIEWPORT["height"], size
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / "compare-page.png"
    page.screenshot(path=str(path))
    assert path.stat().st_size > 10_000
    print(f"screenshot: {path}")
    page.close()


@pytest.mark.timeout(120)
def test_page_asks_for_the_token_and_sends_it(chrome):
    with serve(env={"COOPLOAD_TOKEN": TOKEN}) as port:
        base = f"http://127.0.0.1:{port}"
        page = chrome.new_page(viewport=VIEWPORT)
        watch = Watch(page)
        page.goto(base + "/")
        wait_idle(page, -1)  # start-up done: no update without a token
        assert page.is_visible("#token-form") and "token" in page.text_content("#error")
        assert not [u for u, _ in watch.requests if "/v1/" in u]  # nothing sent that could only be refused
        page.fill("#token", TOKEN)
        page.click("#token-form button")
        wait_idle(page, 0, timeout_ms=30_000)
        assert page.is_hidden("#token-form") and page.is_hidden("#error")
        assert shown_alpha(page, "qp") is not None
        v1 = [(u, auth) for u, auth in watch.requests if "/v1/" in u]
        assert len(v1) >= 3 and all(auth == f"Bearer {TOKEN}" for _, auth in v1), v1
        assert page.evaluate("sessionStorage.getItem('coopload.token')") == TOKEN
        assert not watch.errors, watch.errors
        watch.assert_local(base)
        page.close()
