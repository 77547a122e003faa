"""Ticks straight from a robot's own state: libfranka's ``RobotState`` and ur_rtde's receive (and
control) interfaces. No vendor package is imported: any object with those attributes or methods works
(pylibfranka's or franky's ``RobotState``, a recorded state, a test double).

Signs and frames (coopload's, the paper's: ``M ddq + C dq + g = tau + tau_ext``, tau_ext and F_ext what
the *environment applies to the robot*; a tick's ``tau`` is the measured joint torque, grasp load
included, and ``wrist_wrench`` the wrench the arm applies to the object, world axes; see docs/robot-state.md):

- libfranka ``tau_J`` (link-side torque sensors) is the tick's ``tau`` as it is. ``tau_ext_hat_filtered``
  and ``O_F_ext_hat_K`` are Franka's own estimates with the opposite sign ("forces applied by the robot
  to the environment are positive", robot_state.h), ``O_F_ext_hat_K`` in base axes at the stiffness
  frame K: ``franka_external`` gives them in coopload's sign and world axes, to check the session's.
- ur_rtde ``getActualQ``/``getActualQd`` are q, dq. The tick's ``tau`` is the joint torque the motors
  apply: the currents (``getActualCurrent``, A) times the torque constants you give (N*m/A per joint,
  from your robot's documentation), or URScript's ``get_joint_torques`` (``RTDEControlInterface
  .getJointTorques``), which UR corrects by the torque the robot needs to move itself, given back here
  with ``model_torque(q, dq)`` (e.g. ``model_torque_for`` below: C dq + g of coopload's model).
  ``getActualTCPForce`` is the wrench at the TCP in base axes: ``ur_external`` rotates it to world axes.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

__all__ = ["tick", "franka_arm", "franka_external", "ur_arm", "ur_external", "model_torque_for"]


def _vector(values, n: int, name: str) -> list[float]:
    """``values`` as n finite floats; ValueError naming the field otherwise."""
    try:
        v = [float(x) for x in values]
    except (TypeError, ValueError):
        raise ValueError(f"{name}: not a sequence of numbers") from None
    if len(v) != n:
        raise ValueError(f"{name}: {len(v)} entries; expected {n}")
    if not all(map(math.isfinite, v)):
        raise ValueError(f"{name}: not finite")
    return v


def _wrench(v6) -> dict:
    return {"force": list(v6[:3]), "torque": list(v6[3:6])}


def _rotate(v6: list[float], rotation) -> list[float]:
    if rotation is None:
        return v6
    r = np.asarray(rotation, dtype=float)
    if r.shape != (3, 3):
        raise ValueError("base_rotation: a 3 x 3 rotation matrix (world <- base)")
    return (r @ v6[:3]).tolist() + (r @ v6[3:6]).tolist()


def tick(seq: int, t: float, arms: Sequence[dict], object_position: Sequence[float],
         desired_wrench: dict | None = None, object_orientation: Sequence[float] | None = None) -> dict:
    """A session tick (SessionTick's fields) from per-arm samples (``franka_arm``, ``ur_arm``)."""
    out = {"seq": int(seq), "t": float(t), "object_position": _vector(object_position, 3, "object_position"),
           "arms": list(arms)}
    if desired_wrench is not None:
        out["desired_wrench"] = desired_wrench
    if object_orientation is not None:
        out["object_orientation"] = _vector(object_orientation, 4, "object_orientation")
    return out


def franka_arm(state, wrist_wrench: dict | None = None) -> dict:
    """One arm's sample from a libfranka ``RobotState``: q [rad], dq [rad/s], tau = tau_J [N*m].
    ``wrist_wrench``: a measured wrench the arm applies to the object (world axes, at the grasp), e.g.
    from a wrist F/T sensor; None: the session uses the wrench it commanded. (Not ``O_F_ext_hat_K``:
    it holds every contact, so a collision would be taken for grasp load; see docs/robot-state.md.)"""
    arm = {"q": _vector(state.q, 7, "RobotState.q"), "dq": _vector(state.dq, 7, "RobotState.dq"),
           "tau": _vector(state.tau_J, 7, "RobotState.tau_J")}
    if wrist_wrench is not None:
        arm["wrist_wrench"] = wrist_wrench
    return arm


def franka_external(state, base_rotation=None) -> dict:
    """Franka's own estimates in coopload's sign (what the environment applies to the robot):
    ``tau_ext`` = -tau_ext_hat_filtered [N*m]; ``wrench`` = -O_F_ext_hat_K at the stiffness frame K,
    in world axes (``base_rotation``: world <- robot base, 3 x 3; None: the base is world-aligned)."""
    tau = _vector(state.tau_ext_hat_filtered, 7, "RobotState.tau_ext_hat_filtered")
    f = _vector(state.O_F_ext_hat_K, 6, "RobotState.O_F_ext_hat_K")
    return {"tau_ext": [-x for x in tau], "wrench": _wrench(_rotate([-x for x in f], base_rotation))}


def ur_arm(receive, torque_constants: Sequence[float] | None = None, control=None,
           model_torque: Callable | None = None, wrist_wrench: dict | None = None) -> dict:
    """One arm's sample from ur_rtde: q = getActualQ() [rad], dq = getActualQd() [rad/s], and tau:

    - ``torque_constants`` (6, N*m/A): tau = k_t * getActualCurrent();
    - else ``control`` (an RTDEControlInterface) and ``model_torque(q, dq)``: tau =
      control.getJointTorques() + model_torque(q, dq) (URScript corrects get_joint_torques by the
      torque the robot needs to move itself; this puts it back, from coopload's model)."""
    q = _vector(receive.getActualQ(), 6, "getActualQ()")
    dq = _vector(receive.getActualQd(), 6, "getActualQd()")
    if torque_constants is not None:
        k = _vector(torque_constants, 6, "torque_constants")
        i = _vector(receive.getActualCurrent(), 6, "getActualCurrent()")
        tau = [a * b for a, b in zip(k, i)]
    elif control is not None and model_torque is not None:
        corrected = _vector(control.getJointTorques(), 6, "getJointTorques()")
        own = _vector(model_torque(q, dq), 6, "model_torque(q, dq)")
        tau = [a + b for a, b in zip(corrected, own)]
    else:
        raise ValueError("tau: give torque_constants (N*m/A, one per joint) for the currents, or control "
                         "(RTDEControlInterface) and model_torque for getJointTorques()")
    arm = {"q": q, "dq": dq, "tau": tau}
    if wrist_wrench is not None:
        arm["wrist_wrench"] = wrist_wrench
    return arm


def ur_external(receive, base_rotation=None) -> dict:
    """getActualTCPForce() (the wrench at the TCP, base axes) in world axes: ``{"wrench": ...}``."""
    f = _vector(receive.getActualTCPForce(), 6, "getActualTCPForce()")
    return {"wrench": _wrench(_rotate(f, base_rotation))}


def model_torque_for(robot: str, base: dict | None = None) -> Callable:
    """``(q, dq) -> C(q, dq) dq + g(q)`` [N*m] of a robot coopload knows (its model, base pose
    ``{"position", "orientation"}``: gravity in the base's axes), for ``ur_arm``'s ``model_torque``."""
    from coopload.robots.kinematics import ArmKinematics, pose_matrix

    pose = None if base is None else pose_matrix(base["position"], base.get("orientation", [1.0, 0.0, 0.0, 0.0]))
    kin = ArmKinematics(robot, pose) if pose is not None else ArmKinematics(robot)
    return lambda q, dq: kin.state(np.asarray(q, dtype=float), np.asarray(dq, dtype=float)).bias.tolist()
