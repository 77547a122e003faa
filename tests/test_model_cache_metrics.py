"""The robot model cache's hits and misses in /metrics (``coopload_model_cache_lookups_total{result}``),
read from a scrape by prometheus-client's own parser."""

from __future__ import annotations

import dataclasses

from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from coopload.http.app import create_app
from coopload.robots import base
from coopload.robots.library import describe, pinocchio_model


def _lookups(c: TestClient) -> dict[str, float]:
    r = c.get("/metrics")
    assert r.status_code == 200
    out = {"hit": 0.0, "miss": 0.0}
    for family in text_string_to_metric_families(r.text):
        if family.name == "coopload_model_cache_lookups":
            for sample in family.samples:
                if sample.name.endswith("_total"):
                    out[sample.labels["result"]] = sample.value
    return out


def test_model_cache_hits_and_misses_are_counted_in_the_scrape(monkeypatch):
    monkeypatch.delenv("PROMETHEUS_MULTIPROC_DIR", raising=False)
    # a description of its own (another torque limit: another cache key), so the first lookup builds it
    iiwa = describe("iiwa14")
    desc = dataclasses.replace(iiwa, torque_limit=tuple(0.5 * x for x in iiwa.torque_limit or (100.0,) * 7))
    with TestClient(create_app(token=None)) as c:
        before = _lookups(c)
        first = pinocchio_model(desc)
        assert pinocchio_model(desc) is first and pinocchio_model(desc) is first  # then served from the cache
        after = _lookups(c)
    assert after["miss"] - before["miss"] == 1
    assert after["hit"] - before["hit"] == 2
    assert base.cache_lookup_hook is not None
