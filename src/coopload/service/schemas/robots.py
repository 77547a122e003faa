"""Robot registration and catalog schema: one for the Python API, the CLI and HTTP (/v1/robots).

Units: m, kg, rad (N*m for revolute joints' torques, N for prismatic joints' forces).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator

from coopload.robots.description import MAX_DESCRIPTION_BYTES
from coopload.robots.library import NAME_PATTERN
from coopload.service.schemas.allocation import MAX_JOINTS, Finite, Limit, Pose, Strict

#: Most locked joints a registration may name (a hand with many fingers).
MAX_LOCKED = 64
JointName = Annotated[str, Field(min_length=1, max_length=256)]


class RobotRegistration(Strict):
    """A robot to register: its URDF or MJCF text and how to read it."""

    name: Annotated[str, Field(pattern=NAME_PATTERN)] = Field(
        description="Robot name, the value of an arm's 'robot': a letter, then letters, digits, '_', '-' or "
        "'.', at most 64; bundled names are taken.")
    format: Literal["urdf", "mjcf"] = Field(description="Description format.")
    description: Annotated[str, Field(min_length=1, max_length=MAX_DESCRIPTION_BYTES)] = Field(
        description=f"The URDF or MJCF XML text, at most {MAX_DESCRIPTION_BYTES} bytes. No DTD or entities, no "
        "<include>, no file paths on the server; meshes are ignored (only inertials are used). Every moving "
        "link needs an <inertial>, every free joint an effort limit (or give torque_limit).")
    end_effector: JointName = Field(description="Frame, link, body or site name whose frame is the flange "
                                    "(the arm's 'tool' offset starts there).")
    locked_joints: Annotated[dict[JointName, Finite], Field(max_length=MAX_LOCKED)] = Field(
        default_factory=dict, description="Joints held at a fixed value and removed from the model (e.g. "
        "gripper fingers): joint name -> position [rad or m].")
    torque_limit: Annotated[list[Limit], Field(min_length=1, max_length=MAX_JOINTS)] | None = Field(
        None, description="|tau| rating per free joint, model order [N*m or N]; replaces the description's "
        "effort limits. Default: the description's.")
    flange_offset: Pose | None = Field(None, description="Fixed offset from the end_effector frame to the "
                                       "flange; default none.")

    @field_validator("description")
    @classmethod
    def _bytes(cls, v: str) -> str:
        n = len(v.encode("utf-8", "surrogatepass"))
        if n > MAX_DESCRIPTION_BYTES:
            raise ValueError(f"{n} bytes; at most {MAX_DESCRIPTION_BYTES}")
        return v


class RobotJoint(Strict):
    """One free joint of a robot."""

    name: str = Field(description="Joint name in the model.")
    position_limit: list[float | None] = Field(description="[lower, upper] joint position [rad or m]; null "
                                               "where unbounded.")
    torque_limit: float = Field(description="Rated |torque| [N*m] (|force| [N] for a prismatic joint); the "
                                "default 'torque_limit' of a robot arm.")


class RobotEntry(Strict):
    """One robot of the catalog (usable as an arm's 'robot')."""

    name: str = Field(description="Robot name, the value of an arm's 'robot'.")
    source: Literal["bundled", "user"] = Field(description="'bundled' with coopload, or 'user' (registered).")
    format: Literal["urdf", "mjcf"] = Field(description="Description format.")
    n_joints: int = Field(description="Number of free joints n: the length of 'q', 'dq' and 'torque_limit'.")
    joints: list[RobotJoint] = Field(description="Free joints in model order (base to flange): 'q' order.")
    frames: list[str] = Field(description="Named frames of the model (bodies and sites).")
    end_effector: str = Field(description="The description's frame, link or site chosen as the flange.")
    end_effector_frame: str = Field(description="Frame at which the Jacobian is taken ('flange', before the "
                                    "arm's 'tool' offset); its Jacobian is world-aligned (LOCAL_WORLD_ALIGNED).")
    locked_joints: dict[str, float] = Field(description="Joints removed from the model and their values "
                                            "[rad or m].")
    model_file: str | None = Field(description="Description file of a bundled robot (shared with the MuJoCo "
                                   "scenes); null for a registered one.")
    package: str = Field(description="Where a bundled description comes from; empty for a registered one.")
    mass_kg: float = Field(description="Total mass of the model's links, locked parts included [kg].")


class RobotList(Strict):
    """Bundled and registered robots."""

    robots: list[RobotEntry] = Field(description="Bundled robots first, then registered ones by name.")
