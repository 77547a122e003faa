"""Robot kinematics and dynamics from Pinocchio, for any robot of the library.

A robot is a ``library.RobotDescription`` (bundled, or registered in the store) or its name;
its reduced Pinocchio model has a frame named "flange" at the chosen end effector (for the
bundled MJCF, the "flange" site, which MuJoCo in coopload/sim/ reads from the same file).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from operator import le

import numpy as np
import pinocchio as pin

from coopload.core.grasp import rotation_from_quaternion, wrench_rotation
from coopload.robots.base import CONTINUOUS_RANGE
from coopload.robots.library import FLANGE, RobotDescription, bundled, catalog_entry, describe, frame_jacobian, pinocchio_model

#: Bundled robots and their description files (kept for the callers that read the file by name).
ROBOTS = {name: d.path for name, d in bundled().items()}
TOOL_FRAME = "coopload_tool"
GRAVITY = np.array([0.0, 0.0, -9.81])
#: A joint may sit this far past a position limit [rad or m] and still count as on it (a value read
#: back from a controller that clamps to the limit, after a float round trip).
POSITION_TOL = 1e-6


def model_path(robot: str) -> str:
    """The description file of a bundled robot."""
    b = bundled()
    if robot not in b:
        raise ValueError(f"unknown robot {robot!r}; available: {', '.join(b)}")
    return b[robot].path


def base_model(robot: str | RobotDescription) -> pin.Model:
    """The robot's reduced Pinocchio model (shared, read-only: copy before changing)."""
    return pinocchio_model(robot if isinstance(robot, RobotDescription) else describe(robot))


def robot_catalog(store=None) -> list[dict]:
    """Catalog entries (joints, limits [rad, N*m], frames, mass [kg], source) of every robot:
    bundled first, then the store's registered ones, as stored at registration (no model built)."""
    from coopload.robots import store as registry  # SQLAlchemy: loaded when the store is asked

    store = store if store is not None else registry.default_store()
    return [catalog_entry(d) for d in bundled().values()] + store.catalogs()


def pose_matrix(position, orientation_wxyz) -> pin.SE3:
    return pin.SE3(rotation_from_quaternion(orientation_wxyz), np.asarray(position, dtype=float))


@dataclass
class ArmState:
    """One arm at one instant, world axes.

    jacobian: 6 x n at the grasp point, rows linear then angular (LOCAL_WORLD_ALIGNED).
    bias: gravity + Coriolis joint torque b = C(q, dq) dq + g(q) [N*m], tool mass included.
    position, rotation: grasp frame in the world [m].
    """

    jacobian: np.ndarray
    bias: np.ndarray
    position: np.ndarray
    rotation: np.ndarray


class ArmKinematics:
    """An arm of any library robot, on a base pose, with a tool past the flange.

    robot: a name (bundled or registered) or a RobotDescription.
    base: base pose in the world; tool: grasp frame relative to the flange.
    tool_mass [kg] and tool_com [m, in the tool frame]: a rigid tool whose weight the bias includes
    (a point mass added to the flange's body).
    Not thread-safe for concurrent ``state`` calls beyond its lock; make one per thread.
    """

    def __init__(self, robot: str | RobotDescription, base: pin.SE3 | None = None, tool: pin.SE3 | None = None,
                 tool_mass: float = 0.0, tool_com=None):
        desc = robot if isinstance(robot, RobotDescription) else describe(robot)
        self.robot = desc.name
        self.description = desc
        self.model = pin.Model(pinocchio_model(desc))
        self.base = base if base is not None else pin.SE3.Identity()
        flange = self.model.getFrameId(FLANGE)
        fr = self.model.frames[flange]
        tool = tool if tool is not None else pin.SE3.Identity()
        placement = fr.placement * tool
        self.frame = self.model.addFrame(
            pin.Frame(TOOL_FRAME, fr.parentJoint, flange, placement, pin.FrameType.OP_FRAME))
        if tool_mass:
            com = np.zeros(3) if tool_com is None else np.asarray(tool_com, dtype=float)
            j = fr.parentJoint
            self.model.inertias[j] = self.model.inertias[j] + placement.act(
                pin.Inertia(float(tool_mass), com, np.zeros((3, 3))))
        # The base pose is folded into the model (joints and frames hung from the universe), so
        # Pinocchio's world is the request's world: no rotation of J or of the pose per tick.
        m = self.model
        for j in range(1, m.njoints):
            if m.parents[j] == 0:
                m.jointPlacements[j] = self.base * m.jointPlacements[j]
        for f in m.frames:
            if f.parentJoint == 0 and f.name != "universe":
                f.placement = self.base * f.placement
        m.gravity = pin.Motion(GRAVITY, np.zeros(3))
        self.data = m.createData()
        self.r6_base = wrench_rotation(self.base.rotation)
        self.n = self.model.nv
        self._position_limits(desc)
        self.torque_limit = np.array(self.model.effortLimit, dtype=float)
        self.torque_limits = tuple(float(x) for x in self.torque_limit)  # as ArmConfig takes them
        self._zero = np.zeros(self.n)
        # The grasp frame's placement is updated in place by every Jacobian call: keep a view of
        # its translation (a reference into self.data), so each tick copies 3 numbers.
        self._placement = self.data.oMf[self.frame]
        self._position = self._placement.translation
        self.lock = threading.Lock()

    def _position_limits(self, desc: RobotDescription) -> None:
        """q's bounds per joint (model order), POSITION_TOL included; a continuous joint has none."""
        m = self.model
        joints = [m.joints[j] for j in range(1, m.njoints)]
        self.joint_names = tuple(m.names[j] for j in range(1, m.njoints))
        self.prismatic = tuple("Prismatic" in jm.shortname() or jm.shortname().startswith("JointModelP")
                               for jm in joints)
        lo = np.array([m.lowerPositionLimit[jm.idx_q] for jm in joints], dtype=float)
        hi = np.array([m.upperPositionLimit[jm.idx_q] for jm in joints], dtype=float)
        # coopload.robots.description reads a URDF continuous joint as revolute within exactly +-2 pi
        # (the registered text keeps no other trace of it): those bounds are no limit
        continuous = (desc.source == "user") & (lo == -CONTINUOUS_RANGE) & (hi == CONTINUOUS_RANGE)
        lo[continuous], hi[continuous] = -np.inf, np.inf
        self.position_limit = (lo, hi)
        # as Python floats: a handful of comparisons per tick are cheaper than ufuncs on 7 numbers
        self._q_lo, self._q_hi = (lo - POSITION_TOL).tolist(), (hi + POSITION_TOL).tolist()

    def joints_past_limits(self, q) -> list[int]:
        """Indices of the joints of q [rad or m] past their position limits (POSITION_TOL allowed)."""
        values = q.tolist() if isinstance(q, np.ndarray) else q
        if all(map(le, self._q_lo, values)) and all(map(le, values, self._q_hi)):  # the usual case
            return []
        return [j for j, (x, lo, hi) in enumerate(zip(values, self._q_lo, self._q_hi)) if not lo <= x <= hi]

    def jacobian_bias_position(self, q, dq=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The hot path's part of ``state``: (J 6 x n, C order; b [N*m], n; grasp position [m], 3),
        world axes. q, dq: n joint positions [rad or m] and velocities (None: at rest)."""
        with self.lock:
            return self._compute(q, dq)

    def state(self, q, dq=None) -> ArmState:
        """J, b, grasp position and rotation at (q, dq); see ``ArmState``."""
        with self.lock:
            jac, bias, pos = self._compute(q, dq)
            return ArmState(jac, bias, pos, self._placement.rotation.copy())

    def _compute(self, q, dq):
        q = np.asarray(q, dtype=float)
        dq = self._zero if dq is None else np.asarray(dq, dtype=float)
        m, d = self.model, self.data
        # forward kinematics, this frame's placement (d.oMf) and its Jacobian in one call; C order:
        # Pinocchio returns Eigen's column-major copy, the compiled kernel reads rows
        jac = frame_jacobian(m, d, q, self.frame)
        # RNEA at zero acceleration: nonLinearEffects' value, as a fresh array
        bias = pin.rnea(m, d, q, dq, self._zero)
        return jac, bias, self._position.copy()
