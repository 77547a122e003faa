"""Request -> Allocator -> response: the Python API behind the CLI and HTTP.

Warm allocators and robot models are cached per thread and per problem
structure, so repeated requests of one shape reuse a warm solver, and
concurrent threads never share one.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
import orjson

from coopload.core.allocator import Allocation, Allocator, ArmConfig
from coopload.core.grasp import rotation_from_quaternion
from coopload.errors import RequestError  # re-exported: service.RequestError
from coopload.robots.library import UnknownRobot, describe
from coopload.robots.kinematics import ArmKinematics, pose_matrix
from coopload.service.schemas.allocation import (
    AllocationRequest,
    AllocationResponse,
    AlphaPair,
    ArmDifference,
    CompareResponse,
    Comparison,
    JacobianArm,
    Norms,
    NormsPair,
    ResultWrench,
    RobotArm,
    Wrench,
    WrenchPair,
    quaternion_warning,
)

_CACHE_SIZE = 64
_log = logging.getLogger("coopload.service.allocate")
_local = threading.local()


def _cache(name: str) -> OrderedDict:
    c = getattr(_local, name, None)
    if c is None:
        c = OrderedDict()
        setattr(_local, name, c)
    return c


def _cached(name: str, key, make):
    c = _cache(name)
    value = c.get(key)  # one lookup on the per-request path (values are never None)
    if value is not None:
        c.move_to_end(key)
        return value
    value = c[key] = make()
    if len(c) > _CACHE_SIZE:
        c.popitem(last=False)
    return value


def _pose_key(p):
    return None if p is None else (tuple(p.position), tuple(p.orientation))


def arm_kinematics(arm, i: int = 0, looked_up: dict | None = None) -> ArmKinematics:
    """The warm model of robot-model arm ``i`` (a RobotArm, or a session's arm): bundled or registered
    robot (looked up once per request, so a robot added or replaced by another worker is current),
    base pose, tool offset and tool mass. RequestError naming the field for an unknown robot, wrong
    joint counts, or q past the joint limits."""
    desc = None if looked_up is None else looked_up.get(arm.robot)
    if desc is None:
        try:
            desc = describe(arm.robot)
        except UnknownRobot as exc:
            raise RequestError(f"arms.{i}.robot", str(exc)) from None
        if looked_up is not None:
            looked_up[arm.robot] = desc
    tool = arm.tool
    key = (desc.key, _pose_key(arm.base), None if tool is None else (_pose_key(tool), tool.mass, tuple(tool.com)))
    kin = _cached("kinematics", key, lambda: ArmKinematics(
        desc,
        None if arm.base is None else pose_matrix(arm.base.position, arm.base.orientation),
        None if tool is None else pose_matrix(tool.position, tool.orientation),
        0.0 if tool is None else tool.mass, None if tool is None else tool.com))
    n = kin.n
    if len(arm.q) != n or (arm.dq is not None and len(arm.dq) != n) or (
            arm.torque_limit is not None and len(arm.torque_limit) != n):
        for f in ("q", "dq", "torque_limit"):
            v = getattr(arm, f)
            if v is not None and len(v) != n:
                raise RequestError(f"arms.{i}.{f}", f"{desc.name} has {n} joints; '{f}' needs {n} entries "
                                   f"(got {len(v)})")
    past = kin.joints_past_limits(arm.q)
    if past:
        raise RequestError(f"arms.{i}.q", joint_limit_message(kin, arm.q, past, arm.name or f"arm{i + 1}"))
    return kin


def joint_limit_message(kin: ArmKinematics, q, past: list[int], arm: str) -> str:
    """What is wrong with q (``past``: kin.joints_past_limits(q)): the arm, each joint and its limits,
    and a hint when q looks like degrees."""
    lo, hi = kin.position_limit
    parts = []
    for j in past:
        unit = "m" if kin.prismatic[j] else "rad"
        parts.append(f"q[{j}] = {float(q[j]):.6g} {unit} is outside the position limits [{lo[j]:.6g}, "
                     f"{hi[j]:.6g}] {unit} of joint {kin.joint_names[j]!r}")
    msg = f"{arm} ({kin.robot}): " + "; ".join(parts)
    angles = [float(x) for x, p in zip(q, kin.prismatic) if not p]
    if angles and max(abs(a) for a in angles) > 2 * np.pi and all(abs(a - round(a)) < 1e-9 for a in angles):
        msg += " (degrees? q is in radians: multiply degrees by pi/180)"
    return msg


def wrench_vector(w: Wrench | None) -> np.ndarray:
    """A Wrench (or None: zero) as (6,) [N, N*m], force then torque."""
    return np.zeros(6) if w is None else np.array(w.force + w.torque, dtype=float)


def _wrench(v) -> ResultWrench:
    return ResultWrench(force=[float(x) for x in v[:3]], torque=[float(x) for x in v[3:6]])


def _limit3(v) -> list[float]:
    if v is None:
        return [np.inf] * 3
    if isinstance(v, (int, float)):
        return [float(v)] * 3
    return [np.inf if x is None else float(x) for x in v]


@dataclass
class ResolvedRequest:
    """A request's arms as the Allocator takes them (``resolve``): the structure and one tick's numbers.

    configs: per arm its ArmConfig (unique names, limits, shares, whether it compensates).
    grasps: (K, 3) COM to grasp point, world axes [m]. jacobians, biases: per arm (6, n) and (n,), or
    None for a grasp-only arm. disturbances: (K, 6) F_i^ext [N, N*m].
    """

    configs: list[ArmConfig]
    grasps: np.ndarray
    jacobians: list
    biases: list
    disturbances: np.ndarray


def resolve(request: AllocationRequest, compensating: Collection[int] | None = None) -> ResolvedRequest:
    """Per-tick numbers and the structure of the request (explicit or robot arms).

    compensating: the indices of the arms that compensate (a session's undisturbed arms); default:
    each arm's ``compensates``, else whether it has no disturbance.
    Arm names are made unique: a name that repeats an earlier arm's (given or default) becomes
    '<name>#<position>' (1-based), so limit names and results stay unambiguous."""
    request = validated(request)
    names, configs, grasps, jacobians, biases, disturbances = [], [], [], [], [], []
    robots = {}  # robot name -> description, for this request
    obj_pos = None if request.object_position is None else np.array(request.object_position)
    for i, arm in enumerate(request.arms):
        name = arm.name or f"arm{i + 1}"
        if name in names:
            name = f"{name}#{i + 1}"
        f_ext = wrench_vector(arm.disturbance)
        if compensating is not None:
            compensates = i in compensating
        else:
            compensates = arm.compensates if arm.compensates is not None else not np.any(f_ext)
        limit = None
        if isinstance(arm, RobotArm):  # robot name and joint counts are checked by arm_kinematics
            kin = arm_kinematics(arm, i, robots)
            jac, bias, grasp = kin.jacobian_bias_position(arm.q, arm.dq)
            grasp -= obj_pos
            limit = kin.torque_limits if arm.torque_limit is None else arm.torque_limit
        elif isinstance(arm, JacobianArm):
            jac, bias, grasp = np.array(arm.jacobian), np.array(arm.bias), np.array(arm.grasp)
            limit = arm.torque_limit
        else:
            jac, bias, grasp = None, None, np.array(arm.grasp)
        if limit is not None and not isinstance(limit, tuple):  # a robot's ratings come as a tuple
            limit = tuple(np.inf if x is None else float(x) for x in limit)
        il = arm.internal_limit
        names.append(name)
        configs.append(ArmConfig(name=name, compensates=bool(compensates),
                                 n_joints=None if jac is None else jac.shape[1], torque_limit=limit,
                                 mass_share=arm.share.mass, inertia_share=arm.share.inertia,
                                 internal_limit=None if il is None else (tuple(_limit3(il.force)),
                                                                         tuple(_limit3(il.torque)))))
        grasps.append(grasp)
        jacobians.append(jac)
        biases.append(bias)
        disturbances.append(f_ext)
    limit_specs(request, names)  # every limit names an arm of the request, at most one per kind and arm
    return ResolvedRequest(configs, np.array(grasps, dtype=float), jacobians, biases, np.array(disturbances))


def limit_specs(request: AllocationRequest, names) -> list[tuple[int, str, object]]:
    """(arm index, field, spec) of every limit of the request: the arms' ``contact`` first (in arm
    order), then ``limits`` in order; RequestError naming the field for an arm that is not one of
    ``names`` (the resolved arm names, or the ArmConfigs) or a second limit of one kind on one arm."""
    out = [(i, f"arms.{i}.contact", arm.contact) for i, arm in enumerate(request.arms) if arm.contact is not None]
    if not request.limits:
        return out
    names = [getattr(n, "name", n) for n in names]
    index = {name: i for i, name in enumerate(names)}
    seen = {(i, "contact"): where for i, where, _ in out}
    for j, spec in enumerate(request.limits):
        i = index.get(spec.arm)
        if i is None:
            raise RequestError(f"limits.{j}.arm", f"{spec.arm!r} is not an arm of this request (arms: "
                               f"{', '.join(names)})")
        if (i, spec.kind) in seen:
            raise RequestError(f"limits.{j}", f"{spec.arm} already has a {spec.kind} limit "
                               f"({seen[i, spec.kind]}); give one per arm")
        seen[i, spec.kind] = f"limits.{j}"
        out.append((i, f"limits.{j}", spec))
    return out


def _force_scale(request: AllocationRequest) -> float:
    """The unit [N] of rows scaled by the request's forces (the contact cone's): the desired force's
    order of magnitude (a power of 10, so that requests of one kind share a cached Allocator)."""
    f = max(1.0, math.hypot(*request.desired_wrench.force))  # builtins: a per-request cost
    return float(10.0 ** round(math.log10(f)))


def allocator_for(request: AllocationRequest, configs, method: str | None = None) -> Allocator:
    method = method or request.method
    il = request.internal_limit
    internal = None if il is None else (tuple(_limit3(il.force)), tuple(_limit3(il.torque)))
    time_limit = None if request.time_limit_ms is None else request.time_limit_ms / 1e3
    specs = limit_specs(request, configs)
    scale, limits_key = 1.0, ()
    if specs:
        if any(spec.uses_force_scale for _, _, spec in specs):
            scale = _force_scale(request)
        limits_key = (scale,) + tuple((i, _spec_key(spec)) for i, _, spec in specs)
    key = (method, request.solver, request.alpha_mode, internal, request.alpha is not None,
           time_limit, tuple(configs), limits_key)
    return _cached("allocators", key, lambda: Allocator(
        configs, method=method, solver=request.solver, alpha_mode=request.alpha_mode,
        internal_limit=internal, fixed_alpha=request.alpha is not None, time_limit_s=time_limit,
        limits=_build_limits(specs, configs, scale)))


def _spec_key(spec) -> tuple:
    """A limit spec by value, hashable (its fields; lists as tuples), for the Allocator cache."""
    return (type(spec).__name__,) + tuple(tuple(v) if isinstance(v, list) else v for v in spec.__dict__.values())


def _build_limits(specs, configs, scale: float) -> list:
    """The core limits of ``limit_specs``' entries (RequestError naming the field for a refused one)."""
    out = []
    for i, where, spec in specs:
        try:
            out.append(spec.build(i, configs[i].name, where, scale))
        except ValueError as exc:
            raise RequestError(where, str(exc)) from None
    return out


def validated(request, model: type = AllocationRequest, endpoint: str = "POST /v1/allocate"):
    """``request`` as a ``model``: an instance as it is, a dict validated as the body of ``endpoint``
    (pydantic's ValidationError names each bad field); TypeError for anything else."""
    if isinstance(request, model):
        return request
    if isinstance(request, dict):
        return model.model_validate(request)
    raise TypeError(f"request: {type(request).__name__}; pass an {model.__module__}.{model.__name__} or a dict "
                    f"of its fields (the JSON body of {endpoint}, as json.load gives it)")


def allocate(request: AllocationRequest | dict, method: str | None = None) -> AllocationResponse:
    """Solve one request (``method`` overrides the request's, for comparisons). A dict is validated
    as POST /v1/allocate validates its body.

    ``time_limit_ms`` (QP only) bounds the allocator's time for the request,
    diagnosis included (``Allocator``'s time_limit_s): past it the status is
    ``timeout`` and the wrenches are the nominal share at alpha = 0 (or the
    fixed alpha). Raises ``RequestError`` for requests that are inconsistent
    after the schema or numerically degenerate.
    """
    return to_response(*solve(request, method))


def allocate_json(request: AllocationRequest | dict, method: str | None = None) -> bytes:
    """``allocate`` straight to JSON bytes (the HTTP hot path): the same document as
    ``allocate(...).model_dump_json()``, built from plain lists and written by orjson."""
    return orjson.dumps(response_dict(*solve(request, method)))


def solve(request: AllocationRequest | dict, method: str | None = None):
    """(core Allocation, arm configs, grasps) for one request; see ``allocate``."""
    request = validated(request)
    return solve_resolved(request, resolve(request), method=method)


def solve_resolved(request: AllocationRequest, resolved: ResolvedRequest, method: str | None = None):
    """``solve`` on numbers already resolved (``resolve``): (core Allocation, arm configs, grasps)."""
    configs, grasps = resolved.configs, resolved.grasps
    alloc = allocator_for(request, configs, method)
    args = (wrench_vector(request.desired_wrench), grasps, resolved.disturbances, resolved.jacobians,
            resolved.biases, rotation_from_quaternion(request.object_orientation))
    result = run_allocator(request, alloc, configs, args)
    result.warnings += quaternion_warnings(request)
    return result, configs, grasps


def run_allocator(request: AllocationRequest, alloc: Allocator, configs, args) -> Allocation:
    """``alloc.allocate(*args)`` with the service's error handling, fallback and checks (``args``:
    desired wrench, grasps, disturbances, Jacobians, biases, object rotation). Sessions keep
    ``alloc`` (``allocator_for``'s) and come in here each tick."""
    with np.errstate(all="ignore"):
        try:
            result = alloc.allocate(*args, alpha=request.alpha)
        except ValueError as exc:  # the allocator's own checks (e.g. singular grasps)
            raise RequestError("(request)", f"{exc}; check the scales of grasps, Jacobians and share "
                               "weights") from None
        except Exception:  # a backend or the diagnosis gave up on these numbers: solver_failed
            if alloc.method != "qp":
                raise
            _log.exception("QP allocation raised; answering status solver_failed")
            result = alloc.fallback(*args, alpha=request.alpha, status="solver_failed")
    for i, (arm, config) in enumerate(zip(request.arms, configs)):
        if arm.name is not None and config.name != arm.name:
            result.warnings.append(f"arms.{i}.name: {arm.name!r} repeats an earlier arm's name; this arm is "
                                   f"{config.name!r} in the results and limit names")
    result.warnings += _grasp_warnings(request, configs, args[1])
    if not _finite(result):
        raise RequestError("(request)", "the allocation is not finite for these numbers (an ill-conditioned "
                           "grasp or Jacobian); check the scales of grasps, Jacobians and share weights")
    return result


def _grasp_warnings(request: AllocationRequest, configs, grasps: np.ndarray) -> list[str]:
    """Robot-model arms whose grasp point (forward kinematics) is past max_grasp_distance from the COM."""
    limit = request.max_grasp_distance
    d = list(map(math.hypot, *grasps.T.tolist()))  # K numbers: builtins beat ufuncs
    if max(d) <= limit:  # the usual case
        return []
    return [f"{configs[i].name}: its grasp point (forward kinematics) is {d[i]:.3g} m from "
            f"object_position, more than max_grasp_distance ({limit:g} m): the grasp should lie on the object; "
            "check the arm's base, tool and q (radians), and object_position"
            for i, arm in enumerate(request.arms) if isinstance(arm, RobotArm) and d[i] > limit]


def quaternion_warnings(request) -> list[str]:
    """Each quaternion of ``request`` (an AllocationRequest, or a session's SessionOpen: its arms' base
    and tool poses) that was given with a norm other than 1."""
    found = [quaternion_warning("object_orientation", getattr(request, "object_orientation", None))]
    for i, arm in enumerate(request.arms):
        for part in ("base", "tool"):
            pose = getattr(arm, part, None)
            if pose is not None and quaternion_warning("", pose.orientation) is not None:  # rare: name it
                found.append(quaternion_warning(f"arms.{i}.{part}.orientation", pose.orientation))
    return [w for w in found if w is not None]


def _finite(r: Allocation) -> bool:
    # every number of the answer, as Python floats (tolist, then math.isfinite: a few dozen numbers,
    # where numpy's per-call cost would dominate every session tick)
    vals = [r.max_limit_ratio]
    for a in (r.wrenches, r.internal, r.object_wrench, r.residual, r.analytic_wrenches, *r.torques):
        if a is not None:
            vals += a.ravel().tolist() if type(a) is np.ndarray else np.ravel(a).tolist()
    alpha = r.alpha
    if alpha is not None:
        vals += [alpha] if type(alpha) is float else np.ravel(alpha).tolist()
    for c in r.conflicts + r.violations:
        vals += (c["excess"], c["limit"], c.get("value") or 0.0)
    return all(map(math.isfinite, vals))


def _wrench_dict(v) -> dict:
    v = np.asarray(v, dtype=float).tolist()
    return {"force": v[:3], "torque": v[3:6]}


def _excess_dict(d: dict) -> dict:
    return {"name": d["name"], "limit": float(d["limit"]),
            "value": None if d.get("value") is None else float(d["value"]), "excess": float(d["excess"])}


def _contact_dict(r: Allocation, i: int, name: str) -> dict | None:
    st = r.contacts[i] if r.contacts else None
    if st is None:
        return None
    return {"wrench": _wrench_dict(st.wrench), "margin": float(st.margin), "margin_row": f"{name}.contact.{st.row}"}


def response_dict(r: Allocation, configs, grasps) -> dict:
    """The response as plain JSON types, keys in AllocationResponse's order."""
    arms = [{"name": c.name, "grasp": np.asarray(grasps[i], dtype=float).tolist(),
             "wrench": _wrench_dict(r.wrenches[i]), "analytic_wrench": _wrench_dict(r.analytic_wrenches[i]),
             "torque": None if r.torques[i] is None else np.asarray(r.torques[i], dtype=float).tolist(),
             "internal_wrench": _wrench_dict(r.internal[i]),
             "grip": None if r.grip is None else _wrench_dict(r.grip[i]),
             "contact": _contact_dict(r, i, c.name)}
            for i, c in enumerate(configs)]
    alpha = None if r.alpha is None else np.asarray(r.alpha, dtype=float).tolist()
    return {"status": r.status, "method": r.method, "solver": r.solver, "alpha": alpha, "arms": arms,
            "object_wrench": _wrench_dict(r.object_wrench), "residual": _wrench_dict(r.residual),
            "active_limits": list(r.active_limits), "conflicts": [_excess_dict(c) for c in r.conflicts],
            "violations": [_excess_dict(v) for v in r.violations],
            "max_limit_ratio": float(r.max_limit_ratio), "solve_time_us": float(r.solve_time_us),
            "iterations": int(r.iterations), "accuracy": r.accuracy, "frame": "world",
            "warnings": list(r.warnings)}


def to_response(r: Allocation, configs, grasps) -> AllocationResponse:
    """The validated response model (the schema re-checks every number)."""
    return AllocationResponse.model_validate(response_dict(r, configs, grasps))


def _norms(w: ResultWrench) -> Norms:
    return Norms(force=float(np.linalg.norm(w.force)), torque=float(np.linalg.norm(w.torque)))


def compare(request: AllocationRequest | dict) -> CompareResponse:
    """The analytic allocation (alpha from the request, default 1) and the QP on the same request,
    with what differs: the limits the analytic one violates, alpha, per-arm wrenches, residuals.
    A dict is validated as POST /v1/compare validates its body."""
    request = validated(request, endpoint="POST /v1/compare")
    analytic = allocate(request, method="analytic")
    qp = allocate(request, method="qp")
    diffs = []
    for a, q in zip(analytic.arms, qp.arms):
        d = np.array(q.wrench.force + q.wrench.torque) - np.array(a.wrench.force + a.wrench.torque)
        w = _wrench(d)
        diffs.append(ArmDifference(name=a.name, wrench=w, norms=_norms(w)))
    return CompareResponse(
        analytic=analytic, qp=qp,
        differences=Comparison(
            analytic_violations=list(analytic.violations),
            analytic_max_limit_ratio=analytic.max_limit_ratio, qp_max_limit_ratio=qp.max_limit_ratio,
            alpha=AlphaPair(analytic=analytic.alpha, qp=qp.alpha), wrench_difference=diffs,
            residual=WrenchPair(analytic=analytic.residual, qp=qp.residual),
            residual_norm=NormsPair(analytic=_norms(analytic.residual), qp=_norms(qp.residual))))
