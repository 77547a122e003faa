"""Request -> Allocator -> response: the Python API behind the CLI and HTTP.

Warm allocators and robot models are cached per thread and per problem
structure, so repeated requests of one shape reuse a warm solver, and
concurrent threads never share one.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from .core import Allocation, Allocator, ArmConfig
from .grasp import rotation_from_quaternion
from .robot import ArmKinematics, pose_matrix
from .schema import AllocationRequest, AllocationResponse, ArmResult, LimitExcess, Wrench

_CACHE_SIZE = 64
_local = threading.local()


def _cache(name: str) -> OrderedDict:
    c = getattr(_local, name, None)
    if c is None:
        c = OrderedDict()
        setattr(_local, name, c)
    return c


def _cached(name: str, key, make):
    c = _cache(name)
    if key in c:
        c.move_to_end(key)
        return c[key]
    value = c[key] = make()
    if len(c) > _CACHE_SIZE:
        c.popitem(last=False)
    return value


def _pose_key(p):
    return None if p is None else (tuple(p.position), tuple(p.orientation))


def _kinematics(arm) -> ArmKinematics:
    key = (arm.robot, _pose_key(arm.base), _pose_key(arm.tool))
    return _cached("kinematics", key, lambda: ArmKinematics(
        arm.robot,
        None if arm.base is None else pose_matrix(arm.base.position, arm.base.orientation),
        None if arm.tool is None else pose_matrix(arm.tool.position, arm.tool.orientation)))


def _wrench_vec(w: Wrench | None) -> np.ndarray:
    return np.zeros(6) if w is None else np.array(w.force + w.torque, dtype=float)


def _wrench(v) -> Wrench:
    return Wrench(force=[float(x) for x in v[:3]], torque=[float(x) for x in v[3:6]])


def _limit3(v) -> list[float]:
    if v is None:
        return [np.inf] * 3
    if isinstance(v, (int, float)):
        return [float(v)] * 3
    return [np.inf if x is None else float(x) for x in v]


def resolve(request: AllocationRequest):
    """Per-tick numbers and the structure of the request (explicit or robot arms)."""
    names, configs, grasps, jacobians, biases, disturbances = [], [], [], [], [], []
    obj_pos = None if request.object_position is None else np.array(request.object_position)
    for i, arm in enumerate(request.arms):
        name = arm.name or f"arm{i + 1}"
        f_ext = _wrench_vec(arm.disturbance)
        compensates = arm.compensates if arm.compensates is not None else not np.any(f_ext)
        limit = None
        if arm.robot is not None:
            kin = _kinematics(arm)
            if len(arm.q) != kin.n or (arm.dq is not None and len(arm.dq) != kin.n):
                raise RequestError(f"arms.{i}.q", f"{arm.robot} has {kin.n} joints; q and dq need {kin.n} "
                                   f"entries (got {len(arm.q)}{'' if arm.dq is None else f', {len(arm.dq)}'})")
            if arm.torque_limit is not None and len(arm.torque_limit) != kin.n:
                raise RequestError(f"arms.{i}.torque_limit",
                                   f"{arm.robot} has {kin.n} joints; got {len(arm.torque_limit)} limits")
            st = kin.state(arm.q, arm.dq)
            jac, bias, grasp = st.jacobian, st.bias, st.position - obj_pos
            limit = kin.torque_limit if arm.torque_limit is None else arm.torque_limit
        elif arm.jacobian is not None:
            jac, bias, grasp = np.array(arm.jacobian), np.array(arm.bias), np.array(arm.grasp)
            limit = arm.torque_limit
        else:
            jac, bias, grasp = None, None, np.array(arm.grasp)
        if limit is not None:
            limit = tuple(np.inf if x is None else float(x) for x in limit)
        names.append(name)
        configs.append(ArmConfig(name=name, compensates=bool(compensates),
                                 n_joints=None if jac is None else jac.shape[1], torque_limit=limit,
                                 mass_share=arm.share.mass, inertia_share=arm.share.inertia))
        grasps.append(grasp)
        jacobians.append(jac)
        biases.append(bias)
        disturbances.append(f_ext)
    return configs, np.array(grasps, dtype=float), jacobians, biases, np.array(disturbances)


class RequestError(ValueError):
    """A request that passed the schema but is inconsistent; ``field`` is its path."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


def allocator_for(request: AllocationRequest, configs, method: str | None = None) -> Allocator:
    method = method or request.method
    il = request.internal_limit
    internal = None if il is None else (tuple(_limit3(il.force)), tuple(_limit3(il.torque)))
    time_limit = None if request.time_limit_ms is None else request.time_limit_ms / 1e3
    key = (method, request.solver, request.alpha_mode, internal, request.alpha is not None,
           time_limit, tuple(configs))
    return _cached("allocators", key, lambda: Allocator(
        configs, method=method, solver=request.solver, alpha_mode=request.alpha_mode,
        internal_limit=internal, fixed_alpha=request.alpha is not None, time_limit_s=time_limit))


def allocate(request: AllocationRequest, method: str | None = None) -> AllocationResponse:
    """Solve one request (``method`` overrides the request's, for comparisons)."""
    configs, grasps, jacobians, biases, disturbances = resolve(request)
    alloc = allocator_for(request, configs, method)
    result = alloc.allocate(
        _wrench_vec(request.desired_wrench), grasps, disturbances, jacobians, biases,
        rotation_from_quaternion(request.object_orientation), alpha=request.alpha)
    return to_response(result, configs, grasps)


def to_response(r: Allocation, configs, grasps) -> AllocationResponse:
    arms = [ArmResult(name=c.name, grasp=[float(x) for x in grasps[i]], wrench=_wrench(r.wrenches[i]),
                      analytic_wrench=_wrench(r.analytic_wrenches[i]),
                      torque=None if r.torques[i] is None else [float(x) for x in r.torques[i]],
                      internal_wrench=_wrench(r.internal[i]))
            for i, c in enumerate(configs)]
    alpha = [float(a) for a in r.alpha] if isinstance(r.alpha, np.ndarray) else float(r.alpha)
    return AllocationResponse(
        status=r.status, method=r.method, solver=r.solver, alpha=alpha, arms=arms,
        object_wrench=_wrench(r.object_wrench), residual=_wrench(r.residual),
        active_limits=r.active_limits, conflicts=[LimitExcess(**c) for c in r.conflicts],
        violations=[LimitExcess(**v) for v in r.violations], max_limit_ratio=float(r.max_limit_ratio),
        solve_time_us=float(r.solve_time_us), iterations=int(r.iterations))
