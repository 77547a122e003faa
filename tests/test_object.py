"""The object model (coopload/core/object.py, the request's ``object``): the hand checks of
docs/objects.md, the default desired_wrench, and errors that name their field."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from coopload.core.object import box_inertia, cylinder_inertia, inertia_problem, object_wrench
from coopload.service.allocate import allocate
from coopload.service.errors import format_validation_error
from coopload.service.schemas.allocation import AllocationRequest
from coopload.service.schemas.capacity import CapacityRequest

ARMS = [{"grasp": [-0.2, 0.0, 0.0]}, {"grasp": [0.2, 0.0, 0.0]}]
BOX = {"mass": 2.0, "shape": {"box": {"size": [0.4, 0.1, 0.2]}}}


def _request(**fields) -> AllocationRequest:
    return AllocationRequest.model_validate({"arms": ARMS, **fields})


def _errors(**fields) -> dict[str, str]:
    with pytest.raises(ValidationError) as info:
        _request(**fields)
    return {e["field"]: e["message"] for e in format_validation_error(info.value)}


def test_a_2_kg_box_at_rest_is_held_by_19_62_n_up():
    r = _request(object=BOX)
    assert r.desired_wrench.force == pytest.approx([0.0, 0.0, 19.62], abs=1e-12)
    assert r.desired_wrench.torque == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)


def test_accelerating_along_x_adds_m_a():
    r = _request(object=BOX, desired_acceleration={"linear": [1.0, 0.0, 0.0]})
    assert r.desired_wrench.force == pytest.approx([2.0, 0.0, 19.62], abs=1e-12)


def test_inertial_torque_is_i_alpha_plus_omega_cross_i_omega_in_world_axes():
    # the 2 kg box 0.4 x 0.1 x 0.2 m: Ixx = m (y^2 + z^2) / 12 = 2 * 0.05 / 12, Iyy = 2 * 0.2 / 12, Izz = 2 * 0.17 / 12
    ixx, iyy, izz = 2 * 0.05 / 12, 2 * 0.2 / 12, 2 * 0.17 / 12
    r = _request(object=BOX, desired_acceleration={"angular": [0.0, 0.0, 3.0]})
    assert r.desired_wrench.torque == pytest.approx([0.0, 0.0, 3.0 * izz], abs=1e-12)
    # turned 90 degrees about z: the box's x axis is the world's y, so alpha about world x meets Iyy
    q = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]
    r = _request(object=BOX, object_orientation=q, desired_acceleration={"angular": [2.0, 0.0, 0.0]})
    assert r.desired_wrench.torque == pytest.approx([2.0 * iyy, 0.0, 0.0], abs=1e-12)
    # gyroscopic term: omega = (1, 0, 1): omega x I omega = (0, Ixx - Izz, 0) (world = object axes)
    r = _request(object=BOX, desired_acceleration={"angular_velocity": [1.0, 0.0, 1.0]})
    assert r.desired_wrench.torque == pytest.approx([0.0, ixx - izz, 0.0], abs=1e-12)


def test_shape_inertias_by_hand():
    assert np.diag(box_inertia(12.0, [1.0, 2.0, 3.0])) == pytest.approx([13.0, 10.0, 5.0])
    assert np.diag(cylinder_inertia(4.0, 0.5, 3.0)) == pytest.approx([4 * (0.75 + 9) / 12] * 2 + [0.5])
    w = object_wrench(3.0, np.eye(3), np.eye(3), gravity=[0.0, 0.0, -1.62])  # on the Moon
    assert w == pytest.approx([0.0, 0.0, 4.86, 0.0, 0.0, 0.0])


def test_gravity_field_and_given_inertia():
    r = _request(object={"mass": 2.0, "gravity": [0.0, -9.81, 0.0]})
    assert r.desired_wrench.force == pytest.approx([0.0, 19.62, 0.0])
    r = _request(object={"mass": 1.0, "inertia": {"moments": [0.1, 0.2, 0.25]}},
                 desired_acceleration={"angular": [0.0, 1.0, 0.0]})
    assert r.desired_wrench.torque == pytest.approx([0.0, 0.2, 0.0])


def test_a_given_desired_wrench_wins_and_an_agreeing_acceleration_is_accepted():
    r = _request(object=BOX, desired_wrench={"force": [0.0, 0.0, 5.0]})
    assert r.desired_wrench.force == [0.0, 0.0, 5.0]
    r = _request(object=BOX, desired_wrench={"force": [2.0, 0.0, 19.62]}, desired_acceleration={"linear": [1, 0, 0]})
    assert r.desired_wrench.force == [2.0, 0.0, 19.62]


def test_errors_name_the_field():
    assert "greater than 0" in _errors(object={"mass": -2.0})["object.mass"]
    assert "not positive definite" in _errors(object={"mass": 1.0, "inertia": [[1, 0, 0], [0, -1, 0], [0, 0, 1]]})[
        "object.inertia"]
    assert "not symmetric" in _errors(object={"mass": 1.0, "inertia": [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]})[
        "object.inertia"]
    assert "triangle" in _errors(object={"mass": 1.0, "inertia": {"moments": [0.1, 0.1, 1.0]}})["object.inertia"]
    assert "exactly one shape" in _errors(object={"mass": 1.0, "shape": {}})["object.shape"]
    assert "needs 'object'" in _errors(desired_acceleration={"linear": [1, 0, 0]})["desired_acceleration"]
    msg = _errors(object=BOX, desired_wrench={"force": [0, 0, 19.62]},
                  desired_acceleration={"linear": [1, 0, 0]})["desired_acceleration"]
    assert "disagrees with desired_wrench" in msg and "(2, 0, 19.62)" in msg
    assert inertia_problem(np.diag([1.0, 2.0, 2.5])) is None


def test_the_allocation_holds_the_weight_and_capacity_takes_the_object():
    r = allocate(_request(object=BOX))
    assert np.sum([a.wrench.force for a in r.arms], axis=0) == pytest.approx([0.0, 0.0, 19.62], abs=1e-9)
    cap = CapacityRequest.model_validate({"arms": ARMS, "object": BOX, "disturbed": 0, "n_directions": 2,
                                          "polytope": False})
    assert cap.desired_wrench.force == pytest.approx([0.0, 0.0, 19.62])


def test_a_motion_whose_wrench_is_past_the_bounds_is_refused():
    heavy = {"mass": 1e4, "inertia": {"moments": [1e6, 1e6, 1e6]}}
    assert "exceeds" in _errors(object=heavy, desired_acceleration={"angular": [50, 0, 0]})["desired_acceleration"]


def test_a_session_tick_without_desired_wrench_holds_the_open_frames_object():
    from coopload.service.placement import placed
    from coopload.streaming.session import Session

    bases = [{"position": [0.0, -0.6, 0.0]}, {"position": [0.0, 0.6, 0.0]}]
    out = placed({"object": BOX, "object_position": [0.5, 0.0, 0.4],
                  "arms": [{"robot": "ur5", "base": b, "grasp": [0.0, y, 0.0]} for b, y in zip(bases, (-0.15, 0.15))]})
    session = Session({"arms": [{"robot": "ur5", "base": b} for b in bases], "object": BOX})
    tick = {"type": "tick", "seq": 0, "t": 0.0, "object_position": [0.5, 0.0, 0.4],
            "arms": [{"q": a["q"], "dq": [0.0] * 6, "tau": [0.0] * 6} for a in out["arms"]]}
    r = session.step(tick)  # the first tick: the observers start at zero, no disturbance yet
    assert np.asarray(r.object_wrench)[:3] == pytest.approx([0.0, 0.0, 19.62], abs=1e-9)
