"""Arm placement: joint angles that put an arm's grasp frame on a target pose, by inverse kinematics
with pink (differential IK as a QP on the project's Pinocchio models, ``ArmKinematics``).

Units: positions [m], angles [rad]; poses in world axes. Each solve starts from a few seeds (the
middle of the joint ranges first, then seeded random postures), runs pink with a frame task, a weak
posture task toward mid-range and the joint limits shrunk by ``margin``, then refines on the frame
task alone; of the converged solutions it keeps the one farthest from its joint limits.

**Base rule** (``suggested_base``; the simulation places any team by it, coopload/sim/scene.py, and
placement suggests a base by it where a request gives none). Per arm, with its grasp point c in
the world, u the horizontal direction from the object's centre to c, and the robot's shoulder
height h and reach R (``reach``: the largest shoulder-to-flange distance, the shoulder being the
first joint with a horizontal axis): the base stands at c + f R u, lowered by h (the shoulder at
c's height), turned about the vertical so that its x axis points at c (yaw atan2(-u_y, -u_x)):
the arm faces the object from outside and reaches in over its grasp point. f is the first of
BASE_REACH_FRACTIONS (0.55, then 0.45, 0.65) at which the grasp is placed within the joint-limit
margin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from coopload.robots.kinematics import TOOL_FRAME, ArmKinematics
from coopload.robots.library import FLANGE, pinocchio_model

# The flange axis that points along the approach (out of the wrist, toward the grasped object):
# z for every bundled arm but the z1, whose gripperStator frame points x forward.
APPROACH_AXIS = {"z1": "x"}
#: Default least distance [rad, or m for a prismatic joint] of every joint from its position limits.
DEFAULT_MARGIN = 0.05
#: Converged: grasp frame within these of the target [m, rad].
POSITION_TOL, ORIENTATION_TOL = 1e-6, 1e-6
SEEDS = 8
_STEPS_POSTURE, _STEPS_REFINE, _DT = 60, 200, 1.0
_REACH_STEP = 0.02  # [m]
_REACH_SEEDS = 4  # starts of the position-only search (local minima)
#: The base rule's horizontal base-to-grasp distance / reach, tried in order (module docstring).
BASE_REACH_FRACTIONS = (0.55, 0.45, 0.65)


class NoOutwardSide(ValueError):
    """A grasp on the object's vertical axis: the base rule has no direction to stand in."""


def suggested_base(grasp_world, centre, shoulder: float, reach_m: float, fraction: float) -> tuple[np.ndarray, float]:
    """The base rule (module docstring): (base position [m], yaw about world z [rad]) of an arm of
    shoulder height ``shoulder`` and reach ``reach_m`` whose grasp point is ``grasp_world``, on an
    object centred at ``centre`` (world), at ``fraction`` of its reach."""
    c = np.asarray(grasp_world, dtype=float)
    u = c - np.asarray(centre, dtype=float)
    u[2] = 0.0
    if np.linalg.norm(u) < 1e-6:
        raise NoOutwardSide("a grasp point on the object's vertical axis has no outward side")
    u /= np.linalg.norm(u)
    return c + fraction * reach_m * u - np.array([0.0, 0.0, shoulder]), float(np.arctan2(-u[1], -u[0]))


def yaw_quaternion(yaw: float) -> list[float]:
    """(w, x, y, z) of a turn by ``yaw`` about world z."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def sampling_limits(m: pin.Model) -> tuple[np.ndarray, np.ndarray]:
    """Position limits, with unbounded or > 2 pi ranges clipped to [-pi, pi] (for sampling)."""
    lo, hi = np.array(m.lowerPositionLimit, float), np.array(m.upperPositionLimit, float)
    wide = ~np.isfinite(lo) | ~np.isfinite(hi) | (hi - lo > 2 * np.pi + 1e-9)
    lo[wide], hi[wide] = -np.pi, np.pi
    return lo, hi


def reach_of(m: pin.Model, flange: str) -> tuple[float, float]:
    """(shoulder height above the base [m], reach: the largest shoulder-to-flange distance [m]) of the
    arm ``m`` (frame ``flange``). The shoulder is the origin of the first joint whose axis is
    horizontal at q = 0 (joint 2 of the bundled arms); the reach is the largest distance over 2000
    seeded random configurations within the joint limits."""
    d = m.createData()
    fid = m.getFrameId(flange)
    jac = pin.computeJointJacobians(m, d, pin.neutral(m))  # world axes: angular rows are the joint axes
    shoulder = np.zeros(3)
    for j in range(1, m.njoints):
        if m.joints[j].nv == 1 and np.linalg.norm(jac[3:, m.joints[j].idx_v]) > 0.5 \
                and abs(jac[5, m.joints[j].idx_v]) < 0.5:
            shoulder = d.oMi[j].translation.copy()
            break
    lo, hi = sampling_limits(m)
    rng = np.random.default_rng(0)
    best = 0.0
    for _ in range(2000):
        pin.framesForwardKinematics(m, d, rng.uniform(lo, hi))
        best = max(best, float(np.linalg.norm(d.oMf[fid].translation - shoulder)))
    return float(shoulder[2]), best


_reach_cache: dict = {}


def reach(desc) -> tuple[float, float]:
    """(shoulder height [m], reach from the shoulder [m]) of a library robot (``reach_of``), cached."""
    if desc.key not in _reach_cache:
        _reach_cache[desc.key] = reach_of(pinocchio_model(desc), FLANGE)
    return _reach_cache[desc.key]


def grasp_rotation(robot: str, toward=None) -> np.ndarray:
    """Flange axes in the world (columns) for a grasp from above: the approach axis points down
    and the flange's other axis (x for a z-approach flange, z for an x-approach one) along
    ``toward``, the horizontal direction from the arm's base to the grasp (None: world x), so
    that the wrist holds the object as it holds it in front of its base."""
    h = np.array([1.0, 0.0, 0.0]) if toward is None else np.array([toward[0], toward[1], 0.0])
    ahead = h / np.linalg.norm(h) if np.linalg.norm(h) > 1e-9 else np.array([1.0, 0.0, 0.0])
    down = np.array([0.0, 0.0, -1.0])
    if APPROACH_AXIS.get(robot, "z") == "x":
        return np.column_stack([down, np.cross(ahead, down), ahead])
    return np.column_stack([ahead, np.cross(down, ahead), down])  # toward = world x: diag(1, -1, -1)


@dataclass
class Placement:
    """One arm's IK answer. q: joint positions [rad or m]; position_error [m] and orientation_error
    [rad] of the grasp frame from the target; margin: least distance of a joint from its limits [rad
    or m] (inf without limits); manipulability: sqrt(det(J J^T)) of the grasp frame's 6 x n Jacobian;
    converged: both errors within POSITION_TOL and ORIENTATION_TOL (tenfold, as reported);
    shortfall: unconverged, the least distance [m] from the target position that the grasp frame
    reaches with its orientation left free (0 when the position alone is reachable); 0 when converged."""

    q: np.ndarray
    position_error: float
    orientation_error: float
    margin: float
    manipulability: float
    converged: bool
    shortfall: float = 0.0
    #: the shortfall is a bound (the target lies past the chain's reach), not the IK's closest approach
    beyond_reach: bool = False


def place(kin: ArmKinematics, target: pin.SE3, margin: float = DEFAULT_MARGIN, seeds: int = SEEDS,
          rng_seed: int = 0) -> Placement:
    """Joint angles putting ``kin``'s grasp frame (flange and tool) on ``target`` (world), each joint at
    least ``margin`` inside its limits (less for a joint whose range is narrower than 4 margins): the
    converged solution of largest margin, else the closest unconverged one."""
    from pink import Configuration, solve_ik  # imported with placement: not on the allocation path
    from pink.limits import ConfigurationLimit
    from pink.tasks import FrameTask, PostureTask

    short = reach_shortfall(kin, target.translation)
    if short > 0:  # no posture reaches it: no IK to run
        q = np.clip(np.zeros(kin.n), *kin.position_limit)
        found = report(kin, q, target)
        found.converged, found.shortfall, found.beyond_reach = False, short, True
        return found
    model = pin.Model(kin.model)
    lo, hi = _shrunk_limits(model, margin)
    model.lowerPositionLimit, model.upperPositionLimit = lo, hi
    data = model.createData()
    frame = FrameTask(TOOL_FRAME, position_cost=1.0, orientation_cost=1.0)
    frame.set_target(target)
    posture = PostureTask(cost=1e-2)
    mid = np.where(np.isfinite(lo + hi), 0.5 * (lo + hi), 0.0)
    posture.set_target(mid)
    limits = [ConfigurationLimit(model, config_limit_gain=0.6)]
    def run(conf, stages):
        for tasks, steps in stages:
            for _ in range(steps):
                v = solve_ik(conf, tasks, _DT, solver="quadprog", damping=1e-9, limits=limits)
                conf.integrate_inplace(v, _DT)
                if len(tasks) == 1 and _errors(conf, target, tasks[0] is frame) < (POSITION_TOL, ORIENTATION_TOL):
                    break
        return conf.q.copy()

    best, converged = None, 0
    for q0 in _seeds(lo, hi, mid, seeds, rng_seed):
        found = report(kin, run(Configuration(model, data, q0), (([frame, posture], _STEPS_POSTURE),
                                                                  ([frame], _STEPS_REFINE))), target)
        converged += found.converged
        if best is None or _better(found, best):
            best = found
        if converged >= 3:  # enough to choose the margin from
            break
    if not best.converged:  # position alone, from the best answer and the first seeds: the closest of all
        starts = [best.q] + list(_seeds(lo, hi, mid, _REACH_SEEDS, rng_seed))
        best.shortfall = min(_shortfall(Configuration(model, data, q0), target, limits, solve_ik, FrameTask)
                             for q0 in starts)
    return best


def _shortfall(conf, target: pin.SE3, limits, solve_ik, FrameTask) -> float:
    """The closest [m] the grasp frame comes to the target position with its orientation free, from one
    start: steps of at most _REACH_STEP toward it (a far target's full step wanders near the stretched
    pose)."""
    reach = FrameTask(TOOL_FRAME, position_cost=1.0, orientation_cost=0.0)
    goal, closest = target.translation, np.inf
    for _ in range(_STEPS_REFINE):
        p = conf.get_transform_frame_to_world(TOOL_FRAME).translation
        e = goal - p
        n = float(np.linalg.norm(e))
        closest = min(closest, n)
        if n < POSITION_TOL:
            return 0.0
        reach.set_target(pin.SE3(np.eye(3), p + (e if n < _REACH_STEP else e * (_REACH_STEP / n))))
        conf.integrate_inplace(solve_ik(conf, [reach], _DT, solver="quadprog", damping=1e-6, limits=limits), _DT)
    return closest


def reach_shortfall(kin: ArmKinematics, point) -> float:
    """How far [m] ``point`` (world) lies past the farthest any posture can put the grasp frame: its
    distance from the first joint's axis origin minus the sum of the chain's link lengths from there
    (joint to joint, then to the flange and tool); 0 when within (or for a chain with a prismatic
    joint, which this bound does not cover). A lower bound on the true shortfall."""
    m = kin.model
    if any(kin.prismatic) or any(m.parents[j] != j - 1 for j in range(1, m.njoints)):
        return 0.0
    origin = m.jointPlacements[1].translation  # fixed to the base (base folded into the model)
    reach = sum(float(np.linalg.norm(m.jointPlacements[j].translation)) for j in range(2, m.njoints))
    reach += float(np.linalg.norm(m.frames[kin.frame].placement.translation))
    return max(0.0, float(np.linalg.norm(np.asarray(point, dtype=float) - origin)) - reach)


def report(kin: ArmKinematics, q: np.ndarray, target: pin.SE3) -> Placement:
    """The placement figures of ``q`` for ``target`` on ``kin``'s own model (limits as given)."""
    st = kin.state(q)
    pos_err = float(np.linalg.norm(st.position - target.translation))
    rot_err = float(np.linalg.norm(pin.log3(target.rotation.T @ st.rotation)))
    lo, hi = kin.position_limit
    with np.errstate(invalid="ignore"):
        margin = float(np.min(np.minimum(q - lo, hi - q)))
    jj = st.jacobian @ st.jacobian.T
    manip = float(np.sqrt(max(np.linalg.det(jj), 0.0)))
    return Placement(q, pos_err, rot_err, margin, manip,
                     pos_err <= 10 * POSITION_TOL and rot_err <= 10 * ORIENTATION_TOL)


def _better(a: Placement, b: Placement) -> bool:
    if a.converged != b.converged:
        return a.converged
    if a.converged:
        return a.margin > b.margin
    return a.position_error + 0.1 * a.orientation_error < b.position_error + 0.1 * b.orientation_error


def _errors(conf, target: pin.SE3, orientation: bool = True) -> tuple[float, float]:
    pose = conf.get_transform_frame_to_world(TOOL_FRAME)
    rot = float(np.linalg.norm(pin.log3(target.rotation.T @ pose.rotation))) if orientation else 0.0
    return float(np.linalg.norm(pose.translation - target.translation)), rot


def _shrunk_limits(model: pin.Model, margin: float) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array(model.lowerPositionLimit, dtype=float)
    hi = np.array(model.upperPositionLimit, dtype=float)
    finite = np.isfinite(lo) & np.isfinite(hi)
    m = np.where(finite, np.minimum(margin, 0.25 * (hi - lo)), 0.0)
    return lo + m, hi - m


def _seeds(lo, hi, mid, n: int, rng_seed: int):
    yield mid.copy()
    rng = np.random.default_rng(rng_seed)
    span_lo, span_hi = np.where(np.isfinite(lo), lo, -np.pi), np.where(np.isfinite(hi), hi, np.pi)
    for _ in range(n - 1):
        yield rng.uniform(span_lo, span_hi)
