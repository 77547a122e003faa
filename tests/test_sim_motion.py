"""The moving-object and regrasp scenarios (issue 21 items 4 and 5): each run in full (their
timelines are a few seconds) and judged on the simulation's own metrics; metrics.json's shape
through ``coopload simulate``'s ``experiment.run`` on a shortened timeline."""

import json
import os

import numpy as np
import pytest

pytest.importorskip("mujoco")

from coopload.bounds import MIN_SHARE  # noqa: E402
from coopload.sim.experiment import RunOptions, run  # noqa: E402
from coopload.sim.scenarios import get  # noqa: E402
from coopload.sim.metrics import peak_position_error, run_metrics  # noqa: E402
from coopload.sim.scenarios.carry import PathController  # noqa: E402

AXES = ("x", "y", "z", "roll", "pitch", "yaw")


@pytest.fixture(scope="module")
def carry_runs():
    """The carry scenario's none and qp runs in full (6 s each): (scenario, {run: RunResult})."""
    sc = get("carry")
    return sc, {spec.name: sc.simulation(spec).execute() for spec in sc.runs if spec.name in ("none", "qp")}


@pytest.fixture(scope="module")
def regrasp_run():
    """The regrasp scenario's qp run in full (4.8 s): (scenario, simulation, RunResult)."""
    sc = get("regrasp")
    sim = sc.simulation(sc.runs[-1])
    return sc, sim, sim.execute()


def test_carry_feed_forward_is_the_object_models_inertial_wrench():
    sc = get("carry")
    sim = sc.simulation(sc.runs[-1])
    ctrl = sim.ctrl
    assert isinstance(ctrl, PathController)
    a = np.array([0.1, -0.2, 0.3])
    assert np.allclose(ctrl.inertial_wrench(a), np.r_[ctrl.mass * a, 0.0, 0.0, 0.0], atol=1e-12)
    path = sc.path()
    assert path.length == pytest.approx(0.5, abs=1e-12)
    p, v, acc = path.at(path.t0 + 0.5 * path.duration)  # mid-path: half way, at full speed
    assert np.allclose(p, 0.5 * (np.array(path.start) + np.array(path.goal)))
    assert np.linalg.norm(v) == pytest.approx(1.875 * 0.5 / path.duration) and np.allclose(acc, 0.0, atol=1e-12)
    assert sc.path_t0 < sc.push_start < sc.push_end < sc.path_t0 + sc.path_duration  # pushed mid-path


def test_carry_qp_peak_error_during_the_push_is_at_most_a_tenth_of_the_uncompensated(carry_runs):
    sc, runs = carry_runs
    assert sc.window == (sc.push_start, sc.push_end) == (2.5, 3.5)
    peaks = {name: peak_position_error(sc, r) for name, r in runs.items()}
    assert peaks["none"] > 0.02  # the push is felt: 25 N on the 501 N/m object stiffness
    assert peaks["qp"] <= 0.1 * peaks["none"]
    assert np.max(np.linalg.norm(runs["qp"].error[:, :3], axis=1)) < 1e-3  # the path itself is tracked
    qp = run_metrics(sc, runs["qp"], sc.torque_limits)
    assert qp["alpha"]["min"] == pytest.approx(1.0) and qp["max_torque_excess_Nm"] == 0.0


def test_regrasp_share_schedule_reaches_the_least_share_a_request_takes():
    sc = get("regrasp")
    assert sc.share_at(0.0) == 1.0 and sc.share_at(sc.duration) == 1.0
    assert sc.share_at(sc.ramp_down_at + sc.ramp_s) == pytest.approx(MIN_SHARE)
    assert sc.share_at(0.5 * (sc.release_at + sc.regrasp_at)) == pytest.approx(MIN_SHARE)
    assert sc.ramp_down_at + sc.ramp_s <= sc.release_at < sc.regrasp_at


def test_regrasp_holds_the_plate_within_a_millimetre_and_the_ratings(regrasp_run):
    sc, sim, r = regrasp_run
    qp = run_metrics(sc, r, sc.torque_limits)
    assert sc.window == (sc.ramp_down_at, sc.regrasp_at + sc.ramp_s)  # the whole transition
    assert peak_position_error(sc, r) <= 1e-3
    assert max(qp["max_torque_ratio"].values()) <= 1.0 and qp["saturated_ticks"] == 0
    assert max(qp["max_applied_torque_ratio"].values()) <= 1.0
    assert sim.step.excursion == pytest.approx(0.03, abs=0.005)  # lifted 3 cm and back
    assert sim.step.regrasp_offset < 5e-4  # grasps again where it let go


def test_regrasp_lets_go_unloaded_and_takes_its_share_back(regrasp_run):
    sc, sim, r = regrasp_run
    t, arm = r.t, sc.regrasp_arm
    weld = np.linalg.norm(r.weld_wrench[:, arm, :3], axis=1)  # arm-3's weld force on the plate [N]
    k_release = int(round(sc.release_at / (t[1] - t[0])))
    share = sorted(a.arms[arm].mass_share for a in sim.step.allocators.values())
    assert share[0] == pytest.approx(MIN_SHARE) and share[-1] == 1.0  # the shares given to the allocator
    assert weld[: k_release - 1000].min() > 10.0  # a third of the 42 N plate before the ramp
    assert weld[k_release - 1] < 0.1  # ramped to zero before the release
    off = (t >= sc.release_at + 0.01) & (t < sc.regrasp_at)
    assert np.all(weld[off] == 0.0)  # the weld is off
    assert weld[-1] > 10.0  # and its share is back


@pytest.mark.parametrize("name, duration", [("carry", 4.0), ("regrasp", 2.0)])
def test_simulate_writes_metrics_json_in_the_common_shape(tmp_path, name, duration):
    """Through ``coopload simulate``'s ``experiment.run`` (a shortened timeline): metrics.json's
    ``runs.<run>.max_abs_error`` as for every scenario, the scenario's own entry and figure."""
    out = str(tmp_path / name)
    metrics = run(name, out, RunOptions(runs=("qp",), duration=duration, frames=False, progress=False))
    with open(os.path.join(out, "metrics.json")) as fh:
        written = json.load(fh)
    m = written["runs"]["qp"]
    assert set(m["max_abs_error"]) == set(AXES) and m["real_time_factor"] > 0 and "max_torque_ratio" in m
    assert name in written and written[name]["peak_position_error_m"]["qp"] >= 0.0
    own = {"carry": "path", "regrasp": "transition"}[name]
    assert os.path.isfile(os.path.join(out, metrics["figures"][own]["files"][0]))
