"""MuJoCo models of any library robot (``coopload.robots.library``), from the description files Pinocchio reads.

``arm_spec(desc)`` gives one arm as an ``MjSpec`` that agrees with
``coopload.robots.library.pinocchio_model(desc)`` (held to 1e-9 by tests/test_sim_robots.py):

* URDF: ``package://`` mesh URIs resolved under ``desc.package_dirs`` (a mesh that
  does not resolve is dropped); visual elements discarded (their .dae meshes do not
  load; the collision STLs do and are drawn); every link kept as a body
  (``fusestatic`` off, so the end-effector link exists); inertia from the
  ``<inertial>`` elements only (``inertiafromgeom`` off), as Pinocchio reads them.
  User descriptions carry no meshes: every mesh element is dropped.
* MJCF: the file (bundled) or the text (user) as it is, inertia from inertials only.
* Locked joints removed: the joint's body is fixed to its parent at the locked value
  (a rotation about the joint's axis through its anchor, or a slide along it), the
  pose Pinocchio's ``buildReducedModel`` uses.
* Joint damping, armature, friction loss and springs zeroed: Pinocchio's models have
  none, and the controller's dynamics are Pinocchio's (the bundled iiwa14 MJCF has
  none to begin with).
* A site ``flange`` at the end effector (a site or body of that name), composed with
  ``desc.flange_offset``; actuators, keyframes, equalities, tendons and sensors
  dropped (the scene adds its own motors and welds).
* Every geom drawn only (no collision); a robot with no geometry at all (a registered
  one) gets a capsule from each body to each child body (no mass: inertia comes from
  the inertials). Bodies without an inertial get an explicit zero one.

Units: m, kg, rad.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from coopload.robots import library
from coopload.robots import placement
from coopload.robots.placement import APPROACH_AXIS, grasp_rotation  # noqa: F401 - the grasp-from-above rule, shared with coopload place

FLANGE_SITE = "flange"
_COMPILER = ('<mujoco><compiler fusestatic="false" discardvisual="true" inertiafromgeom="false" '
             'strippath="false" balanceinertia="false" autolimits="true"/></mujoco>')


class RobotModelError(ValueError):
    """A description the MuJoCo side cannot build (the message names the field)."""


def _urdf_text(desc: library.RobotDescription) -> str:
    """The URDF made ready for MuJoCo's parser (meshes resolved or dropped, compiler options)."""
    import defusedxml.ElementTree as DET
    from xml.etree import ElementTree as ET

    text = desc.text if desc.text is not None else open(desc.path, encoding="utf-8").read()
    root = DET.fromstring(text)
    user = desc.text is not None
    for link in root.iter("link"):
        for kind in ("visual", "collision"):
            for el in list(link.findall(kind)):
                mesh = el.find("geometry/mesh")
                if mesh is None:
                    continue
                path = None if user else library.resolve_package_uri(desc, mesh.get("filename", ""))
                if path is None:
                    link.remove(el)
                else:
                    mesh.set("filename", path)
    for el in list(root.findall("mujoco")):
        root.remove(el)
    root.insert(0, ET.fromstring(_COMPILER))
    buf = io.StringIO()
    ET.ElementTree(root).write(buf, encoding="unicode")
    return buf.getvalue()


def _load(desc: library.RobotDescription) -> mujoco.MjSpec:
    try:
        if desc.format == "urdf":
            spec = mujoco.MjSpec.from_string(_urdf_text(desc))
            # the parser dropped the <visual> elements; keep what remains (it is drawn, not collided)
            spec.compiler.discardvisual = False
        elif desc.format == "mjcf":
            spec = (mujoco.MjSpec.from_string(desc.text) if desc.text is not None
                    else mujoco.MjSpec.from_file(desc.path))
            spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
        else:
            raise RobotModelError(f"format: {desc.format!r}; expected urdf or mjcf")
    except ValueError as exc:
        if isinstance(exc, RobotModelError):
            raise
        raise RobotModelError(f"description: MuJoCo cannot read {desc.name!r}: {exc}") from None
    return spec


def _quat(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=float).ravel())
    return q


def _rot(quat) -> np.ndarray:
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(quat, dtype=float))
    return r.reshape(3, 3)


def _lock(spec: mujoco.MjSpec, locked: dict[str, float]) -> None:
    """Fix each locked joint's body to its parent at the locked value, then delete the joint."""
    if not locked:
        return
    m = spec.compile()  # compiled poses: body frames and joint anchors/axes, normalised
    for name, value in locked.items():
        j = spec.joint(name)
        if j is None:
            raise RobotModelError(f"locked_joints.{name}: no joint {name!r} in the MuJoCo model")
        jm = m.joint(name)
        if len(j.parent.joints) != 1:
            raise RobotModelError(f"locked_joints.{name}: its body has several joints")
        axis, anchor = np.array(m.jnt_axis[jm.id]), np.array(m.jnt_pos[jm.id])
        if jm.type[0] == mujoco.mjtJoint.mjJNT_HINGE:
            r = pin.AngleAxis(float(value), axis / np.linalg.norm(axis)).matrix()
            t = anchor - r @ anchor  # rotation about the axis through the anchor
        elif jm.type[0] == mujoco.mjtJoint.mjJNT_SLIDE:
            r, t = np.eye(3), float(value) * axis / np.linalg.norm(axis)
        else:
            raise RobotModelError(f"locked_joints.{name}: only hinge and slide joints can be locked")
        bid = int(m.jnt_bodyid[jm.id])
        r0, p0 = _rot(m.body_quat[bid]), np.array(m.body_pos[bid])
        body = j.parent
        body.pos = p0 + r0 @ t
        body.quat = _quat(r0 @ r)
        body.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
        spec.delete(j)


def _site_pose_on(spec: mujoco.MjSpec, name: str):
    """(body, pos, quat) of the end-effector frame ``name``: a site, else a body's origin."""
    site = spec.site(name)
    if site is not None:
        return site.parent, np.array(site.pos, float), np.array(site.quat, float), site
    body = spec.body(name)
    if body is not None and body is not spec.worldbody:
        return body, np.zeros(3), np.array([1.0, 0, 0, 0]), None
    raise RobotModelError(f"end_effector: no site or body {name!r} in the MuJoCo model")


def _visuals(spec: mujoco.MjSpec) -> None:
    """A capsule from each geom-less body to each of its child bodies (drawing only)."""
    for body in spec.worldbody.find_all(mujoco.mjtObj.mjOBJ_BODY):
        if body.geoms:
            continue
        kids = body.bodies
        for kid in kids:
            end = np.array(kid.pos, float)
            if np.linalg.norm(end) > 1e-4:
                body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.03, 0, 0], fromto=[0, 0, 0, *end],
                              rgba=[0.55, 0.6, 0.7, 1], contype=0, conaffinity=0, mass=0)
        if not kids:
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.035, 0, 0], rgba=[0.55, 0.6, 0.7, 1],
                          contype=0, conaffinity=0, mass=0)


@dataclass(frozen=True)
class ArmSpec:
    """One arm ready to attach: the spec, its root body, the body that carries the flange site,
    and the free joints in model order (the order of Pinocchio's reduced model)."""

    spec: mujoco.MjSpec
    root: str
    flange_body: str
    joints: tuple[str, ...]


def arm_spec(desc: library.RobotDescription) -> ArmSpec:
    """The arm of ``desc`` as an MjSpec (see the module docstring); raises RobotModelError."""
    spec = _load(desc)
    for kind in ("actuators", "keys", "equalities", "tendons", "sensors", "excludes", "pairs"):
        for el in list(getattr(spec, kind, [])):
            spec.delete(el)
    _lock(spec, desc.locked_joints)
    for j in spec.joints:
        j.damping = np.zeros_like(np.asarray(j.damping, float)) if np.ndim(j.damping) else 0.0
        j.armature = 0.0
        j.frictionloss = 0.0
        j.stiffness = np.zeros_like(np.asarray(j.stiffness, float)) if np.ndim(j.stiffness) else 0.0
    body, pos, quat, site = _site_pose_on(spec, desc.end_effector)
    if desc.flange_offset is not None:
        off = np.asarray(desc.flange_offset, float)
        r0 = _rot(quat)
        pos = pos + r0 @ off[:3]
        quat = _quat(r0 @ _rot(off[3:7] / np.linalg.norm(off[3:7])))
    if site is not None and site.name == FLANGE_SITE:
        site.pos, site.quat = pos, quat
    else:
        if spec.site(FLANGE_SITE) is not None:
            raise RobotModelError(f"end_effector: the model has a site named {FLANGE_SITE!r} elsewhere")
        body.add_site(name=FLANGE_SITE, pos=pos, quat=quat, size=[0.01, 0.01, 0.01], rgba=[0.1, 0.4, 0.9, 1])
    for g in spec.geoms:  # drawing only: the arms touch the world through the grasp welds
        g.contype = g.conaffinity = 0
    for b in spec.bodies:  # inertia from the inertials only, also where the composed scene's compiler
        if b is not spec.worldbody and not b.explicitinertial:  # would take it from the geoms
            b.explicitinertial = True
            b.mass, b.inertia, b.ipos = 0.0, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    if not spec.geoms:  # a registered robot: its description carries no geometry
        _visuals(spec)
    root = spec.worldbody.first_body()
    if root is None:
        raise RobotModelError(f"description: {desc.name!r} has no body")
    joints = tuple(j.name for j in root.find_all(mujoco.mjtObj.mjOBJ_JOINT))
    return ArmSpec(spec=spec, root=root.name, flange_body=body.name, joints=joints)


# the base rule's reach and the sampling limits live with placement (coopload.robots.placement), one
# implementation for the simulation and for ``coopload place``
reach = placement.reach
_limits = placement.sampling_limits


def ratings(desc: library.RobotDescription) -> np.ndarray:
    """|tau| ratings [N*m] of the free joints: ``desc.torque_limit`` or the description's effort limits."""
    m = library.pinocchio_model(desc)
    lim = np.array(m.effortLimit, dtype=float)
    if not np.all(np.isfinite(lim) & (lim > 0)):
        raise RobotModelError(f"torque_limit: {desc.name!r} has joints without an effort limit")
    return lim


# Nominal postures (IK seed and null-space target): flange pointing down in front of the base,
# elbow up. Robots not listed get one by the search in coopload.sim.scene (``nominal_posture``).
NOMINAL = {
    "iiwa14": (np.pi / 2, 0.6, 0.0, -1.4, 0.0, 0.9, -np.pi / 2),
    "panda": (0.0, -0.3, 0.0, -2.2, 0.0, 1.9, np.pi / 4),
    "ur3": (0.0, -1.9, 1.9, -1.57, -1.57, 0.0),
    "ur5": (0.0, -1.9, 1.9, -1.57, -1.57, 0.0),
    "ur10": (0.0, -1.9, 1.9, -1.57, -1.57, 0.0),
    # found by sim.scene's seeded search at the rod's mid pose, rounded: saves the search
    "xarm7": (1.64, -0.65, -1.56, 0.83, -0.8, 1.01, 0.59),
    "z1": (0.0, 2.04, -1.11, 0.64, 0.0, 0.0),
}

