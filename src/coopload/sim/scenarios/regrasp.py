"""``regrasp``: K = 3, ``plate``'s three iiwa14 hold the plate still; arm-3 lets go, lifts its
flange 3 cm and brings it back, and grasps again, while arm-1 and arm-2 hold the plate.

Arm-3's load share goes to zero before the release and back after the regrasp through the
allocator's shares: each tick allocates with arm-3's ``mass_share`` and ``inertia_share`` (a
request's ``arms[i].share``) at the schedule's value (``RegraspScenario.share_at``), from 1 down to
the request's least share (``coopload.bounds.MIN_SHARE``), a min-jerk blend over RAMP_S, in
SHARE_STEPS steps; one Allocator per step, built as a request's would be and kept. Nothing else
changes: the same arms, limits and compensating set, so the change is what a request with that
share asks.

In MuJoCo the release deactivates arm-3's weld (``data.eq_active``) and the regrasp re-activates
it at the present relative pose (``Scene.weld_here``). While it is off, arm-3's torque is not the
allocation's but a flange impedance (``ReleasedArm``) toward the release pose lifted by a min-jerk
bump; the allocator still counts arm-3 (at the least share, with its Jacobian and grasp point).
No push. Runs analytic (alpha = 1) and qp; the metrics window is the whole transition, from the start of the
ramp down to the end of the ramp up.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import mujoco
import numpy as np
import pinocchio as pin

from coopload.bounds import MIN_SHARE
from coopload.core import Allocator
from coopload.sim.controller import min_jerk
from coopload.sim.metrics import peak_position_error
from coopload.sim.scenario import RunSpec, Scenario, analytic_qp
from coopload.sim.scenarios.plate import PLATE, PLATE_TEAM
from coopload.sim.scene import SceneConfig
from coopload.sim.simulation import Simulation
from coopload.sim.weld import ROWS_PER_WELD

HOLD_AT = (0.0, 0.55, 0.15)  # the plate's COM, held still [m] (plate's start-goal midpoint)
RAMP_S = 1.0  # each share ramp [s]
SHARE_STEPS = 100  # steps of each ramp (one Allocator each)
LIFT = (0.0, 0.0, 0.03)  # the released flange's excursion [m], world
MOVE_S = 1.0  # lift and return [s]


@dataclass
class RegraspScenario(Scenario):
    """Arm ``regrasp_arm`` (0-based) ramps its share down from ``ramp_down_at`` over RAMP_S, lets go at
    ``release_at``, moves ``lift`` up and back over MOVE_S, grasps at ``regrasp_at`` and ramps up."""

    regrasp_arm: int = 2
    ramp_down_at: float = 0.5
    release_at: float = 1.6
    regrasp_at: float = 3.2
    ramp_s: float = RAMP_S
    share_floor: float = MIN_SHARE
    lift: tuple = LIFT
    move_s: float = MOVE_S

    def simulation(self, run: RunSpec, solver: str = "daqp", **kw) -> Simulation:
        return RegraspSimulation(self, run, solver=solver, **kw)

    @property
    def window(self) -> tuple[float, float]:
        return (self.ramp_down_at, self.regrasp_at + self.ramp_s)

    def params(self, scene_cfg: SceneConfig) -> dict:
        out = super().params(scene_cfg)
        out["regrasp"] = {"arm": f"arm{self.regrasp_arm + 1}", "ramp_down_s": [self.ramp_down_at,
                                                                               self.ramp_down_at + self.ramp_s],
                          "release_s": self.release_at, "regrasp_s": self.regrasp_at,
                          "ramp_up_s": [self.regrasp_at, self.regrasp_at + self.ramp_s],
                          "share": {"from": 1.0, "to": self.share_floor, "steps": SHARE_STEPS,
                                    "profile": "min-jerk", "fields": "mass_share, inertia_share"},
                          "lift_m": list(self.lift), "lift_and_return_s": self.move_s}
        out["push"]["force_N"] = [0.0, 0.0, 0.0]
        return out

    def share_at(self, t: float) -> float:
        """The released arm's share at t: 1, ramped (min-jerk, SHARE_STEPS steps) to ``share_floor`` over
        [ramp_down_at, + ramp_s], held there until ``regrasp_at``, ramped back over [regrasp_at, + ramp_s]."""
        down, _, _ = min_jerk(max(t - self.ramp_down_at, 0.0), self.ramp_s)
        up, _, _ = min_jerk(max(t - self.regrasp_at, 0.0), self.ramp_s)
        blend = round((down - up) * SHARE_STEPS) / SHARE_STEPS  # 0: full share, 1: the floor
        return 1.0 + (self.share_floor - 1.0) * blend

    def report(self, sims: list, results: list, out: str) -> tuple[dict, dict]:
        from coopload.sim.motion_plots import transition

        metrics = {"window_s": list(self.window),
                   "peak_position_error_m": {r.spec.name: peak_position_error(self, r) for r in results},
                   "released_arm_excursion_m": {s.run.name: s.step.excursion for s in sims},
                   "regrasp_offset_m": {s.run.name: s.step.regrasp_offset for s in sims}}
        return {"regrasp": metrics}, {"transition": transition(self, results, f"{out}/transition.png")}


@dataclass
class ReleasedArm:
    """The flange impedance of the released arm: F = K (x_d - x) - D v, K_r log(R_d R^T) - D_r w
    (world axes, at the flange), tau = J^T F + b_i (b_i: C dq + g and the null-space term)."""

    k_lin: float = 2000.0  # [N/m]
    d_lin: float = 200.0  # [N s/m]
    k_rot: float = 100.0  # [N m/rad]
    # the wrist's small inertia bounds the damping at 1 kHz: 1.5 N m s/rad already rings up to the ratings
    d_rot: float = 0.5  # [N m s/rad]

    def torque(self, jac, bias, dq, pose: pin.SE3, target: pin.SE3) -> np.ndarray:
        twist = jac @ dq
        f = np.concatenate([self.k_lin * (target.translation - pose.translation) - self.d_lin * twist[:3],
                            self.k_rot * pin.log3(target.rotation @ pose.rotation.T) - self.d_rot * twist[3:]])
        return jac.T @ f + bias


class RegraspStep:
    """The regrasp's ``AllocationStep``: the schedule's share, the weld off and on, the released arm's
    impedance. Records the released flange's largest excursion and its offset at the regrasp [m]."""

    def __init__(self, sim: "RegraspSimulation"):
        self.sim, self.sc = sim, sim.scenario
        self.allocators: dict[float, Allocator] = {}
        self.impedance = ReleasedArm()
        self.start: pin.SE3 | None = None
        self.excursion = 0.0
        self.regrasp_offset = None

    def allocator(self, ctrl, share: float) -> Allocator:
        """The Allocator of the request with the released arm at ``share`` (built once per step)."""
        if share not in self.allocators:
            base = ctrl.allocator
            arms = list(base.arms)
            i = self.sc.regrasp_arm
            arms[i] = replace(arms[i], mass_share=share, inertia_share=share)
            self.allocators[share] = Allocator(arms, method=base.method, solver=base.solver_name,
                                               internal_limit=self.sc.internal_limit)
        return self.allocators[share]

    def __call__(self, ctrl, t, f_o, grasps, f_ext, rot):
        sc, scene = self.sc, self.sim.scene
        i = sc.regrasp_arm
        res = self.allocator(ctrl, sc.share_at(t)).allocate(f_o, grasps, f_ext, ctrl.jacobians, ctrl.biases, rot,
                                                              alpha=ctrl.alpha_fixed)
        released = sc.release_at <= t < sc.regrasp_at
        d, eq = scene.data, scene.weld[i]
        if released and d.eq_active[eq]:
            d.eq_active[eq] = 0
            self.start = self.flange(ctrl)
        elif not released and not d.eq_active[eq] and t >= sc.regrasp_at:
            self.regrasp_offset = float(np.linalg.norm(self.flange(ctrl).translation - self.start.translation))
            mujoco.mj_kinematics(scene.model, d)
            scene.weld_here(i)
            d.eq_active[eq] = 1
        if released:
            pose = self.flange(ctrl)
            self.excursion = max(self.excursion, float(np.linalg.norm(pose.translation - self.start.translation)))
            torques = list(res.torques)
            dq = d.qvel[scene.arms[i].dadr : scene.arms[i].dadr + len(torques[i])]
            torques[i] = self.impedance.torque(ctrl.jacobians[i], ctrl.biases[i], dq, pose, self.target(t))
            res = replace(res, torques=torques)
        return res, f_ext

    def flange(self, ctrl) -> pin.SE3:
        """Released arm's flange pose, world (the controller's forward kinematics of this tick)."""
        arm = self.sim.scene.arms[self.sc.regrasp_arm]
        p = arm.data.oMf[arm.frame]
        return pin.SE3(p.rotation.copy(), p.translation + arm.base)

    def target(self, t: float) -> pin.SE3:
        """The release pose lifted by ``lift`` times a min-jerk bump (up, then back) over ``move_s``."""
        half = 0.5 * self.sc.move_s
        up, _, _ = min_jerk(max(t - self.sc.release_at, 0.0), half)
        down, _, _ = min_jerk(max(t - self.sc.release_at - half, 0.0), half)
        return pin.SE3(self.start.rotation, self.start.translation + (up - down) * np.asarray(self.sc.lift, float))


class RegraspSimulation(Simulation):
    """``Simulation`` whose allocation step is ``RegraspStep`` and whose weld reader takes a weld off."""

    def allocation_step(self):
        self.step = RegraspStep(self)
        return self.step

    def grasp_reader(self, n_ticks: int):
        """Each active weld's force on the rod's dofs, (K, 6) as ``weld.WeldProbe``'s; zero for one that is off."""
        s = self.scene
        d, nv, rod = s.data, s.model.nv, slice(s.rod_dadr, s.rod_dadr + 6)
        eq_type = mujoco.mjtConstraint.mjCNSTR_EQUALITY

        def read(out):
            n = int(np.count_nonzero(d.efc_type[: d.nefc] == eq_type))
            out[...] = 0.0
            force = d.efc_force[:n].reshape(-1, ROWS_PER_WELD)
            jac = d.efc_J[: n * nv].reshape(-1, ROWS_PER_WELD, nv)[:, :, rod]
            out[d.efc_id[:n:ROWS_PER_WELD]] = np.einsum("wr,wrc->wc", force, jac)

        def check_rows():
            if not np.all(d.efc_type[: 6 * int(d.eq_active.sum())] == eq_type):
                raise RuntimeError("efc rows: the grasp welds are not the first constraint rows")
        read.check_rows = check_rows
        return read


def scenario() -> RegraspScenario:
    sc = RegraspScenario(
        "regrasp", "three arms hold the plate still; arm-3's share is ramped to the least a request takes, it "
        "lets go, lifts its flange 3 cm and back, grasps again and its share is ramped back; no push.",
        analytic_qp(), torque_limits=None, robots=PLATE_TEAM,
        scene_kw=dict(PLATE, com_start=HOLD_AT, com_goal=HOLD_AT), push_force=(0.0, 0.0, 0.0))
    return replace(sc, duration=sc.regrasp_at + sc.ramp_s + 0.6, push_start=sc.ramp_down_at,
                   push_end=sc.regrasp_at + sc.ramp_s)
