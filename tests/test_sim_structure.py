"""The simulation's structure: scenarios one per file behind an explicit registry, and the
controller's allocation step (the hook an observed or recording run allocates through)."""

import importlib

import numpy as np
import pytest

pytest.importorskip("mujoco")

from coopload.sim import scenarios  # noqa: E402
from coopload.sim.scenario import Scenario, shortened  # noqa: E402
from coopload.sim.simulation import Simulation  # noqa: E402


def test_the_registry_lists_each_scenario_module_once_in_order():
    assert list(scenarios.REGISTRY) == ["paper", "link", "limits", "fragile", "plate", "squeeze", "carry", "regrasp"]
    assert scenarios.SCENARIOS == tuple(scenarios.REGISTRY)
    for name, factory in scenarios.REGISTRY.items():
        module = importlib.import_module(f"coopload.sim.scenarios.{name}")
        assert factory is module.scenario  # the factory lives in the scenario's own file
        sc = factory()
        assert isinstance(sc, Scenario) and sc.name == name and sc.runs


def test_importing_a_scenario_module_registers_nothing():
    before = dict(scenarios.REGISTRY)
    importlib.reload(importlib.import_module("coopload.sim.scenarios.squeeze"))
    assert scenarios.REGISTRY == before


def test_register_adds_a_scenario_and_get_finds_it(monkeypatch):
    monkeypatch.setattr(scenarios, "REGISTRY", dict(scenarios.REGISTRY))
    monkeypatch.setattr(scenarios, "SCENARIOS", scenarios.SCENARIOS)

    def mine():
        return shortened(scenarios.REGISTRY["paper"](), 1.0, 2.0, 3.0)
    scenarios.register("mine", mine)
    assert scenarios.SCENARIOS[-1] == "mine"
    got = scenarios.get("mine")
    assert (got.push_start, got.push_end, got.duration) == (1.0, 2.0, 3.0)
    with pytest.raises(KeyError):
        scenarios.get("nobody")


def test_only_an_observed_scenario_runs_through_a_session():
    from coopload.sim.observed import SessionSimulation

    assert [n for n in scenarios.SCENARIOS if scenarios.get(n).push_at == "link4"] == ["link"]
    link, paper = scenarios.get("link"), scenarios.get("paper")
    assert isinstance(link.simulation(link.runs[-1]), SessionSimulation)
    assert type(paper.simulation(paper.runs[-1])) is Simulation


class _Recording(Simulation):
    """The controller's own allocation through the AllocationStep hook, every call recorded."""

    def allocation_step(self):
        self.calls = []

        def step(ctrl, t, f_o, grasps, f_ext, rot):
            res = ctrl.allocate(f_o, grasps, f_ext, rot)
            self.calls.append((t, f_ext[0, 2], res.alpha))
            return res, f_ext
        return step


def test_the_allocation_step_sees_every_tick_and_changes_no_number():
    sc = shortened(scenarios.get("paper"), 0.1, 0.2, 0.25)
    run = next(r for r in sc.runs if r.name == "qp")
    plain = Simulation(sc, run).execute()
    sim = _Recording(sc, run)
    hooked = sim.execute()
    n = len(plain.t)
    assert len(sim.calls) == n == 250
    # the push is told to the allocation step from t = 0.1 s to 0.2 s, nothing before or after
    told = np.array([fz for _, fz, _ in sim.calls])
    t = np.array([t for t, _, _ in sim.calls])
    assert np.all(told[(t >= 0.1) & (t < 0.2)] == sc.push_force[2]) and np.all(told[(t < 0.1) | (t >= 0.2)] == 0)
    for field in ("error", "alpha", "torque", "applied", "internal", "internal_measured", "f_ext_used"):
        assert np.array_equal(getattr(plain, field), getattr(hooked, field), equal_nan=True), field
    assert np.array_equal(hooked.alpha, np.array([a for _, _, a in sim.calls], dtype=float), equal_nan=True)
