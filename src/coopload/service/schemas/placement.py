"""POST /v1/placements and ``coopload place``: an allocation request whose robot-model arms give a grasp
instead of q. Units SI (m, rad); grasps in object axes, from the object's COM."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, model_validator

from coopload.service.schemas.allocation import (MAX_ARMS, AllocationRequest, Pose, Position, Quat, RobotArm,
                                                 _Arm)
from coopload.robots.placement import DEFAULT_MARGIN

#: Largest joint-limit margin one may ask for [rad or m].
MAX_MARGIN = 1.0


class PlacementArm(_Arm):
    """A robot-model arm to be placed: robot, base and the grasp on the object; q is what placement finds."""

    robot: str = RobotArm.model_fields["robot"]
    base: Pose | None = RobotArm.model_fields["base"]
    tool: RobotArm.model_fields["tool"].annotation = RobotArm.model_fields["tool"]
    dq: RobotArm.model_fields["dq"].annotation = RobotArm.model_fields["dq"]
    torque_limit: RobotArm.model_fields["torque_limit"].annotation = RobotArm.model_fields["torque_limit"]
    grasp: Position = Field(description="The grasp point from the object's COM [m], object axes: where the "
                            "grasp frame (the flange, or the tool frame with a tool) is put.")
    grasp_orientation: Quat | None = Field(
        None, description="The grasp frame's orientation in object axes, quaternion (w, x, y, z). Default: "
        "from above, world axes: the flange's approach axis down, its other axis along the horizontal from "
        "the base to the grasp (coopload.robots.placement.grasp_rotation, as the simulation grasps).")

    @model_validator(mode="before")
    @classmethod
    def _no_q(cls, data):
        if isinstance(data, dict):
            for f in ("q", "jacobian", "bias"):
                if f in data:
                    raise ValueError(f"'{f}': placement finds the joint angles from robot, base and grasp; "
                                     "leave it out")
            if "robot" not in data:
                raise ValueError("'robot' is required: placement needs a robot model (GET /v1/robots)")
        return data


class PlacementRequest(AllocationRequest):
    """An allocation request to place: every arm a PlacementArm, object_position given."""

    arms: Annotated[list[PlacementArm], Field(min_length=1, max_length=MAX_ARMS)] = Field(
        description=f"The arms (1 to {MAX_ARMS}): robot, base, grasp (object axes) and optionally "
        "grasp_orientation, no q.")
    object_position: Position = Field(description="Object COM in the world [m].")
    joint_limit_margin: Annotated[float, Field(ge=0, le=MAX_MARGIN, allow_inf_nan=False)] = Field(
        DEFAULT_MARGIN, description=f"Least distance of every joint from its position limits [rad, or m for a "
        f"prismatic joint], 0 to {MAX_MARGIN:g}; a joint whose range is under 4 margins keeps a quarter of "
        f"it. Default {DEFAULT_MARGIN:g}.")
