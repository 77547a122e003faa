"""Placement (``coopload place``, POST /v1/placements): a PlacementRequest -> the complete allocation
request, each arm with the q that puts its grasp frame on its grasp (coopload.robots.placement).

The answer is the fields the request gave, as validated (quaternions normalised), each arm's ``grasp``
and ``grasp_orientation`` replaced by ``q`` and a ``placement`` report; it is validated as an
AllocationRequest before it is returned.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from coopload.core.grasp import rotation_from_quaternion
from coopload.errors import RequestError
from coopload.robots.kinematics import ArmKinematics, pose_matrix
from coopload.robots.library import UnknownRobot, describe
from coopload.robots.placement import (BASE_REACH_FRACTIONS, NoOutwardSide, Placement, grasp_rotation, place, reach,
                                       suggested_base, yaw_quaternion)
from coopload.service.allocate import validated
from coopload.service.schemas.allocation import AllocationRequest
from coopload.service.schemas.placement import PlacementArm, PlacementRequest

_PLACEMENT_FIELDS = ("grasp", "grasp_orientation")


def placed(raw: dict) -> dict:
    """The placed allocation request (a JSON-ready dict) for ``raw``, the JSON body of a placement
    request (or a PlacementRequest's dict): the fields it gave, as validated (quaternions normalised). pydantic's ValidationError for a bad body; RequestError naming the arm for an unknown
    robot or an unreachable grasp (how far short the grasp frame falls [m])."""
    request = validated(raw, PlacementRequest, "POST /v1/placements")
    # the fields as given, in the schema's numbers (JSON types as the schema states them)
    skip = {"arms", "joint_limit_margin"} | ({"desired_wrench"} if raw.get("desired_wrench") is None else set())
    out = request.model_dump(mode="json", exclude_unset=True, exclude=skip)
    out["arms"] = []
    for i, arm in enumerate(request.arms):
        base = None if arm.base is None else (list(arm.base.position), list(arm.base.orientation))
        kin, found, suggested = (_placed_on(request, arm, i, base) if base is not None
                                 else _suggested(request, arm, i))
        entry = arm.model_dump(mode="json", exclude_unset=True, exclude=set(_PLACEMENT_FIELDS))
        if suggested is not None:
            entry["base"] = {"position": suggested[0], "orientation": suggested[1]}
        entry["q"] = found.q.tolist()
        entry["placement"] = {"grasp": list(arm.grasp),
                              "grasp_orientation": None if arm.grasp_orientation is None else list(arm.grasp_orientation),
                              "position_error": found.position_error, "orientation_error": found.orientation_error,
                              "joint_limit_margin": found.margin, "manipulability": found.manipulability,
                              "base_suggested": suggested is not None}
        out["arms"].append(entry)
    AllocationRequest.model_validate(out)  # the answer is a request coopload allocate takes
    return out


def _placed_on(request: PlacementRequest, arm: PlacementArm, i: int, base) -> tuple[ArmKinematics, Placement, None]:
    """Arm ``i`` placed on its given ``base`` ((position, quaternion)); RequestError when unreachable."""
    kin, target = arm_target(request, arm, i, base)
    found = place(kin, target, margin=request.joint_limit_margin)
    if not found.converged:
        raise RequestError(f"arms.{i}.grasp", unreachable(arm.name or f"arm{i + 1}", kin.robot, found))
    return kin, found, None


def _suggested(request: PlacementRequest, arm: PlacementArm, i: int) -> tuple[ArmKinematics, Placement, tuple]:
    """Arm ``i`` without a base: on the base rule's (coopload.robots.placement.suggested_base), the first of
    BASE_REACH_FRACTIONS at which its grasp is placed within the margin; (kin, placement, (position,
    quaternion) of the base). RequestError on ``arms.<i>.base`` when none is."""
    desc = _describe(arm, i)
    shoulder, reach_m = reach(desc)
    centre = np.asarray(request.object_position, dtype=float)
    grasp = centre + rotation_from_quaternion(request.object_orientation) @ np.asarray(arm.grasp, dtype=float)
    name = arm.name or f"arm{i + 1}"
    for fraction in BASE_REACH_FRACTIONS:
        try:
            position, yaw = suggested_base(grasp, centre, shoulder, reach_m, fraction)
        except NoOutwardSide as exc:
            raise RequestError(f"arms.{i}.base", f"{name}: {exc}, so no base can be suggested; give one") from None
        base = (position.tolist(), yaw_quaternion(yaw))
        kin, target = arm_target(request, arm, i, base)
        found = place(kin, target, margin=request.joint_limit_margin)
        if found.converged:
            return kin, found, base
    raise RequestError(f"arms.{i}.base", f"{name} ({desc.name}): no base by the base rule (at "
                       f"{', '.join(f'{f:g}' for f in BASE_REACH_FRACTIONS)} of its reach from the grasp) places "
                       "it within the joint-limit margin; give a base")


def _describe(arm: PlacementArm, i: int):
    try:
        return describe(arm.robot)
    except UnknownRobot as exc:
        raise RequestError(f"arms.{i}.robot", str(exc)) from None


def arm_target(request: PlacementRequest, arm: PlacementArm, i: int, base=None) -> tuple[ArmKinematics, pin.SE3]:
    """Arm ``i``'s model (on ``base``, (position, quaternion); None: the world origin; and its tool) and
    its grasp frame's target pose in the world."""
    desc = _describe(arm, i)
    tool = arm.tool
    kin = ArmKinematics(desc, None if base is None else pose_matrix(*base),
                        None if tool is None else pose_matrix(tool.position, tool.orientation),
                        0.0 if tool is None else tool.mass, None if tool is None else tool.com)
    r_obj = rotation_from_quaternion(request.object_orientation)
    position = np.asarray(request.object_position, dtype=float) + r_obj @ np.asarray(arm.grasp, dtype=float)
    if arm.grasp_orientation is not None:
        rotation = r_obj @ rotation_from_quaternion(arm.grasp_orientation)
    else:
        rotation = grasp_rotation(desc.name, position - kin.base.translation)
    return kin, pin.SE3(rotation, position)


def unreachable(name: str, robot: str, found: Placement) -> str:
    """Why arm ``name`` cannot be placed: how far short its grasp frame falls, or its orientation error."""
    if found.beyond_reach:
        return (f"{name} ({robot}) cannot reach its grasp: it lies {found.shortfall:.4g} m beyond the arm's "
                "reach (the sum of its link lengths), so the grasp frame falls at least that far short (move "
                "the base or the object closer)")
    if found.shortfall > 0:
        return (f"{name} ({robot}) cannot reach its grasp: the grasp frame falls {found.shortfall:.4g} m short "
                "of it at its closest (move the base or the object closer)")
    return (f"{name} ({robot}) reaches its grasp point but not its orientation within the joint limits "
            f"(closest: {found.position_error:.3g} m, {found.orientation_error:.3g} rad): give another "
            "grasp_orientation or move the base")
