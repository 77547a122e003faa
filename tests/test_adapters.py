"""Ticks from libfranka's RobotState and ur_rtde's interfaces (coopload/client/adapters.py), tested on
synthetic state records of those exact shapes (duck-typed; no vendor package): a Panda and a UR5 at
rest, one pushed by a known external wrench. The session built from the adapters' ticks finds that
wrench, and the robots' own estimates, read in coopload's sign, equal it: the sign conventions hold."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from coopload.client import adapters
from coopload.robots.kinematics import ArmKinematics, pose_matrix
from coopload.streaming.session import Session

BASES = [{"position": [-0.5, 0.0, 0.0]}, {"position": [0.5, 0.0, 0.0]}]
Q_PANDA = [0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]
Q_UR5 = [0.3, -1.2, 1.5, -0.3, 1.2, 0.2]
F_EXT = np.array([2.0, -4.0, 12.0, 0.3, 0.2, -0.1])  # the environment on the arm at its grasp, world axes
NO_LOAD = {"force": [0.0, 0.0, 0.0], "torque": [0.0, 0.0, 0.0]}  # the synthetic arms hold nothing
K_T = [11.0, 11.0, 11.0, 4.0, 4.0, 4.0]  # synthetic torque constants [N*m/A], for the test only


def _spec() -> dict:
    return {"arms": [{"name": "panda", "robot": "panda", "base": BASES[0]},
                     {"name": "ur", "robot": "ur5", "base": BASES[1]}],
            "observer": {"gain": 50.0, "threshold": 0.3}}


def _states(pushed: int):
    """(libfranka RobotState, ur_rtde receive, ur_rtde control) at rest; arm ``pushed`` under F_EXT:
    tau = g(q) - J^T F_ext (M ddq + C dq + g = tau + tau_ext)."""
    kins = [ArmKinematics(r, pose_matrix(b["position"], [1, 0, 0, 0])) for r, b in zip(("panda", "ur5"), BASES)]
    states = [k.state(q) for k, q in zip(kins, (Q_PANDA, Q_UR5))]
    ext = [st.jacobian.T @ F_EXT if i == pushed else np.zeros(len(st.bias)) for i, st in enumerate(states)]
    tau = [st.bias - e for st, e in zip(states, ext)]
    push = F_EXT if pushed == 0 else np.zeros(6)
    franka = SimpleNamespace(q=np.array(Q_PANDA), dq=np.zeros(7), tau_J=tau[0],
                             tau_ext_hat_filtered=tuple(ext[0] * -1.0),  # robot on environment: positive
                             O_F_ext_hat_K=list(-push))
    tcp = F_EXT if pushed == 1 else np.zeros(6)
    receive = SimpleNamespace(getActualQ=lambda: list(Q_UR5), getActualQd=lambda: [0.0] * 6,
                              getActualCurrent=lambda: list(tau[1] / np.array(K_T)),
                              getActualTCPForce=lambda: list(tcp))
    control = SimpleNamespace(getJointTorques=lambda: list(tau[1] - states[1].bias))  # URScript: own dynamics off
    return franka, receive, control, states


def _obj(states) -> list[float]:
    return (0.5 * (states[0].position + states[1].position)).tolist()


@pytest.mark.parametrize("pushed", [0, 1])
def test_adapter_ticks_find_the_push_and_the_robots_estimates_agree_in_sign(pushed):
    franka, receive, control, states = _states(pushed)
    s = Session(_spec())
    for k in range(100):
        arms = [adapters.franka_arm(franka, wrist_wrench=NO_LOAD), adapters.ur_arm(receive, torque_constants=K_T,
                                                                                wrist_wrench=NO_LOAD)]
        r = s.step(adapters.tick(k, 0.005 * k, arms, _obj(states), desired_wrench={"force": [0.0, 0.0, 20.0]}))
    assert [a.hit for a in r.arms] == [pushed == 0, pushed == 1]
    np.testing.assert_allclose(r.arms[pushed].disturbance, F_EXT, atol=1e-9)
    est = adapters.franka_external(franka)
    ur = adapters.ur_external(receive)["wrench"]
    w = adapters.franka_external(franka)["wrench"]
    franka_wrench = np.array(w["force"] + w["torque"])
    ur_wrench = np.array(ur["force"] + ur["torque"])
    # the robots' own estimates, in coopload's sign: the environment on the arm (tau_ext = J^T F_ext)
    np.testing.assert_allclose(est["tau_ext"], states[0].jacobian.T @ (F_EXT if pushed == 0 else np.zeros(6)),
                               atol=1e-12)
    np.testing.assert_allclose(franka_wrench if pushed == 0 else ur_wrench, r.arms[pushed].disturbance, atol=1e-9)


def test_ur_torque_from_get_joint_torques_and_the_model_equals_the_currents():
    _, receive, control, _ = _states(1)
    a = adapters.ur_arm(receive, torque_constants=K_T)
    b = adapters.ur_arm(receive, control=control, model_torque=adapters.model_torque_for("ur5", BASES[1]))
    np.testing.assert_allclose(a["tau"], b["tau"], atol=1e-9)
    assert a["q"] == Q_UR5 and a["dq"] == [0.0] * 6


def test_base_rotation_turns_the_estimates_into_world_axes():
    franka, receive, _, _ = _states(0)
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # base turned 90 deg about z
    w = adapters.franka_external(franka, base_rotation=rz)["wrench"]
    np.testing.assert_allclose(w["force"], rz @ F_EXT[:3], atol=1e-12)
    np.testing.assert_allclose(w["torque"], rz @ F_EXT[3:], atol=1e-12)


def test_bad_state_records_name_the_field():
    franka, receive, _, _ = _states(0)
    with pytest.raises(ValueError, match=r"RobotState\.q: 6 entries; expected 7"):
        adapters.franka_arm(SimpleNamespace(**{**vars(franka), "q": franka.q[:6]}))
    with pytest.raises(ValueError, match=r"RobotState\.tau_J: not finite"):
        adapters.franka_arm(SimpleNamespace(**{**vars(franka), "tau_J": [float("nan")] * 7}))
    with pytest.raises(ValueError, match=r"^tau: give torque_constants"):
        adapters.ur_arm(receive)
    with pytest.raises(ValueError, match=r"getActualTCPForce\(\): 5 entries"):
        adapters.ur_external(SimpleNamespace(getActualTCPForce=lambda: [0.0] * 5))
