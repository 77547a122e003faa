"""Streaming control sessions, transport-free: the paper's detect -> isolate -> compensate
pipeline, one tick at a time.

A ``Session`` is opened with a structure (``SessionOpen``: the arms' robots, base and
tool poses, limits and shares; the method, solver and alpha mode; the observer's
settings) and then stepped with one ``SessionTick`` per control tick (joint
positions, velocities and measured torques, the object's pose and the desired
object wrench). Per arm and tick, in this order:

1. the momentum observer (``allocator.observer``): r -> tau_ext, the total external
   joint torque, with M ddq + C dq + g = tau + tau_ext and dt from the ticks' ``t``;
2. the grasp load removed: tau_coll = r + J^T F_wrist, with the tick's measured
   ``wrist_wrench`` (the wrench the arm applies to the object at its grasp point,
   world axes) or, when none is given, the wrench commanded on the previous tick.
   J^T F_wrist goes through r's own first-order filter: the observer is given the
   object's torque on the arm, -J^T F_wrist, as a known external torque (in its
   integral), so its residual is tau_coll itself. In steady state this is exactly
   r + J^T F_wrist; in a transient it keeps a change of the grasp load (every new
   command) from reading as a collision for the filter's time constant 1/K_I, and
   a session starts at tau_coll = 0 even with a loaded grasp;
3. detection with hysteresis: hit when some |tau_coll,j| > threshold_j, until every
   |tau_coll,j| < release * threshold_j;
4. isolation: while hit, F^ext = (J^T)^+ tau_coll, the undamped Moore-Penrose inverse
   ((J J^T)^-1 J, or least squares where J J^T is singular); otherwise zero, so
   noise below the threshold is never compensated;
5. the allocation, through ``service.run_allocator`` with the arm configs
   ``service.resolve`` gives the ``AllocationRequest`` made once at open (validated as
   POST /v1/allocate validates it), the arms not hit compensating (``resolve``'s
   ``compensating``), and the Allocator ``service.allocator_for`` gives them, both kept
   per pattern of hit arms; J and b come from the calls ``resolve`` makes
   (``jacobian_bias_position``): the same answer as POST /v1/allocate for these arms,
   pose, desired wrench and disturbances (an arm that is hit has a non-zero
   disturbance and so, by the request's default, does not compensate).

Ticks given as dicts or JSON text (msgpack: ``ticks.from_msgpack`` first) are decoded by one typed decoder,
msgspec's (coopload/streaming/ticks.py: keys, types, shapes, bounds, finiteness), then checked
against the session (joint counts, t increasing); a refused tick is explained by the
``SessionTick`` model, which names every bad field. A ``SessionTick`` instance is taken as
validated. Opens are validated in pydantic's strict mode; ticks just as strictly: a number is a
JSON int or float (never a bool or a string).

Robots are resolved as /v1/allocate resolves robot-model arms (the service's
kinematics lookup), so every robot the service knows works in a session.
Kinematics objects, observers and the warm Allocator are kept across ticks.
One Session per thread at a time (its observers own pinocchio Data).
"""

from __future__ import annotations

import time
from operator import ge, gt

import numpy as np
from scipy.linalg.lapack import dposv as _dposv
from pydantic import BaseModel, ValidationError
from pydantic_core import PydanticCustomError

from coopload.service import allocate as service
from coopload.service.errors import format_validation_error
from coopload.service.schemas.allocation import (
    AllocationRequest,
    held_wrench,
    _nonzero_quaternion,
    quaternion_warning,
)
# the session's frames, re-exported here (their one address before the schemas moved to service/)
from coopload.service.schemas.sessions import (  # noqa: F401
    ARM_FIELDS,
    DEFAULT_THRESHOLD,
    MAX_GAIN,
    ArmSample,
    ObserverSettings,
    SessionArm,
    SessionOpen,
    SessionTick,
)
from coopload.streaming.frames import ArmTick, SessionError, TickResult, _wd, dumps  # noqa: F401 (re-exported)
from coopload.streaming import ticks
from coopload.streaming.observer import MomentumObserver
from coopload.core.grasp import rotation_from_quaternion
from coopload.core.native import fastpath


def _parse(model: type[BaseModel], data):
    """A ``model`` from an instance, a dict, or JSON bytes/str, strictly (no bool or string for a
    number); SessionError naming each bad field."""
    if isinstance(data, model):
        return data
    try:
        if isinstance(data, (bytes, bytearray, str)):
            return model.model_validate_json(data, strict=True)
        return model.model_validate(data, strict=True)
    except ValidationError as exc:
        raise SessionError(format_validation_error(exc, document="frame")) from None


def parse_open(data) -> SessionOpen:
    """A SessionOpen from a model, a dict, or JSON bytes/str; SessionError naming each bad field."""
    return _parse(SessionOpen, data)


def parse_tick(data) -> SessionTick:
    """A SessionTick from a model, a dict, or JSON bytes/str; SessionError naming each bad field."""
    return _parse(SessionTick, data)


def _rest_q(robot: str, i: int) -> list[float]:
    """The open's placeholder q (one per joint, by the lookup POST /v1/allocate uses,
    ``library.describe``): 0 moved into each joint's position limits (a Panda's joint 4 excludes 0)."""
    from coopload.robots.library import UnknownRobot, describe, pinocchio_model
    try:
        m = pinocchio_model(describe(robot))
    except UnknownRobot as exc:
        raise SessionError([{"field": f"arms.{i}.robot", "message": str(exc)}]) from None
    if m.nq != m.nv:
        return [0.0] * int(m.nv)
    return np.clip(0.0, m.lowerPositionLimit, m.upperPositionLimit).tolist()


class _Arm:
    """Per-arm state across ticks."""

    def __init__(self, request_arm, kin, gain: float, threshold: np.ndarray, release: float):
        self.req = request_arm
        self.kin = kin
        self.n = kin.n
        self.observer = MomentumObserver(kin.model, gain)
        self.threshold = threshold
        self.release = release * threshold
        self.threshold_list, self.release_list = self.threshold.tolist(), self.release.tolist()
        self.hit = False
        self.commanded = np.zeros(6)  # the previous tick's wrench: the default wrist wrench
        self.grasp_load = self.commanded  # the wrist wrench the last tick removed (measured or commanded)
        self.disturbance = np.zeros(6)
        self.tau_coll = np.zeros(self.n)
        self.q = self.dq = np.zeros(self.n)  # the last tick's


class Session:
    """One streaming session (see the module docstring). ``step`` per tick."""

    def __init__(self, spec: SessionOpen | dict | bytes | str):
        self.spec = spec = parse_open(spec)
        obs = spec.observer
        arms = []
        for i, a in enumerate(spec.arms):
            arm = a.model_dump(exclude_none=True)
            arm["q"] = _rest_q(a.robot, i)
            arm["dq"] = [0.0] * len(arm["q"])
            arms.append(arm)
        body = {"method": spec.method, "solver": spec.solver, "alpha_mode": spec.alpha_mode, "alpha": spec.alpha,
                "time_limit_ms": spec.time_limit_ms, "object_position": [0.0, 0.0, 0.0], "arms": arms,
                "max_grasp_distance": spec.max_grasp_distance}
        if spec.internal_limit is not None:
            body["internal_limit"] = spec.internal_limit.model_dump()
        if spec.limits:
            body["limits"] = [lim.model_dump() for lim in spec.limits]
        if spec.object is not None:
            body["object"] = spec.object.model_dump()
        # a tick without desired_wrench: the object's weight held (zero without an object)
        self._held = None if spec.object is None else held_wrench(spec.object, None, None)
        try:  # the structure, validated exactly as POST /v1/allocate validates a request
            self.request = AllocationRequest.model_validate(body)
            configs = service.resolve(self.request).configs
        except ValidationError as exc:
            raise SessionError(format_validation_error(exc, document="frame")) from None
        except service.RequestError as exc:
            raise SessionError([{"field": exc.field, "message": exc.message}]) from None
        # the kinematics objects the service resolved (tool and base folded in)
        kins = [service.arm_kinematics(ra, i) for i, ra in enumerate(self.request.arms)]
        threshold = obs.threshold
        self._arms: list[_Arm] = []
        for i, (req_arm, kin) in enumerate(zip(self.request.arms, kins)):
            if isinstance(threshold, list) and len(threshold) != kin.n:
                raise SessionError([{"field": "observer.threshold",
                                     "message": f"{len(threshold)} entries; arm {i} ({req_arm.robot}) has {kin.n} "
                                     "joints: give one number, or one per joint"}])
            thr = np.broadcast_to(np.asarray(threshold, dtype=float), (kin.n,)).copy()
            self._arms.append(_Arm(req_arm, kin, obs.gain, thr, obs.release))
        self.names = [c.name for c in configs]
        self._open_warnings = service.quaternion_warnings(spec)  # the base and tool poses, as given
        self.n_joints = [a.n for a in self._arms]
        self._configs: dict[tuple, list] = {}  # per pattern of disturbed arms: resolve's ArmConfigs
        self.last_t: float | None = None
        self.last_seq: int | None = None
        self.ticks = 0
        self._quat_in, self._quat_unit = list(_IDENTITY), list(_IDENTITY)  # the decoded orientation's memo
        self._quat = self._rot = None  # the last orientation and its rotation matrix
        self._pose = (np.zeros(6), np.zeros(3), list(_IDENTITY))  # the last tick's F_o^d, COM, quaternion
        #: None, or what each step hands its tick and answer (``streaming.record.Recorder.session_tick``)
        self.recorder = None

    def describe(self) -> dict:
        """What the session resolved: arm names, joint counts, torque limits, thresholds (the 'opened' frame)."""
        out = []
        for name, a in zip(self.names, self._arms):
            lim = a.kin.torque_limit if a.req.torque_limit is None else a.req.torque_limit
            out.append({"name": name, "robot": a.req.robot, "n_joints": a.n,
                        "torque_limit": [None if x is None or not np.isfinite(x) else float(x) for x in lim],
                        "threshold": a.threshold.tolist(), "release": a.release.tolist()})
        return {"arms": out, "method": self.request.method, "solver": self.request.solver,
                "alpha_mode": self.request.alpha_mode, "observer_gain": self.spec.observer.gain}

    def _check(self, tick) -> None:
        """A decoded tick (a SessionTick or a TickFrame) against the session: arms, joint counts, t."""
        if (len(tick.arms) == len(self._arms) and (self.last_t is None or tick.t > self.last_t)
                and all(len(s.q) == len(s.dq) == len(s.tau) == a.n for s, a in zip(tick.arms, self._arms))):
            return  # the usual case
        errors = []
        if len(tick.arms) != len(self._arms):
            errors.append({"field": "arms", "message": f"{len(tick.arms)} arms; the session has "
                           f"{len(self._arms)}"})
        for i, (s, a) in enumerate(zip(tick.arms, self._arms)):
            for key in ("q", "dq", "tau"):
                if len(getattr(s, key)) != a.n:
                    errors.append({"field": f"arms.{i}.{key}", "message": f"{len(getattr(s, key))} entries; "
                                   f"{self.names[i]} ({a.req.robot}) has {a.n} joints"})
        if self.last_t is not None and not tick.t > self.last_t:
            errors.append({"field": "t", "message": f"{tick.t!r} s is not after the previous tick's "
                           f"{self.last_t!r} s: tick times must increase"})
        if errors:
            raise SessionError(errors)

    def _check_positions(self, samples) -> None:
        # q within each joint's position limits, as POST /v1/allocate checks it; before the
        # observers take the sample, so a refused tick changes nothing
        errors = []
        for i, ((x, _), a) in enumerate(zip(samples, self._arms)):
            past = a.kin.joints_past_limits(x[0])
            if past:
                errors.append({"field": f"arms.{i}.q",
                               "message": service.joint_limit_message(a.kin, x[0], past, self.names[i])})
        if errors:
            raise SessionError(errors)

    def _pattern(self, disturbed: tuple) -> tuple:
        # (resolve's configs: names, limits, shares, the undisturbed arms compensating; the warm Allocator)
        entry = self._configs.get(disturbed)
        if entry is None:
            compensating = frozenset(i for i, d in enumerate(disturbed) if not d)
            configs = service.resolve(self.request, compensating=compensating).configs
            entry = self._configs[disturbed] = (configs, service.allocator_for(self.request, configs))
        return entry

    def _decoded(self, tick):
        """A tick's numbers (seq, t, desired, pos, quat, samples): a SessionTick as validated, anything
        else through the typed decoder (coopload/streaming/ticks.py). A refused tick raises
        SessionError naming every bad field (the model's explanation: the decoder stops at the first)."""
        if isinstance(tick, SessionTick):
            self._check(tick)
            return self._numbers(tick)
        try:
            frame = ticks.decode(tick)
        except ticks.Refused as exc:
            raise self._refusal(tick, exc) from None
        self._check(frame)
        return self._frame_numbers(frame)

    @staticmethod
    def _refusal(tick, exc) -> SessionError:
        # the model names every bad field (a JSON NaN included); the decoder's own first problem when
        # the model has none (or cannot read the tick)
        if isinstance(tick, (dict, bytes, bytearray, str)):
            try:
                parse_tick(tick)
            except SessionError as named:
                return named
        return SessionError([ticks.error(exc)])

    def _frame_numbers(self, frame: ticks.TickFrame):
        w = frame.desired_wrench
        if w is ticks.UNSET:  # the object's weight held (zero without an object)
            desired = np.zeros(6) if self._held is None else self._held.copy()
        else:
            desired = np.array(w.force + w.torque)
        quat = frame.object_orientation
        if quat is ticks.UNSET:
            quat = _IDENTITY
        elif quat != self._quat_in:  # normalised as the model does it, memoised (usually constant)
            try:
                unit = _nonzero_quaternion(quat)
            except PydanticCustomError as exc:  # all zero
                raise SessionError([{"field": "object_orientation", "message": str(exc)}]) from None
            self._quat_in, self._quat_unit = quat, unit
            quat = unit
        else:
            quat = self._quat_unit
        samples = [(np.array((a.q, a.dq, a.tau)), None if a.wrist_wrench is None else
                    np.array(a.wrist_wrench.force + a.wrist_wrench.torque)) for a in frame.arms]
        return frame.seq, frame.t, desired, np.array(frame.object_position), quat, samples

    def _numbers(self, tick: SessionTick):
        # a validated model's numbers, as _fast gives them
        w = tick.desired_wrench
        desired = np.array(w.force + w.torque, dtype=float)
        if "desired_wrench" not in tick.model_fields_set and self._held is not None:
            desired = self._held.copy()
        samples = [(np.array((s.q, s.dq, s.tau), dtype=float), None if s.wrist_wrench is None else
                    np.array(s.wrist_wrench.force + s.wrist_wrench.torque, dtype=float)) for s in tick.arms]
        return (tick.seq, tick.t, desired,
                np.array(tick.object_position, dtype=float), tick.object_orientation, samples)

    def step(self, tick: SessionTick | dict | bytes | str, skipped: int = 0) -> TickResult:
        """One tick -> its TickResult. A bad tick raises SessionError (naming the field) and
        changes nothing: the session stays usable. (A tick the allocation refuses, RequestError,
        has been taken by the observers.) ``skipped``: ticks the transport dropped before this one;
        the observers integrate over the whole dt since the last tick stepped."""
        t0 = time.perf_counter()
        seq, t, desired, obj, quat, samples = self._decoded(tick)
        self._check_positions(samples)
        dt = None if self.last_t is None else t - self.last_t
        per_arm = [self._arm_step(a, x, wrist, dt) for (x, wrist), a in zip(samples, self._arms)]
        self.last_t, self.last_seq = t, seq  # the observers have taken this sample
        self.ticks += 1
        self._pose = (desired, obj, quat)  # for allocation_request
        if quat is not self._quat:  # the rotation of the last orientation seen, kept
            self._quat, self._rot = quat, rotation_from_quaternion(quat)
        jacobians, biases, positions = zip(*per_arm)
        configs, alloc = self._pattern(tuple(a.hit and any(a.disturbance.tolist()) for a in self._arms))
        result = service.run_allocator(self.request, alloc, configs,
                                       (desired, np.array(positions) - obj,
                                        np.array([a.disturbance for a in self._arms]), list(jacobians),
                                        list(biases), self._rot))
        # the allocation's arrays are its own (made per call): taken as they are
        wrenches, internal = np.asarray(result.wrenches, dtype=float), np.asarray(result.internal, dtype=float)
        arms = []
        for i, a in enumerate(self._arms):
            a.commanded = wrenches[i]
            arms.append(ArmTick(configs[i].name, wrenches[i], np.asarray(result.torques[i], dtype=float),
                                a.tau_coll, a.hit, a.disturbance, internal[i]))
        alpha = result.alpha
        if alpha is not None and type(alpha) is not float:
            alpha = float(alpha) if np.ndim(alpha) == 0 else np.asarray(alpha, dtype=float).tolist()
        out = TickResult(seq, t, result.status, alpha, arms, np.array(result.object_wrench, dtype=float),
                         np.array(result.residual, dtype=float), (time.perf_counter() - t0) * 1e6, skipped,
                         list(result.warnings) + self._open_warnings + self._tick_warnings(quat, samples))
        if self.recorder is not None:  # queues the arrays (a background thread writes them)
            self.recorder.session_tick(self, samples, desired, obj, quat, result.active_limits, out)
        return out

    @staticmethod
    def _arm_step(a: _Arm, x: np.ndarray, wrist, dt) -> tuple:
        """One arm's sample (x: q, dq, tau rows): observer, detection, isolation; (J, b, grasp position)."""
        q, dq = x[0], x[1]
        # J and b as POST /v1/allocate computes them (resolve: jacobian_bias_position)
        jac, bias, position = a.kin.jacobian_bias_position(q, dq)
        if wrist is None:
            wrist = a.commanded
        a.grasp_load = wrist
        # the object's torque on the arm, -J^T F_wrist, enters the observer as a known external
        # torque: its residual is then r + J^T F_wrist through r's own filter (see the docstring)
        tau_coll = a.observer.update_grasp(q, dq, x[2], jac, wrist, dt=dt)
        mag = list(map(abs, tau_coll.tolist()))  # n floats: builtins beat ufuncs here
        a.hit = any(map(ge, mag, a.release_list)) if a.hit else any(map(gt, mag, a.threshold_list))
        a.disturbance = _isolate(jac, tau_coll) if a.hit else np.zeros(6)
        a.tau_coll, a.q, a.dq = tau_coll, q, dq
        return jac, bias, position

    def _tick_warnings(self, quat, samples) -> list[str]:
        """The tick's orientation given off unit norm, and the signs of a tau without the grasp load:
        every arm flagged hit, or a disturbance that is the arm's own grasp load."""
        out = [w for w in (quaternion_warning("object_orientation", quat),) if w is not None]
        hit = [i for i, a in enumerate(self._arms) if a.hit]
        if not hit:
            return out
        signs = []
        if len(hit) == len(self._arms) > 1:
            signs.append(f"every arm is flagged hit ({', '.join(self.names)}), so none compensates (alpha 0)")
        own = [i for i in hit if _same_wrench(self._arms[i].disturbance, self._arms[i].grasp_load)]
        if own:
            source = ("its wrist_wrench", "the wrench commanded on the previous tick")
            which = ", ".join(f"{self.names[i]} ({source[samples[i][1] is None]})" for i in own)
            signs.append(f"the estimated disturbance of {which} equals that arm's own grasp load (within "
                         f"{GRASP_LOAD_MATCH:.0%})")
        if signs:
            out.append("; ".join(signs) + ": " + GRASP_LOAD_HINT)
        return out

    def allocation_request(self) -> dict:
        """The POST /v1/allocate request that the last tick allocated (its disturbances included)."""
        body = self.request.model_dump(mode="json", exclude_none=True, exclude={"arms"})
        desired, obj, quat = self._pose
        body["desired_wrench"] = _wd(desired)
        body["object_position"], body["object_orientation"] = obj.tolist(), list(quat)
        body["arms"] = []
        for a in self._arms:
            arm = a.req.model_dump(mode="json", exclude_none=True, exclude={"q", "dq", "disturbance"})
            arm["q"], arm["dq"] = a.q.tolist(), a.dq.tolist()
            d = a.disturbance.tolist()
            arm["disturbance"] = {"force": d[:3], "torque": d[3:]}
            body["arms"].append(arm)
        return body


_IDENTITY = [1.0, 0.0, 0.0, 0.0]  # the default orientation (w, x, y, z); never mutated


#: A disturbance within this fraction (of the grasp load's norm) of an arm's grasp load "equals" it.
GRASP_LOAD_MATCH = 0.1
GRASP_LOAD_HINT = ("the likely cause is a measured tau without the grasp load: tau must include J^T F of the "
                   "wrench F each arm applies to the object, which the session removes with the tick's "
                   "wrist_wrench (or, without one, the wrench commanded on the previous tick); see docs/sessions.md, "
                   "'The grasp load in tau'")


def _same_wrench(d: np.ndarray, load: np.ndarray) -> bool:
    # 6 floats, spelled out: builtins beat ufuncs and generators here (every tick of a collision)
    a0, a1, a2, a3, a4, a5 = d.tolist()
    b0, b1, b2, b3, b4, b5 = load.tolist()
    n2 = b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3 + b4 * b4 + b5 * b5
    e0, e1, e2, e3, e4, e5 = a0 - b0, a1 - b1, a2 - b2, a3 - b3, a4 - b4, a5 - b5
    return 0.0 < n2 and e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3 + e4 * e4 + e5 * e5 <= GRASP_LOAD_MATCH ** 2 * n2


_ISOLATE = getattr(fastpath(), "isolate", None)


def _isolate(jac: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """(J^T)^+ tau (6,), undamped: (J J^T)^-1 J tau by Cholesky where J J^T is well conditioned
    (smallest pivot above 1e-6 of the largest: condition number below ~1e12), else least squares
    (the Moore-Penrose solution for a rank-deficient J)."""
    if _ISOLATE is not None and (f := _ISOLATE(jac, tau)) is not None:  # compiled, the same Cholesky
        return f
    jjt = jac @ jac.T
    chol, f, info = _dposv(jjt, jac.dot(tau), lower=0)
    if info == 0:
        piv = chol.diagonal().tolist()  # Cholesky pivots: positive (6 floats: builtins beat ufuncs)
        if min(piv) > 1e-6 * max(piv):
            return f
    return np.linalg.lstsq(jac.T, tau, rcond=None)[0]


