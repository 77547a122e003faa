"""A lab's own cell as a scenario (``coopload simulate --request FILE``): the MuJoCo scene from an
allocation request (as ``coopload place`` prints it, or written by hand) and pushes where and when
the user says. The runs (none, analytic, qp) and the loop are the canned scenarios' own
(coopload/sim/scenario.py, simulation.py); only the scene and the pushes come from here.

From the request: each arm's ``robot`` (bundled or registered), ``base`` (position and
orientation; default the world origin), ``q`` (placed by coopload.service.placement first when an
arm has none) and ``torque_limit`` (the allocator's; default the robot's ratings, which MuJoCo's
motors always get), the request's ``internal_limit``; the ``object``: mass, COM, inertia (principal
axes along the object's) and shape (box or cylinder), held at ``object_position``. The grasp points
are where the flanges are at q (forward kinematics), from the COM. The object is held still there
(start = goal); pushes act after SETTLE_S. A pushed arm, and one with ``compensates: false``, does
not compensate. The request's method, alpha, solver and arms' ``disturbance`` are not used: the
runs and the pushes decide them.

Push syntax (``--push``, several allowed; times in s after the settling, forces in N, world axes)::

    ARM:fx,fy,fz[@t0-t1[~ramp]][:link=NAME]

ARM is an arm's ``name`` in the request, or arm1 ... armK; ``@t0-t1`` when it acts
(default DEFAULT_WINDOW); ``~ramp`` makes it a trapezoid that rises linearly over ``ramp`` s from t0
and falls over ``ramp`` s to zero at t1 (default: a step); ``:link=NAME`` pushes the arm's body NAME
(its MuJoCo link, e.g. wrist_2_link, panda_link4) at its origin, observed by the streaming
Session's momentum observer (as ``link``); without it the push acts at the flange and the
controller is told (as ``paper``). One run mixes no told and observed pushes.
"""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np

from coopload.robots.kinematics import ArmKinematics, pose_matrix
from coopload.robots.library import UnknownRobot, describe
from coopload.sim.scenario import Scenario, none_analytic_qp
from coopload.sim.scenarios.link import ObservedScenario
from coopload.sim.scene import Scene, SceneError, team_ratings
from coopload.sim.simulation import Push

SETTLE_S = 1.0  # [s] from the start (the welds closing on the object at rest) to the pushes' time zero
TAIL_S = 1.0  # [s] simulated after the last push ends (the release)
DEFAULT_WINDOW = (2.0, 5.0)  # [s] after settling: when a push without @t0-t1 acts
DEFAULT_PUSH = "arm1:0,0,10@2-5"  # without --push: 10 N up at arm 1's flange, 3 s
MAX_PUSH_N = 1e4  # [N] largest push component
MAX_PUSH_S = 600.0  # [s] latest push end after settling
MAX_PUSHES = 16
GRAVITY = (0.0, 0.0, -9.81)  # the scene's (MuJoCo's option.gravity)

_PUSH = re.compile(r"^(?P<arm>[^:@~]+):(?P<force>[^:@~]+)(?:@(?P<t0>[^:~-]+)-(?P<t1>[^:~]+)(?:~(?P<ramp>[^:]+))?)?"
                   r"(?::link=(?P<link>[A-Za-z0-9_./-]+))?$")


class RequestSceneError(ValueError):
    """A request or push the simulation cannot take: ``field`` and ``message`` (the CLI prints
    ``error: <field>: <message>`` and exits 2)."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


def _number(text: str, what: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise RequestSceneError("--push", f"{spec!r}: {what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise RequestSceneError("--push", f"{spec!r}: {what} must be finite")
    return v


def parse_push(spec: str, arm_names: list[str]) -> Push:
    """One --push (module docstring) as a Push with times after settling (``on_timeline`` shifts them)."""
    m = _PUSH.match(spec.strip())
    if m is None:
        raise RequestSceneError("--push", f"{spec!r}: expected ARM:fx,fy,fz[@t0-t1[~ramp]][:link=NAME], "
                                "e.g. arm1:0,0,10@2-5")
    arm = m["arm"].strip()
    aliases = {f"arm{i + 1}": i for i in range(len(arm_names))} | {n: i for i, n in enumerate(arm_names)}
    if arm not in aliases:
        raise RequestSceneError("--push", f"{spec!r}: unknown arm {arm!r}; the request's arms: "
                                f"{', '.join(sorted(set(arm_names) | set(aliases), key=aliases.get))}")
    parts = m["force"].split(",")
    if len(parts) != 3:
        raise RequestSceneError("--push", f"{spec!r}: the force needs 3 components fx,fy,fz [N]")
    force = tuple(_number(p, "force component", spec) for p in parts)
    if max(abs(f) for f in force) > MAX_PUSH_N:
        raise RequestSceneError("--push", f"{spec!r}: a force component beyond +-{MAX_PUSH_N:g} N")
    if not any(force):
        raise RequestSceneError("--push", f"{spec!r}: the force is zero")
    t0, t1 = DEFAULT_WINDOW if m["t0"] is None else (_number(m["t0"], "t0", spec), _number(m["t1"], "t1", spec))
    ramp = 0.0 if m["ramp"] is None else _number(m["ramp"], "ramp", spec)
    if t0 < 0 or t1 <= t0 or t1 > MAX_PUSH_S:
        raise RequestSceneError("--push", f"{spec!r}: times need 0 <= t0 < t1 <= {MAX_PUSH_S:g} s after settling "
                                f"(got {t0:g}-{t1:g})")
    if ramp < 0 or 2 * ramp > t1 - t0:
        raise RequestSceneError("--push", f"{spec!r}: the ramp must be 0 to half the push's duration "
                                f"({(t1 - t0) / 2:g} s)")
    return Push(aliases[arm], force, t0, t1, ramp, m["link"])


def on_timeline(pushes, duration: float | None) -> tuple[list[Push], float]:
    """The pushes at absolute times (SETTLE_S later) and the run's duration: ``duration`` (pushes
    ending after it are cut there), or by default what they need (SETTLE_S + the last end + TAIL_S)."""
    shifted = [replace(p, start=p.start + SETTLE_S, end=p.end + SETTLE_S) for p in pushes]
    if duration is None:
        return shifted, max(p.end for p in shifted) + TAIL_S
    first = min(p.start for p in shifted)
    if not (math.isfinite(duration) and duration > first):
        raise RequestSceneError("--duration", f"must be a number above {first:g} s (settling {SETTLE_S:g} s, "
                                f"then the first push at {first - SETTLE_S:g} s)")
    kept = [replace(p, end=min(p.end, duration)) for p in shifted if p.start < duration]
    return [replace(p, ramp=min(p.ramp, (p.end - p.start) / 2)) for p in kept], float(duration)


def arm_names(request) -> list[str]:
    """Each arm's ``name``, else armI (--push takes these and arm1 ... armK)."""
    return [a.name or f"arm{i + 1}" for i, a in enumerate(request.arms)]


def scene_fields(request) -> dict:
    """Scenario fields (robots, torque limits, internal limit, scene_kw) from a validated
    AllocationRequest whose arms all give robot and q; RequestSceneError naming the field otherwise."""
    _check_request(request)
    obj = request.object
    centre = np.asarray(request.object_position, dtype=float)
    robots, bases, quats, qs, limits, grasps = [], [], [], [], [], []
    for i, arm in enumerate(request.arms):
        if getattr(arm, "robot", None) is None or getattr(arm, "q", None) is None:
            raise RequestSceneError(f"arms.{i}", "simulate needs a robot-model arm (robot, base, q; or robot, "
                                    "base and grasp to be placed)")
        try:
            desc = describe(arm.robot)
        except UnknownRobot as exc:
            raise RequestSceneError(f"arms.{i}.robot", str(exc)) from None
        for f in ("tool", "contact", "internal_limit"):
            if getattr(arm, f, None) is not None:
                raise RequestSceneError(f"arms.{i}.{f}", f"simulate does not model an arm's {f} (the grasp "
                                        "frame is the flange, welded to the object); leave it out")
        position = [0.0, 0.0, 0.0] if arm.base is None else list(arm.base.position)
        quat = [1.0, 0.0, 0.0, 0.0] if arm.base is None else list(arm.base.orientation)
        kin = ArmKinematics(desc, pose_matrix(position, quat))
        grasp = kin.state(np.asarray(arm.q, dtype=float)).position - centre
        if np.linalg.norm(grasp) > request.max_grasp_distance:
            raise RequestSceneError(f"arms.{i}.q", f"{arm_names(request)[i]}'s flange is {np.linalg.norm(grasp):.3g} m "
                                    f"from object_position (max_grasp_distance {request.max_grasp_distance:g} m): "
                                    "it does not hold the object (place it: leave q out and give grasp)")
        robots.append(desc.name)
        bases.append(position)
        quats.append(quat)
        qs.append(list(arm.q))
        grasps.append(grasp.tolist())
        limits.append(None if arm.torque_limit is None else tuple(float(x) for x in arm.torque_limit))
    ratings = team_ratings(robots)
    torque = tuple(r if lim is None else lim for r, lim in zip(ratings, limits))
    kw = dict(com_start=tuple(centre), com_goal=tuple(centre), grasps=tuple(grasps), base_positions=tuple(bases),
              base_orientations=tuple(quats), q=tuple(qs), motor_limits=ratings, **_object_fields(obj))
    return {"robots": tuple(robots), "torque_limits": torque, "scene_kw": kw,
            "internal_limit": _internal(request.internal_limit)}


def _check_request(request) -> None:
    """What the scene cannot take, by field."""
    if request.object is None:
        raise RequestSceneError("object", "simulate needs the object (mass and shape: box or cylinder)")
    if request.object.shape is None:
        raise RequestSceneError("object.shape", "simulate needs the object's shape: {\"box\": {\"size\": [x, y, z]}} "
                                "or {\"cylinder\": {\"radius\": r, \"length\": l}}")
    if not np.allclose(request.object.gravity, GRAVITY, rtol=0, atol=1e-9):
        raise RequestSceneError("object.gravity", f"the scene's gravity is {list(GRAVITY)} m/s^2")
    q = np.asarray(request.object_orientation, dtype=float)
    if np.abs(q / np.linalg.norm(q) - [1.0, 0.0, 0.0, 0.0]).max() > 1e-9:
        raise RequestSceneError("object_orientation", "simulate holds the object with its axes along the world's "
                                "(the controller's R_d = I): give [1, 0, 0, 0] and state the grasps in those axes")
    if request.desired_acceleration is not None:
        raise RequestSceneError("desired_acceleration", "simulate holds the object still; leave it out")
    if request.limits:
        raise RequestSceneError("limits", "simulate gives the allocator the arms' torque limits and the "
                                "request's internal_limit only; leave the wrench_box and contact limits out")


def _object_fields(obj) -> dict:
    inertia = obj.inertia_matrix()
    scale = max(float(np.abs(inertia).max()), 1e-300)
    if np.abs(inertia - np.diag(np.diag(inertia))).max() > 1e-9 * scale:
        raise RequestSceneError("object.inertia", "simulate takes principal axes along the object's axes (a "
                                "diagonal inertia in object axes)")
    out = {"object_mass": float(obj.mass), "object_inertia": tuple(float(x) for x in np.diag(inertia)),
           "object_com": tuple(float(x) for x in obj.com)}
    if obj.shape.box is not None:
        out["rod_size"] = tuple(float(x) for x in obj.shape.box.size)
    else:
        out["cylinder"] = (float(obj.shape.cylinder.radius), float(obj.shape.cylinder.length))
    return out


def _internal(il):
    if il is None:
        return None
    def three(v):
        if v is None:
            return (math.inf,) * 3
        if isinstance(v, (int, float)):
            return (float(v),) * 3
        return tuple(math.inf if x is None else float(x) for x in v)
    return (three(il.force), three(il.torque))


def scenario(request, pushes: list[str] | None = None, runs=None, duration: float | None = None,
             name: str = "request") -> Scenario:
    """The scenario of ``request`` (a validated AllocationRequest, every arm with robot and q) with
    ``pushes`` (--push strings; None or empty: DEFAULT_PUSH), ``runs`` (names of none, analytic,
    qp; None: all) and ``duration`` [s] (None: what the pushes need)."""
    fields = scene_fields(request)
    names = arm_names(request)
    specs = list(pushes or [DEFAULT_PUSH])
    if len(specs) > MAX_PUSHES:
        raise RequestSceneError("--push", f"at most {MAX_PUSHES} pushes")
    parsed = [parse_push(s, names) for s in specs]
    observed = {p.link is not None for p in parsed}
    if len(observed) > 1:
        raise RequestSceneError("--push", "one run takes flange pushes (told to the controller) or link pushes "
                                "(observed), not both")
    timeline, total = on_timeline(parsed, duration)
    pushed = {p.arm for p in timeline}
    # a pushed arm keeps its share (as in paper); an arm the request says may not compensate does not either
    compensates = tuple(i not in pushed and arm.compensates is not False for i, arm in enumerate(request.arms))
    if not any(compensates):
        raise RequestSceneError("--push", "no arm is left to compensate: every arm is pushed or has "
                                "\"compensates\": false")
    link = observed == {True}
    kind = ObservedScenario if link else Scenario
    sc = kind(name, _description(fields["robots"], specs), none_analytic_qp(), duration=total,
              push_start=min(p.start for p in timeline), push_end=max(p.end for p in timeline),
              push_force=tuple(timeline[0].force), push_at="link4" if link else "flange",
              pushes=tuple(timeline), window_delay=0.0, t_move=SETTLE_S,
              compensates=compensates, **fields)
    _check_scene(sc, timeline, names)
    if runs:
        known = {r.name: r for r in sc.runs}
        bad = [r for r in runs if r not in known]
        if bad:
            raise RequestSceneError("--runs", f"unknown run {bad[0]!r}; available: {', '.join(known)}")
        sc = replace(sc, runs=[known[r] for r in runs])
    return sc


def _check_scene(sc: Scenario, pushes, names) -> None:
    """Build the scene once: what MuJoCo or Pinocchio refuse, and each link push's body, by field."""
    try:
        scene = Scene(sc.scene_config())
    except SceneError as exc:
        raise RequestSceneError("arms", str(exc)) from None
    m = scene.model
    for p in pushes:
        if p.link is None:
            continue
        prefix = f"{scene.arms[p.arm].name}/"
        bodies = [m.body(b).name for b in range(m.nbody) if m.body(b).name.startswith(prefix)]
        if prefix + p.link not in bodies:
            raise RequestSceneError("--push", f"{names[p.arm]} ({scene.arms[p.arm].robot}) has no link {p.link!r}; "
                                    f"its links: {', '.join(b[len(prefix):] for b in bodies)}")


def _description(robots, pushes) -> str:
    return (f"a cell's own request: {' + '.join(robots)} holding the object still; pushes "
            f"{', '.join(pushes)} (s after {SETTLE_S:g} s settling).")


def command(path: str, sc: Scenario) -> str:
    """The ``--request FILE --push ...`` words that make ``sc`` again (the video's command)."""
    def text(p: Push) -> str:
        words = f"arm{p.arm + 1}:{','.join(f'{f:g}' for f in p.force)}@{p.start - SETTLE_S:g}-{p.end - SETTLE_S:g}"
        return words + (f"~{p.ramp:g}" if p.ramp else "") + (f":link={p.link}" if p.link else "")
    return f"--request {path} " + " ".join(f"--push {text(p)}" for p in sc.pushes)
