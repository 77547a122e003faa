"""Robot kinematics and dynamics from Pinocchio, on the bundled MJCF models.

The same MJCF file is loaded by MuJoCo in sim/; Pinocchio keeps its sites as
frames, so the "flange" site is the end-effector frame in both engines.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np
import pinocchio as pin

from .grasp import rotation_from_quaternion, wrench_rotation

ROBOTS = {"iiwa14": "iiwa14.xml"}
FLANGE = "flange"
TOOL_FRAME = "coopload_tool"
GRAVITY = np.array([0.0, 0.0, -9.81])


def model_path(robot: str) -> str:
    if robot not in ROBOTS:
        raise ValueError(f"unknown robot {robot!r}; available: {', '.join(ROBOTS)}")
    return str(resources.files("allocator") / "models" / ROBOTS[robot])


@lru_cache(maxsize=None)
def base_model(robot: str) -> pin.Model:
    """The robot's Pinocchio model (shared, read-only: copy before changing)."""
    return pin.buildModelFromMJCF(model_path(robot))


def robot_catalog() -> list[dict]:
    """Joints, limits and frames of every bundled robot (SI units)."""
    out = []
    for name in ROBOTS:
        m = base_model(name)
        joints = []
        for j in range(1, m.njoints):
            iq = m.joints[j].idx_q
            joints.append({
                "name": m.names[j],
                "position_limit": [float(m.lowerPositionLimit[iq]), float(m.upperPositionLimit[iq])],
                "torque_limit": float(m.effortLimit[m.joints[j].idx_v]),
            })
        frames = [f.name for f in m.frames if f.type in (pin.FrameType.OP_FRAME, pin.FrameType.BODY)]
        out.append({"name": name, "n_joints": m.nv, "joints": joints, "frames": frames,
                    "end_effector_frame": FLANGE, "model_file": ROBOTS[name],
                    "mass_kg": float(sum(i.mass for i in m.inertias))})
    return out


def pose_matrix(position, orientation_wxyz) -> pin.SE3:
    return pin.SE3(rotation_from_quaternion(orientation_wxyz), np.asarray(position, dtype=float))


@dataclass
class ArmState:
    """One arm at one instant, world axes.

    jacobian: 6 x n at the grasp point, rows linear then angular (LOCAL_WORLD_ALIGNED).
    bias: gravity + Coriolis joint torque b = C(q, dq) dq + g(q) [N*m].
    position, rotation: grasp frame in the world [m].
    """

    jacobian: np.ndarray
    bias: np.ndarray
    position: np.ndarray
    rotation: np.ndarray


class ArmKinematics:
    """An arm of a bundled robot, on a base pose, with a tool offset past the flange.

    Not thread-safe (it owns one pinocchio Data); make one per thread.
    """

    def __init__(self, robot: str, base: pin.SE3 | None = None, tool: pin.SE3 | None = None):
        self.robot = robot
        self.model = pin.Model(base_model(robot))
        self.base = base if base is not None else pin.SE3.Identity()
        flange = self.model.getFrameId(FLANGE)
        fr = self.model.frames[flange]
        placement = fr.placement * (tool if tool is not None else pin.SE3.Identity())
        self.frame = self.model.addFrame(
            pin.Frame(TOOL_FRAME, fr.parentJoint, flange, placement, pin.FrameType.OP_FRAME))
        # gravity seen from the base frame, so a tilted base gets the right bias
        self.model.gravity = pin.Motion(self.base.rotation.T @ GRAVITY, np.zeros(3))
        self.data = self.model.createData()
        self.r6_base = wrench_rotation(self.base.rotation)
        self.n = self.model.nv
        self.torque_limit = np.array(self.model.effortLimit, dtype=float)
        self.lock = threading.Lock()

    def state(self, q, dq=None) -> ArmState:
        q = np.asarray(q, dtype=float)
        dq = np.zeros(self.n) if dq is None else np.asarray(dq, dtype=float)
        m, d = self.model, self.data
        with self.lock:
            pin.computeJointJacobians(m, d, q)
            pin.updateFramePlacements(m, d)
            j_base = pin.getFrameJacobian(m, d, self.frame, pin.LOCAL_WORLD_ALIGNED)
            bias = pin.nonLinearEffects(m, d, q, dq)
            pose = self.base * d.oMf[self.frame]
        return ArmState(self.r6_base @ j_base, bias.copy(), pose.translation.copy(),
                        pose.rotation.copy())
