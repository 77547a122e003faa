"""Streaming session frames (WebSocket /v1/sessions, ``coopload.Session``): the open and the tick.

Opens are validated in pydantic's strict mode by the session (coopload/streaming/session.py): a
number is a JSON int or float (never a bool or a string), a list a list. Ticks are decoded by
coopload/streaming/ticks.py (msgspec), whose structs state ``SessionTick``'s fields and bounds; the
model documents the tick and names every bad field of a refused one.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, create_model

from coopload.bounds import MAX_SEQ, MAX_TICK_TIME
from coopload.core.solvers import DEFAULT_SOLVER
from coopload.service.schemas.limits import MAX_LIMITS, LimitSpec
from coopload.service.schemas.allocation import (
    ObjectModel,
    DEFAULT_GRASP_DISTANCE,
    MAX_ARMS,
    MAX_JOINTS,
    MAX_TIME_LIMIT_MS,
    MIN_TIME_LIMIT_MS,
    GraspDistance,
    Joints,
    Limit,
    LimitVector,
    Position,
    Quat,
    RobotArm,
    SolverName,
    Strict,
    Unit,
    Wrench,
)


#: Largest observer gain K_I [1/s]: far above any practical filter bandwidth.
MAX_GAIN = 1e6

#: Default detection threshold [N*m] per joint: tune it to the arm's torque-sensing noise.
DEFAULT_THRESHOLD = 1.0

class ObserverSettings(Strict):
    """The momentum observer and the collision detection of every arm."""

    gain: Annotated[float, Field(gt=0, le=MAX_GAIN, allow_inf_nan=False)] = Field(
        50.0, description="K_I [1/s]: the observer's bandwidth (time constant 1/K_I). Stable while "
        "K_I * dt < 2 for the ticks' dt.")
    threshold: Limit | Annotated[list[Limit], Field(min_length=1, max_length=MAX_JOINTS)] = Field(
        DEFAULT_THRESHOLD, description="Detection threshold on |tau_coll,j| [N*m]: one number for every joint, "
        "or one per joint (the same list for every arm, so its length is the arms' joint count).")
    release: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = Field(
        0.5, description="A detection ends when every |tau_coll,j| is below release * threshold_j "
        "(hysteresis; dimensionless, in (0, 1]).")

#: The fields a session arm shares with a robot-model arm of POST /v1/allocate (its state comes
#: with each tick instead): taken from ``RobotArm`` itself, so both accept the same robots and poses.
ARM_FIELDS = ("name", "robot", "base", "tool", "torque_limit", "share", "internal_limit")

SessionArm = create_model(
    "SessionArm", __base__=Strict, __doc__="One arm of a session: a robot model (bundled or registered) on "
    "a base pose, as a robot-model arm of POST /v1/allocate without its state (that comes with each tick).",
    **{k: (RobotArm.model_fields[k].annotation, RobotArm.model_fields[k]) for k in ARM_FIELDS})

class SessionOpen(Strict):
    """Open a session: the structure that stays fixed while ticks stream."""

    type: Literal["open"] = Field("open", description="Frame type (WebSocket): 'open'.")
    encoding: Literal["json", "msgpack"] = Field("json", description="WebSocket frames after this one: 'json' "
                                                 "(text frames) or 'msgpack' (binary frames).")
    method: Literal["qp", "analytic"] = Field("qp", description="As in POST /v1/allocate.")
    solver: SolverName = Field(DEFAULT_SOLVER, description="QP backend (GET /v1/solvers).")
    alpha_mode: Literal["scalar", "per_axis"] = Field("scalar", description="As in POST /v1/allocate.")
    alpha: Unit | None = Field(None, description="A fixed compensation factor in [0, 1] (null: 1 for "
                               "'analytic', optimised for 'qp').")
    internal_limit: LimitVector | None = Field(None, description="Bound on each arm's internal wrench, object "
                                               "axes (as in POST /v1/allocate).")
    time_limit_ms: Annotated[float, Field(ge=MIN_TIME_LIMIT_MS, le=MAX_TIME_LIMIT_MS,
                                          allow_inf_nan=False)] | None = Field(
        None, description="Time limit for each tick's allocation [ms] (QP only), as in POST /v1/allocate.")
    observer: ObserverSettings = Field(default_factory=ObserverSettings, description="Observer and detection.")
    max_grasp_distance: GraspDistance = Field(
        DEFAULT_GRASP_DISTANCE, description="As in POST /v1/allocate: a grasp point (forward kinematics) "
        "farther than this from the tick's object_position [m] gets a warning naming the arm.")
    arms: Annotated[list[SessionArm], Field(min_length=1, max_length=MAX_ARMS)] = Field(
        description=f"The arms holding the object (1 to {MAX_ARMS}), robot models.")
    limits: Annotated[list[LimitSpec], Field(max_length=MAX_LIMITS)] = Field(
        default_factory=list, description="Further limits, each naming its arm (e.g. kind 'wrench_box'), "
        "as in POST /v1/allocate.")
    object: ObjectModel | None = Field(None, description="The held object, as in POST /v1/allocate: a tick "
                                       "without desired_wrench holds its weight (m g up, at the COM).")
    record: bool = Field(False, description="Record the session (WebSocket /v1/sessions): an MCAP file with ROS 2 "
                         "message schemas under the service's data dir (recordings/); the 'opened' frame says "
                         "where (docs/ros2.md). In process: coopload.streaming.record.record_session.")

class ArmSample(Strict):
    """One arm's measurements at one tick."""

    q: Joints = Field(description="Joint positions [rad].")
    dq: Joints = Field(description="Joint velocities [rad/s].")
    tau: Joints = Field(description="Measured joint torque [N*m] (M ddq + C dq + g = tau + tau_ext).")
    wrist_wrench: Wrench | None = Field(None, description="Wrench the arm applies to the object at its grasp "
                                        "point, world axes, as a wrist F/T sensor reads it [N, N*m]; default: "
                                        "the wrench commanded on the previous tick.")

class SessionTick(Strict):
    """One control tick."""

    type: Literal["tick"] = Field("tick", description="Frame type (WebSocket): 'tick'.")
    seq: Annotated[int, Field(ge=0, le=MAX_SEQ)] = Field(description="Tick number, echoed in the answer.")
    t: Annotated[float, Field(ge=-MAX_TICK_TIME, le=MAX_TICK_TIME, allow_inf_nan=False)] = Field(
        description="Sample time [s]; increasing from tick to tick (the observer's dt).")
    desired_wrench: Wrench = Field(default_factory=Wrench, description="F_o^d at the object COM, world axes.")
    object_position: Position = Field(description="Object COM in the world [m].")
    object_orientation: Quat = Field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0],
                                     description="Object orientation, quaternion (w, x, y, z).")
    arms: Annotated[list[ArmSample], Field(min_length=1, max_length=MAX_ARMS)] = Field(
        description="Per arm, in the session's order.")
