"""Grid cells -> allocation requests.

A cell is one point of the Cartesian product of the spec's dimensions (coopload/sweep/dimensions.py),
numbered in C order (the last dimension varies fastest). ``CellBuilder.build(cell)`` gives the cell's
request: the object moved and turned, grasps spread, bases moved, and for robot-model arms the
joint positions q found by inverse kinematics so that each grasp frame keeps its pose relative to
the object (the request's q is the initial guess, and the answer, when nothing moves).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from coopload.core.grasp import rotation_from_quaternion
from coopload.robots.kinematics import ArmKinematics, pose_matrix
from coopload.service.schemas.allocation import MAX_POSITION, GraspArm, Pose, RobotArm

from coopload.sweep.dimensions import cell_count, dimensions  # noqa: F401  (cell_count: benchmarks/sweep_bench.py)
from coopload.sweep.schema import Sweep

#: IK: converged when the grasp frame's pose error (log map, m and rad) is below this.
IK_TOLERANCE = 1e-9
IK_MAX_ITERATIONS = 300
#: damping of the least-squares step (grows with the error, so far targets take short steps)
IK_DAMPING = 1e-8
#: largest joint step per iteration [rad]
IK_MAX_STEP = 0.2


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll)."""
    return pin.rpy.rpyToMatrix(roll, pitch, yaw)


def quaternion_wxyz(rot: np.ndarray) -> list[float]:
    q = pin.Quaternion(rot)
    return [float(q.w), float(q.x), float(q.y), float(q.z)]


@dataclass
class CellRequest:
    """A cell's request, or why there is none. ``ik_error``: the largest grasp-frame pose error
    left by inverse kinematics over the robot arms (log-map norm, m and rad; 0 without IK)."""

    cell: int
    coords: dict
    request: object | None
    disturbed: int
    ik_error: float
    problem: str | None = None


class CellBuilder:
    """Makes cell requests for one sweep; keeps the robots' kinematics and the last geometry warm."""

    def __init__(self, sweep: Sweep):
        self.sweep = sweep
        self.dims = dimensions(sweep)
        self.shape = tuple(len(d.values) for d in self.dims)
        req = sweep.request
        self.r0 = rotation_from_quaternion(req.object_orientation)
        self.p0 = np.zeros(3) if req.object_position is None else np.array(req.object_position, dtype=float)
        self.t_obj0 = pin.SE3(self.r0, self.p0)
        self._kin: dict = {}
        self._last_key = None
        self._last = None
        # each robot arm's grasp frame in object coordinates, from the request's q
        self.grasp_in_object = {}
        for i, arm in enumerate(req.arms):
            if isinstance(arm, RobotArm):
                kin = self._kinematics(arm.robot, arm.base, arm.tool)
                self.grasp_in_object[i] = self.t_obj0.actInv(self._world_pose(kin, np.array(arm.q)))

    def _kinematics(self, robot, base: Pose | None, tool: Pose | None) -> ArmKinematics:
        key = (robot, None if base is None else (tuple(base.position), tuple(base.orientation)),
               None if tool is None else (tuple(tool.position), tuple(tool.orientation)))
        if key not in self._kin:
            if len(self._kin) > 256:
                self._kin.clear()
            self._kin[key] = ArmKinematics(
                robot, None if base is None else pose_matrix(base.position, base.orientation),
                None if tool is None else pose_matrix(tool.position, tool.orientation))
        return self._kin[key]

    @staticmethod
    def _world_pose(kin: ArmKinematics, q: np.ndarray) -> pin.SE3:
        st = kin.state(q)
        return pin.SE3(st.rotation, st.position)

    def _ik(self, kin: ArmKinematics, q0: np.ndarray, target: pin.SE3) -> tuple[np.ndarray, float]:
        """Damped least squares on the grasp frame's world pose (position error, and the rotation
        error as a world-axes rotation vector), through ArmKinematics.state's world-aligned
        Jacobian; joint limits clipped each step; deterministic (always from q0).
        Returns (q, final pose error [m and rad, Euclidean norm of the 6 errors])."""
        lo, hi = kin.model.lowerPositionLimit, kin.model.upperPositionLimit
        q = q0.copy()
        err = np.inf
        for _ in range(IK_MAX_ITERATIONS):
            st = kin.state(q)
            e = np.concatenate([target.translation - st.position,
                                pin.log3(target.rotation @ st.rotation.T)])
            err = float(np.linalg.norm(e))
            if err < IK_TOLERANCE:
                break
            j = st.jacobian
            dq = j.T @ np.linalg.solve(j @ j.T + (IK_DAMPING + err * err) * np.eye(6), e)
            big = np.abs(dq).max()
            if big > IK_MAX_STEP:
                dq *= IK_MAX_STEP / big
            q = np.clip(q + dq, lo, hi)
        return q, err

    def coords(self, cell: int) -> dict:
        idx = np.unravel_index(cell, self.shape) if self.shape else ()
        out = {}
        for dim, i in zip(self.dims, idx):
            out[dim.name] = dim.values[i]
            for col, vals in dim.extra.items():
                out[col] = vals[i]
        return out

    def build(self, cell: int) -> CellRequest:
        sweep, req = self.sweep, self.sweep.request
        c = self.coords(cell)
        d = sweep.names.index(c["disturbed"]) if "disturbed" in c else sweep.disturbed[0]
        geom_key = tuple((k, v) for k, v in c.items() if k != "disturbed")
        if geom_key != self._last_key:
            self._last, self._last_key = self._geometry(c), geom_key
        arms, pos, quat, ik_error, problem = self._last
        if problem is not None:
            return CellRequest(cell, c, None, d, ik_error, problem)
        arms = [a.model_copy(update={"disturbance": None}) for a in arms]
        request = req.model_copy(update={"arms": arms, "object_position": pos, "object_orientation": quat})
        return CellRequest(cell, c, request, d, ik_error)

    def _geometry(self, c: dict):
        """(arms, object_position, object_orientation, ik_error, problem) of a cell's pose."""
        sweep, req = self.sweep, self.sweep.request
        g = sweep.spec.grid
        pos = self.p0.copy()
        for i, axis in enumerate("xyz"):
            if f"pos_{axis}" in c:
                pos[i] = c[f"pos_{axis}"]
        if "orientation" in c:
            rot = rotation_from_quaternion([c["qw"], c["qx"], c["qy"], c["qz"]])
        elif any(a in c for a in ("roll", "pitch", "yaw")):
            rot = rpy_matrix(c.get("roll", 0.0), c.get("pitch", 0.0), c.get("yaw", 0.0))
        else:
            rot = self.r0
        spread = c.get("spread", 1.0)
        follow = g.grasp_spread is not None and g.grasp_spread.bases == "follow"
        t_obj = pin.SE3(rot, pos)
        arms, ik_error = [], 0.0
        if np.any(np.abs(pos) > MAX_POSITION):
            return None, None, None, 0.0, f"object position outside +-{MAX_POSITION:g} m"
        for i, arm in enumerate(req.arms):
            name = sweep.names[i]
            if isinstance(arm, GraspArm):
                r_obj = self.r0.T @ np.array(arm.grasp)
                r_obj[0] *= spread
                grasp = rot @ r_obj
                if np.any(np.abs(grasp) > MAX_POSITION):  # model_copy skips the schema's bound
                    return None, None, None, 0.0, f"{name}: spread grasp outside +-{MAX_POSITION:g} m"
                arms.append(arm.model_copy(update={"grasp": grasp.tolist()}))
                continue
            if not isinstance(arm, RobotArm):  # explicit Jacobian: the spec allows no pose change
                arms.append(arm)
                continue
            base = arm.base
            if f"base_{name}" in c:
                base = g.base[name][c[f"base_{name}"]]
            local = self.grasp_in_object[i]
            spread_local = pin.SE3(local.rotation, local.translation * np.array([spread, 1.0, 1.0]))
            target = t_obj * spread_local
            if follow and spread != 1.0:
                shift = rot @ (spread_local.translation - local.translation)
                b = base or Pose()
                base = Pose(position=(np.array(b.position) + shift).tolist(), orientation=b.orientation)
            if base is not None and np.any(np.abs(base.position) > MAX_POSITION):
                return None, None, None, 0.0, f"{name}: base position outside +-{MAX_POSITION:g} m"
            kin = self._kinematics(arm.robot, base, arm.tool)
            q0 = np.array(arm.q)
            if self._world_pose(kin, q0).isApprox(target, 1e-12):
                q, err = q0, 0.0
            else:
                q, err = self._ik(kin, q0, target)
            ik_error = max(ik_error, err)
            if err > 1e-6:
                return None, None, None, ik_error, f"{name}: grasp pose out of reach (IK error {err:.2g})"
            arms.append(arm.model_copy(update={"q": q.tolist(), "base": base}))
        return arms, pos.tolist(), quaternion_wxyz(rot), ik_error, None
