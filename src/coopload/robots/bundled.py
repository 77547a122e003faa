"""The bundled robots: the project's iiwa14 MJCF and arms from the ``example-robot-data`` package
(found through its installed distribution, never downloaded), as a ``RobotSource``."""

from __future__ import annotations

import os
from functools import lru_cache
from importlib import metadata, resources

from coopload.robots.base import FLANGE, RobotDescription

ERD_DISTRIBUTION = "example-robot-data"

def erd_robots_dir() -> str:
    """example-robot-data's ``robots/`` folder, from the installed distribution."""
    dist = metadata.distribution(ERD_DISTRIBUTION)
    return str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots"))

def _erd_share() -> str:
    # package://example-robot-data/robots/... resolves under share/
    return str(metadata.distribution(ERD_DISTRIBUTION).locate_file("cmeel.prefix/share"))

def resolve_package_uri(desc: RobotDescription, uri: str) -> str | None:
    """The file a ``package://pkg/rest`` URI names under ``desc.package_dirs`` (None if absent)."""
    if not uri.startswith("package://"):
        return None
    rest = uri[len("package://"):]
    for d in desc.package_dirs:
        p = os.path.join(d, rest)
        if os.path.exists(p):
            return p
    return None

# name: (file under robots/, end effector, locked joints). Flanges are the tool flanges, not fingers.
_ERD = {
    "panda": ("panda_description/urdf/panda.urdf", "panda_link8",
              {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}),
    "ur3": ("ur_description/urdf/ur3_robot.urdf", "tool0", {}),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", "tool0", {}),
    "ur10": ("ur_description/urdf/ur10_robot.urdf", "tool0", {}),
    "xarm7": ("xarm_description/urdf/xarm7.urdf", "link_eef", {}),
    "z1": ("z1_description/urdf/z1.urdf", "gripperStator", {"jointGripper": 0.0}),
}

@lru_cache(maxsize=1)
def _bundled() -> dict[str, RobotDescription]:
    out = {"iiwa14": RobotDescription(
        name="iiwa14", format="mjcf", text=None, path=str(resources.files("coopload.robots") / "models" / "iiwa14.xml"),
        package_dirs=(), end_effector=FLANGE, locked_joints={}, torque_limit=None, source="bundled",
        package="coopload (coopload/robots/models/iiwa14.xml)")}
    try:
        root, share, version = erd_robots_dir(), _erd_share(), metadata.version(ERD_DISTRIBUTION)
    except metadata.PackageNotFoundError:  # pragma: no cover - the package is a dependency
        return out
    for name, (rel, ee, locked) in _ERD.items():
        path = os.path.join(root, rel)
        if os.path.exists(path):
            out[name] = RobotDescription(
                name=name, format="urdf", text=None, path=path, package_dirs=(share,), end_effector=ee,
                locked_joints=dict(locked), torque_limit=None, source="bundled",
                package=f"example-robot-data {version} ({rel})")
    return out

def bundled() -> dict[str, RobotDescription]:
    """The bundled robots by name: iiwa14 and the example-robot-data arms."""
    return dict(_bundled())


class BundledRobots:
    """The bundled robots as a ``RobotSource`` (read-only)."""

    def get(self, name: str) -> RobotDescription | None:
        return _bundled().get(name)

    def names(self) -> list[str]:
        return list(_bundled())


BUNDLED = BundledRobots()
