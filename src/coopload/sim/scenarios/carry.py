"""``carry``: the paper's two iiwa14 carry the rod 0.5 m along a straight line (a minimum-jerk
profile, ``controller.min_jerk``) and arm-1 is pushed mid-path (``paper``'s 25 N +z at its flange,
told to the controller). Runs none (alpha = 0), analytic (alpha = 1), qp.

The object-level law (``controller.ControlLaw``, compiled or numpy) regulates about the moving
reference: it is given the pose and velocity relative to the path (p - p_d(t), v - v_d(t)) and holds
the goal, so its own feed-forward is the weight alone; the path's inertial wrench, m a_d (+ I dw +
w x I w, zero for a path without rotation), comes from the object model,
``coopload.core.object.object_wrench`` with the path's acceleration and no gravity, and is added to
F_o^d before the allocation. The arms' own inertia is fed forward too: each arm's bias b_i gets
M_i(q) qdd_i, with qdd_i = J_i^+ (a_flange - Jdot_i dq_i) the joint acceleration that moves its
flange with the path (a rigid grasp on a path without rotation: a_flange = (a_d, 0)); without it
the arms' reflected mass lags the path by several mm. The bias goes to the allocator, so the QP's torque limits hold
for the torque commanded. The metrics window is the push itself: the peak tracking error while
arm-1 is pushed, the object moving.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from coopload.core.object import object_wrench
from coopload.sim.controller import Controller, min_jerk
from coopload.sim.metrics import peak_position_error
from coopload.sim.scenario import RunSpec, Scenario, none_analytic_qp
from coopload.sim.scene import SceneConfig
from coopload.sim.simulation import Simulation

CARRY_START = (0.0, 0.75, 0.05)  # COM at the start of the path [m]
CARRY_GOAL = (0.0, 0.35, 0.35)  # and at its end: 0.5 m away (0.4 back in y, 0.3 up)
CARRY_T0 = 1.0  # the path starts [s] (the rod held still before)
CARRY_T = 4.0  # its duration [s]
PUSH = (2.5, 3.5)  # arm-1 pushed [s]: the middle quarter of the path's time (s from 0.28 to 0.72)
DURATION = 6.0  # [s]: 1 s held at the goal after the path
NO_GRAVITY = np.zeros(3)
LAW_T_MOVE = 1e-6  # [s] the law's own move (it takes none shorter): over before its first tick


@dataclass(frozen=True)
class Path:
    """A straight path from ``start`` to ``goal`` [m], minimum-jerk over [t0, t0 + duration] [s]."""

    start: tuple
    goal: tuple
    t0: float
    duration: float

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference COM position [m], velocity [m/s] and acceleration [m/s^2] at t, world axes."""
        s, ds, dds = min_jerk(max(t - self.t0, 0.0), self.duration)
        p0, delta = np.asarray(self.start, float), np.asarray(self.goal, float) - np.asarray(self.start, float)
        return p0 + s * delta, ds * delta, dds * delta

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.subtract(self.goal, self.start)))


class PathController(Controller):
    """``Controller`` that tracks ``path``: the law (its own move LAW_T_MOVE long, and its clock that
    much ahead: it holds the path's goal from t = 0) sees the state relative to the reference; the
    path's inertial wrench comes from the object model."""

    def __init__(self, scene, path: Path, arm_feed_forward: bool = True, **kw):
        super().__init__(scene, t_move=LAW_T_MOVE, **kw)
        self.path = path
        self.arm_ff = arm_feed_forward
        self._law_tick = self._tick
        self._tick = self._path_tick
        self._goal = np.asarray(path.goal, dtype=float)
        self._inertia = np.diag(self.inertia)

    def reference(self, t: float):
        return self.path.at(t)

    def inertial_wrench(self, acceleration: np.ndarray) -> np.ndarray:
        """m a (+ I dw + w x I w: no rotation on this path) at the COM, world axes: the object model."""
        return object_wrench(self.mass, self._inertia, np.eye(3), NO_GRAVITY, linear_acceleration=acceleration)

    def _path_tick(self, t, pos, rot, vel6, *args, **kw):
        p_d, v_d, a_d = self.path.at(t)
        rel_pos = np.asarray(pos, dtype=float) - p_d + self._goal
        rel_vel = np.array(vel6, dtype=float)
        rel_vel[:3] -= v_d
        f_o, err = self._law_tick(t + LAW_T_MOVE, rel_pos, rot, rel_vel, *args, **kw)
        if self.arm_ff:
            self.arm_feed_forward(a_d, args[2], args[3])
        return f_o + self.inertial_wrench(a_d), err

    def arm_feed_forward(self, a_d: np.ndarray, qs, dqs) -> None:
        """Add M_i qdd_i (see the module) to every arm's bias b_i, in place (after the law wrote it)."""
        acc = np.zeros(6)
        for (model, data, frame), jac, q, dq, bias in zip(self._pin, self.jacobians, qs, dqs, self._bias_views):
            pin.forwardKinematics(model, data, q, dq, np.zeros_like(dq))
            drift = pin.getFrameClassicalAcceleration(model, data, frame, pin.LOCAL_WORLD_ALIGNED).vector
            acc[:3] = a_d
            qdd = jac.T @ np.linalg.solve(jac @ jac.T, acc - drift)
            bias += pin.crba(model, data, q) @ qdd


@dataclass
class CarryScenario(Scenario):
    """A scenario whose object follows ``Path(com_start, com_goal, path_t0, path_duration)``."""

    path_t0: float = CARRY_T0
    path_duration: float = CARRY_T
    arm_feed_forward: bool = True  # the arms' M_i qdd_i (False: the object's m a_d alone, for comparison)

    def path(self) -> Path:
        cfg = self.scene_config()
        return Path(tuple(cfg.com_start), tuple(cfg.com_goal), self.path_t0, self.path_duration)

    def simulation(self, run: RunSpec, solver: str = "daqp", **kw) -> Simulation:
        return CarrySimulation(self, run, solver=solver, **kw)

    @property
    def window(self) -> tuple[float, float]:
        return (self.push_start, self.push_end)  # the push itself, the object moving

    def params(self, scene_cfg: SceneConfig) -> dict:
        out = super().params(scene_cfg)
        path = self.path()
        out["trajectory"] = {"com_start_m": list(path.start), "com_goal_m": list(path.goal),
                             "length_m": path.length, "start_s": path.t0, "duration_s": path.duration,
                             "profile": "min-jerk (coopload.sim.controller.min_jerk)",
                             "feed_forward": "m a_d + I dw_d + w x I w: coopload.core.object.object_wrench"
                             + ("; every arm's M_i qdd_i" if self.arm_feed_forward else "")}
        return out

    def report(self, sims: list, results: list, out: str) -> tuple[dict, dict]:
        return carry_report(self, results, out)


class CarrySimulation(Simulation):
    """``Simulation`` with a ``PathController``: the same loop, the object on the scenario's path."""

    def __init__(self, scenario: CarryScenario, run, solver: str = "daqp", **kw):
        super().__init__(scenario, run, solver=solver, **kw)
        self.ctrl = PathController(self.scene, scenario.path(), scenario.arm_feed_forward, method=run.method,
                                   alpha=run.alpha, solver=solver, gains=scenario.gains,
                                   internal_limit=scenario.internal_limit, compiled=self.compiled,
                                   allocation=self.allocation_step())


def carry_report(sc: Scenario, results: list, out: str) -> tuple[dict, dict]:
    """metrics.json's ``carry`` entry (peak |position error| during the push per run, and the QP's
    against the uncompensated run's) and the ``path`` figure."""
    from coopload.sim.motion_plots import tracking

    peaks = {r.spec.name: peak_position_error(sc, r) for r in results}
    whole = {r.spec.name: float(np.max(np.linalg.norm(r.error[:, :3], axis=1))) for r in results}
    metrics = {"window_s": list(sc.window), "peak_position_error_m": peaks, "peak_position_error_whole_run_m": whole}
    if "none" in peaks and "qp" in peaks:
        metrics["qp_over_none"] = peaks["qp"] / peaks["none"]
    return {"carry": metrics}, {"path": tracking(sc, results, f"{out}/path.png")}


def scenario() -> CarryScenario:
    return CarryScenario(
        "carry", f"the rod carried 0.5 m on a min-jerk path, t = {CARRY_T0:g}-{CARRY_T0 + CARRY_T:g} s; 25 N +z "
        f"at arm-1's end effector mid-path, t = {PUSH[0]:g}-{PUSH[1]:g} s, told to the controller; feed-forward "
        "m a_d from the object model.", none_analytic_qp(), duration=DURATION, push_start=PUSH[0], push_end=PUSH[1],
        scene_kw={"com_start": CARRY_START, "com_goal": CARRY_GOAL})
