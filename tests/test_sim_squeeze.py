"""The squeeze scenario (issue 12): a box held by two friction pads, the paper's push, analytic against QP."""

import numpy as np
import pytest

from coopload.core.contact import ROW_LABELS
from coopload.sim.scenarios import get, shortened
from coopload.sim.scenarios.squeeze import ANALYTIC, QP, REST, SqueezeScene, pad_specs, slip, squeeze_metrics

PUSH = (1.5, 2.3)  # [s]: a shortened push; the box is held still from t = 0 (start = goal)
CREEP_BOUND_MM = 1e-6  # at rest, over the push window (noslip on; without it MuJoCo creeps ~1e-2 mm here)


@pytest.fixture(scope="module")
def runs():
    sc = shortened(get("squeeze"), *PUSH, PUSH[1])
    out = {}
    for spec in sc.runs:
        sim = sc.simulation(spec)
        r = sim.execute()
        out[spec.name] = (sim, r, squeeze_metrics(sc, sim.series, r))
    return sc, out


def test_creep_at_rest_is_negligible(runs):
    """No push: each pad stays put on the box (MuJoCo's own creep), the grip at its minimum."""
    sc, out = runs
    sim, r, m = out[REST]
    checked = 0
    for arm in ("arm1", "arm2"):
        assert m["slip_mm"]["max"][arm] < CREEP_BOUND_MM
        assert m["creep_before_push_mm"][arm] < CREEP_BOUND_MM
        # the rest grip presses with min_normal_force (above weight / (2 mu): friction has a margin)
        f = m["normal_force_N"][arm]
        assert f["min"] == pytest.approx(sc.squeeze_config.min_normal_force, rel=1e-3)
        assert m["measured_inside_cone_ticks"][arm] == m["ticks_in_window"]
        checked += 1
    assert checked == 2
    assert m["box_max_abs_error"]["position_m"] < 1e-6


def test_qp_holds_where_analytic_slips(runs):
    """The paper's allocation on the rest grip loses the box; the QP's slip is >= 10x smaller, in the cone."""
    sc, out = runs
    _, _, ma = out[ANALYTIC]
    _, _, mq = out[QP]
    n = mq["ticks_in_window"]
    assert n == int(round((PUSH[1] - PUSH[0]) / 0.001))
    checked = 0
    for arm in ("arm1", "arm2"):
        assert mq["slip_mm"]["max"][arm] <= ma["slip_mm"]["max"][arm] / 10.0
        assert mq["slip_mm"]["max"][arm] < 1e-3  # [mm]
        # every tick, both what the QP commands and what MuJoCo measures at the pad are in the cone
        assert mq["commanded_inside_cone_ticks"][arm] == n
        assert mq["measured_inside_cone_ticks"][arm] == n
        checked += 1
    assert checked == 2
    # the analytic run commands a wrench outside the cone (friction on the pushed pad) and slips off
    assert ma["min_margin_commanded"]["arm1"]["value"] < -1.0
    assert max(ma["slip_mm"]["max"].values()) > 10.0
    assert ma["box_max_abs_error"]["position_m"] > 100 * mq["box_max_abs_error"]["position_m"]


def test_qp_presses_harder_than_the_rest_grip(runs):
    """The push needs more normal force than the rest grip: the QP's lambda squeezes, by the CoP row."""
    sc, out = runs
    sim, r, m = out[QP]
    fmin = sc.squeeze_config.min_normal_force
    win = (r.t >= PUSH[0] + 0.1) & (r.t < PUSH[1])
    cmd = sim.series.commanded[win, :, 2]
    assert np.all(cmd > 2.0 * fmin)
    # pad 2 carries the compensating moment 25 N x box width; its centre-of-pressure row binds
    width = sc.squeeze_config.rod_size[0]
    need = 25.0 * width / sc.squeeze_config.pad_half_size[0]
    assert np.median(cmd[:, 1]) == pytest.approx(need, rel=0.02)
    rows = {ROW_LABELS[k] for k in np.unique(sim.series.row_commanded[win, 1])}
    assert rows == {"cop_x+"} or rows == {"cop_x-"}


def test_contact_spec_matches_the_geometry():
    """The spec given to the allocator is the compiled scene's pads: centre, normal, axes, size, mu."""
    scene = SqueezeScene()
    cfg = scene.cfg
    specs = scene.contact_specs()
    assert specs == pad_specs(cfg)
    geo = scene.pad_geometry()
    checked = 0
    depth = cfg.contact.preload_depth
    for g, s, r in zip(geo, specs, cfg.grasp_points()):
        # the pad's face centre is the grasp point (within the start's preload), its normal points into the box
        assert np.allclose(g.centre, r - depth * np.sign(r[0]) * np.array([1.0, 0, 0]), atol=1e-9)
        assert np.allclose(g.normal, s.normal, atol=1e-9)
        assert np.allclose(g.axes[0], s.frame[:, 0], atol=1e-9)  # the pad's x edge = the tangent
        assert np.allclose(np.abs(g.axes[1]), np.abs(s.frame[:, 1]), atol=1e-9)
        assert np.allclose(g.half_size, s.half_size)
        assert g.mu == g.box_mu == s.mu
        assert g.condim == cfg.contact.condim
        # the pad lies on the box's face
        assert abs(abs(g.centre[0]) - cfg.rod_size[0] / 2) <= depth + 1e-9
        checked += 1
    assert checked == 2


def test_slip_is_tangential_only():
    """Moving a pad along its normal is no slip; along the face it is, in mm."""
    specs = pad_specs(SqueezeScene().cfg)
    pad_box = np.zeros((3, 2, 3))
    pad_box[1, 0] = [0.004, 0.0, 0.0]  # pad 1 pressed 4 mm in along its normal (x)
    pad_box[2, 0] = [0.004, 0.003, 0.0]  # and 3 mm along y
    pad_box[2, 1] = [0.0, 0.0, -0.002]  # pad 2 2 mm down its face
    s = slip(specs, pad_box, 0, 3)
    assert np.allclose(s, [[0.0, 0.0], [0.0, 0.0], [3.0, 2.0]])



def test_squeeze_runs_only_on_its_own_pair():
    """Another team is refused with the field named (the CLI's exit 2), not a traceback."""
    from coopload.sim.scene import SceneError

    with pytest.raises(SceneError, match="robots"):
        get("squeeze", ("panda", "panda"))
