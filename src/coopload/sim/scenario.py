"""What a validation scenario is: its runs, push, limits, team and timeline (``Scenario``), and
``for_team``, which fits a scenario to any team of library robots.

The scenarios themselves are one per file in coopload/sim/scenarios/, listed in its registry;
the loop that runs one is coopload/sim/simulation.py.

Every scenario runs on any team of library robots (``get(name, robots)``,
``coopload simulate --robots``): ``for_team`` gives it the team's ratings and, where
a robot is weaker than the iiwa14, a smaller push (and ``limits`` its own derated
joint). The loop is the same for every K and every robot. Times in s, forces in N,
torques in N*m.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np

from coopload.sim.controller import Gains
from coopload.sim.scene import PAPER_TEAM, RATINGS, Scene, SceneConfig, SceneError
from coopload.sim.simulation import ELBOW, LINK_PUSH_BODY, LINK_PUSH_POINT, Push, Simulation

PUSH_FORCE = (0.0, 0.0, 25.0)  # [N], world axes
WINDOW_DELAY = 1.0  # [s] the canned scenarios' metrics window starts this long after the push (paper: 36 s)


@dataclass
class RunSpec:
    """One run of a scenario. ``method``: analytic or qp; ``alpha`` for analytic."""

    name: str
    method: str
    alpha: float = 1.0


def none_analytic_qp() -> list[RunSpec]:
    """The three runs of a pushed scenario: no compensation (alpha = 0), the paper's (alpha = 1), the QP."""
    return [RunSpec("none", "analytic", 0.0), RunSpec("analytic", "analytic", 1.0), RunSpec("qp", "qp")]


def analytic_qp() -> list[RunSpec]:
    """The paper's allocation (alpha = 1) against the QP."""
    return [RunSpec("analytic", "analytic", 1.0), RunSpec("qp", "qp")]


@dataclass
class Scenario:
    """A validation scenario (SI units, world axes): its runs, the push (``push_force`` from
    ``push_start`` to ``push_end``, at arm-1's flange and told to the controller, or on its elbow and
    observed), the limits given to the allocator and to MuJoCo, the team and the held object."""

    name: str
    description: str
    runs: list[RunSpec]
    duration: float = 120.0
    push_start: float = 35.0
    push_end: float = 90.0
    push_force: tuple = PUSH_FORCE
    push_at: str = "flange"  # "flange" (told to the controller) or "link4" (observed)
    torque_limits: tuple | None = (RATINGS, RATINGS)  # per arm [N*m]; None: the robots' ratings
    internal_limit: tuple | None = None  # ((fx, fy, fz), (tx, ty, tz)) object axes
    robots: tuple = PAPER_TEAM  # library robot per arm (coopload/sim/scene.py places any team)
    scene_kw: dict = field(default_factory=dict)  # SceneConfig fields of the held object (plate: size, grasps)
    derate: bool = False  # limits: derate the joint the compensation loads most (``for_team``)
    push_scale: float = 1.0  # the push and internal limits relative to the paper's (``for_team``)
    observer_gain: float = 50.0  # [1/s]
    t_move: float = 8.0  # start -> goal min-jerk duration [s]
    gains: Gains = field(default_factory=Gains)
    #: the pushes (simulation.Push, absolute times); empty: the one push of push_force, push_start, push_end
    #: and push_at above. Given, push_start/push_end are their envelope and push_force the first one's.
    pushes: tuple = ()
    #: the metrics window is [push_start + window_delay, push_end)
    window_delay: float = WINDOW_DELAY
    #: per arm, may it carry the compensation (None: every arm but arm 1, the pushed one)
    compensates: tuple | None = None
    #: a scenario whose scene is its own (squeeze's pads) runs only on its own team (``for_team``)
    own_scene: ClassVar[bool] = False

    def scene_config(self) -> SceneConfig:
        """The scene this scenario runs on: its robots, their limits and its object."""
        return SceneConfig(robots=tuple(self.robots), torque_limits=self.torque_limits, **self.scene_kw)

    def simulation(self, run: RunSpec, solver: str = "daqp", **kw) -> Simulation:
        """One run of this scenario (a scenario with its own scene or its own allocation step returns
        its own Simulation: coopload/sim/scenarios/squeeze.py, link.py)."""
        return Simulation(self, run, solver=solver, **kw)

    def report(self, sims: list, results: list, out: str) -> tuple[dict, dict]:
        """Scenario-specific (metrics, figures) for metrics.json beside the common ones; none here."""
        return {}, {}

    @property
    def window(self) -> tuple[float, float]:
        """The metrics window [s]: it follows the push."""
        return (self.push_start + self.window_delay, self.push_end)

    def push_list(self) -> tuple:
        """The pushes the loop applies (``pushes``, or the one push of the scalar fields)."""
        if self.pushes:
            return tuple(self.pushes)
        return (Push(0, tuple(self.push_force), self.push_start, self.push_end,
                     link=ELBOW if self.push_at == "link4" else None),)

    def params(self, scene_cfg: SceneConfig) -> dict:
        return {
            "name": self.name, "description": self.description,
            "duration_s": self.duration, "dt_s": scene_cfg.timestep,
            "push": {"force_N": list(self.push_force), "start_s": self.push_start, "end_s": self.push_end,
                     "applied_at": (LINK_PUSH_BODY + f" point {list(LINK_PUSH_POINT)} (link frame)"
                                    if self.push_at == "link4" else "arm1/flange"),
                     "controller_told": self.push_at == "flange"},
            "pushes": [{"arm": f"arm{p.arm + 1}", "force_N": list(p.force), "start_s": p.start, "end_s": p.end,
                        "ramp_s": p.ramp, "at": "flange" if p.link is None else p.link,
                        "controller_told": p.link is None} for p in self.push_list()],
            "window_s": list(self.window),
            "robots": list(self.robots), "push_scale": self.push_scale,
            "torque_limits_Nm": {f"arm{i + 1}": list(lim) for i, lim in enumerate(self.torque_limits or ())},
            "internal_limit": (None if self.internal_limit is None else
                               {"force_N": list(self.internal_limit[0]), "torque_Nm": list(self.internal_limit[1]),
                                "frame": "object axes"}),
            "gains": self.gains.as_dict(), "observer_gain_per_s": self.observer_gain if self.push_at == "link4"
            else None,
            "trajectory": {"com_start_m": list(scene_cfg.com_start), "com_goal_m": list(scene_cfg.com_goal),
                           "t_move_s": self.t_move, "profile": "min-jerk"},
            "rod": {"size_m": list(scene_cfg.rod_size), "density_kg_m3": scene_cfg.rod_density,
                    "mass_kg": scene_cfg.rod_mass, "weight_N": scene_cfg.rod_mass * 9.81,
                    "inertia_kg_m2": scene_cfg.rod_inertia.tolist()},
            "grasps_object_frame_m": scene_cfg.grasp_points().tolist(),
            "bases_m": [list(b) for b in (scene_cfg.base_positions or ())],  # the run fills in the resolved ones
            "tool_mass_kg": 0.0,
        }


LOAD_FRACTION = 0.6  # for_team: full compensation may load a joint to this fraction of its rating


def quasi_static_torques(scene: Scene, push) -> tuple[list, list, list]:
    """Every arm's joint torques [N*m] at the goal pose, the object held still (gravity only):
    holding alone, with ``push`` (N, world) at arm-1's flange uncompensated (alpha = 0), and fully
    compensated (alpha = 1) by the other arms, from the analytic allocation."""
    import pinocchio as pin

    from coopload.core import Allocator, ArmConfig

    cfg = scene.cfg
    com = np.asarray(cfg.com_goal, dtype=float)
    jacs, biases, grasps = [], [], []
    for arm, q in zip(scene.arms, scene.configuration(com)):
        jacs.append(pin.computeFrameJacobian(arm.model, arm.data, q, arm.frame, pin.LOCAL_WORLD_ALIGNED).copy())
        biases.append(pin.computeGeneralizedGravity(arm.model, arm.data, q).copy())
        pin.framesForwardKinematics(arm.model, arm.data, q)
        grasps.append(arm.data.oMf[arm.frame].translation + arm.base - com)
    alloc = Allocator([ArmConfig(name=a.name, compensates=i > 0, n_joints=a.model.nv)
                       for i, a in enumerate(scene.arms)], method="analytic")
    f_o = np.array([0.0, 0.0, scene.rod_mass * 9.81, 0.0, 0.0, 0.0])
    k = len(scene.arms)
    f_ext = np.zeros((k, 6))
    f_ext[0, :3] = push
    grasps = np.array(grasps)

    def tau(f, alpha):
        res = alloc.allocate(f_o, grasps, f, jacs, biases, np.eye(3), alpha=alpha)
        return [np.asarray(t, dtype=float) for t in res.torques]
    return tau(np.zeros((k, 6)), 0.0), tau(f_ext, 0.0), tau(f_ext, 1.0)


def for_team(sc: Scenario, robots=None) -> Scenario:
    """``sc`` for a team of robots (default: its own), with the team's limits and a push it can take.

    The paper team (two iiwa14) keeps the paper's numbers. Any other team:

    * torque limits: each robot's ratings;
    * push: 25 N, or less when full compensation at the goal pose (quasi-static, gravity included)
      would load a joint of any arm beyond LOAD_FRACTION of its rating: then the push is scaled by
      the largest factor (``push_scale``) that keeps every joint within it; an internal-wrench
      limit (``fragile``) is scaled by the same factor;
    * ``limits`` (``derate``): arm-2's joint that full compensation loads most (relative to its
      rating) is derated to halfway between what it carries without and with full compensation.
    """
    robots = tuple(sc.robots if robots is None else robots)
    if sc.own_scene and robots != tuple(sc.robots):
        raise SceneError(f"robots: scenario {sc.name!r} runs only on its own scene ({', '.join(sc.robots)})")
    if robots == PAPER_TEAM and tuple(sc.robots) == PAPER_TEAM and sc.torque_limits is not None:
        return sc
    sc = replace(sc, robots=robots, torque_limits=None)
    scene = Scene(sc.scene_config())
    ratings = [np.asarray(x, dtype=float) for x in scene.cfg.torque_limits]
    push = np.asarray(sc.push_force, dtype=float)
    hold, none, full = quasi_static_torques(scene, push)
    scale = _push_scale(hold, none, full, ratings)
    limits = [tuple(float(x) for x in r) for r in ratings]
    internal = sc.internal_limit
    if internal is not None and scale != 1.0:
        internal = tuple(tuple(v * scale for v in part) for part in internal)
    description = _derate(limits, ratings, hold, none, full, scale) if sc.derate else sc.description
    if scale != 1.0:
        description += (f" For {', '.join(robots)}: the push is {scale:g} x the paper's "
                        f"({np.linalg.norm(push) * scale:g} N)" + (", the internal limits likewise" if internal else "")
                        + f", so that full compensation keeps every joint within {LOAD_FRACTION:.0%} of its rating.")
    return replace(sc, torque_limits=tuple(limits), push_force=tuple(float(x) for x in scale * push),
                   internal_limit=internal, push_scale=scale, description=description)


def _push_scale(hold, none, full, ratings) -> float:
    """The largest round factor (0.01 steps, at most 1) on the push that keeps every joint of every arm
    within LOAD_FRACTION of its rating, compensated or not (quasi-static torques, ``quasi_static_torques``)."""
    def worst(s):
        return max(float(np.max(np.abs(h + s * (t - h)) / r)) for taus in (none, full)
                   for h, t, r in zip(hold, taus, ratings))
    if max(float(np.max(np.abs(h) / r)) for h, r in zip(hold, ratings)) > LOAD_FRACTION:
        raise SceneError(f"robots: holding the object alone loads a joint beyond {LOAD_FRACTION:.0%} of its rating")
    if worst(1.0) <= LOAD_FRACTION:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if worst(mid) <= LOAD_FRACTION else (lo, mid)
    return float(np.floor(lo * 100) / 100)  # a round push: 0.01 of the paper's steps


def _derate(limits: list, ratings, hold, none, full, scale: float) -> str:
    """``limits``: derate arm-2's joint that full compensation loads most (relative to its rating) to
    halfway between what it carries without and with it (``limits`` changed in place); the description."""
    a = 1 if len(ratings) > 1 else 0
    t_none = np.abs(hold[a] + scale * (none[a] - hold[a]))
    t_full = np.abs(hold[a] + scale * (full[a] - hold[a]))
    j = int(np.argmax((t_full - t_none) / ratings[a]))
    value = float(np.round(0.5 * (t_none[j] + t_full[j]), 2))
    lim = list(limits[a])
    lim[j] = value
    limits[a] = tuple(lim)
    return (f"arm-{a + 1} joint {j + 1} derated from {ratings[a][j]:g} to {value:g} N m in the "
            f"allocator and in MuJoCo: without compensation it carries {t_none[j]:.2f}, with full "
            f"compensation {t_full[j]:.2f} N m.")


def shortened(sc: Scenario, push_start: float, push_end: float, duration: float) -> Scenario:
    """The same scenario on a shorter timeline (for tests and quick looks)."""
    return replace(sc, push_start=push_start, push_end=push_end, duration=duration)

