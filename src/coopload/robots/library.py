"""The robot library: bundled arms and registered (user) robots, as descriptions and Pinocchio models.

A ``RobotDescription`` names a URDF or MJCF description (a bundled file, or the XML text of a
registered robot), the end-effector frame that is the arm's flange, the joints locked at fixed
values (gripper fingers) and optional torque ratings. ``pinocchio_model`` turns it into the
reduced model the allocator uses: locked joints removed, a frame named ``"flange"`` at the end
effector. The same files feed the MuJoCo scenes in ``coopload/sim/`` (paths and ``package_dirs``).

Bundled robots: the project's iiwa14 MJCF and arms from the ``example-robot-data`` package
(found through its installed distribution, never downloaded).
"""

from __future__ import annotations

import hashlib
import os
import threading
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from importlib import metadata, resources

import numpy as np
import pinocchio as pin

from coopload import settings

#: Name of the frame added at the end effector (the flange) of every library model.
FLANGE = "flange"
FORMATS = ("urdf", "mjcf")
ERD_DISTRIBUTION = "example-robot-data"
#: Robot names: a letter, then letters, digits, '_', '-' or '.'; at most 64 characters.
NAME_PATTERN = r"^[A-Za-z][A-Za-z0-9_.\-]{0,63}$"


@dataclass(frozen=True, eq=False)
class RobotDescription:
    """One robot: where its description is and how to read it.

    name: the value of an arm's ``robot``.
    format: "urdf" or "mjcf".
    text: the XML text (user robots; sanitised by ``coopload.robots.description``); None for bundled files.
    path: the description file (bundled robots); None for user robots.
    package_dirs: folders where ``package://`` URIs resolve (bundled robots; meshes, for MuJoCo only).
    end_effector: frame, link, body or site name whose frame is the flange.
    locked_joints: joint name -> value [rad or m], removed from the model at that value.
    torque_limit: |tau| ratings [N*m or N] in model order of the free joints; None: the
      description's effort limits.
    source: "bundled" or "user".
    flange_offset: optional fixed offset from the end_effector frame to the flange: position [m]
      then quaternion (w, x, y, z), 7 numbers; None for none.
    package: where a bundled description comes from (for the catalog), "" for user robots.
    catalog: a registered robot's catalog entry, computed once at registration (lists and lookups
      never build a model); ``{"refused": {"field", "message"}}`` for a row stored before today's
      checks that they refuse. None for bundled robots.
    """

    name: str
    format: str
    text: str | None
    path: str | None
    package_dirs: tuple[str, ...]
    end_effector: str
    locked_joints: dict[str, float] = field(default_factory=dict)
    torque_limit: tuple[float, ...] | None = None
    source: str = "bundled"
    flange_offset: tuple[float, ...] | None = None
    package: str = ""
    catalog: dict | None = None

    @cached_property
    def key(self) -> tuple:
        """Hashable identity of the model this description builds (for caches)."""
        content = self.path if self.text is None else hashlib.sha256(self.text.encode()).hexdigest()
        return (self.name, self.format, content, self.end_effector, tuple(sorted(self.locked_joints.items())),
                self.torque_limit, self.flange_offset)


class UnknownRobot(KeyError):
    """No bundled or registered robot of that name."""

    def __init__(self, name: str, available: list[str]):
        super().__init__(name)
        self.name, self.available = name, available

    def __str__(self) -> str:
        return f"unknown robot {quote(self.name)}; available: {listing(self.available)}"


class RefusedRobot(UnknownRobot):
    """A robot stored before today's checks, which refuse it: kept in the store, never used."""

    def __init__(self, name: str, refusal: dict):
        super().__init__(name, [])
        self.refusal = refusal

    def __str__(self) -> str:
        return (f"robot {quote(self.name)} was registered before the current checks, which refuse it "
                f"({self.refusal.get('field')}: {self.refusal.get('message')}); remove it and register it again")


#: Most names a message lists (a store may hold thousands).
MAX_LISTED = 20


def listing(names: list[str]) -> str:
    """``a, b, c`` -- the first MAX_LISTED names, each cut short, then how many more."""
    shown = ", ".join(n if len(n) <= 64 else quote(n) for n in names[:MAX_LISTED])
    return shown + (f", ... ({len(names) - MAX_LISTED} more)" if len(names) > MAX_LISTED else "")


def quote(value, limit: int = 64) -> str:
    """repr(str(value)), cut to about ``limit`` characters: names in messages may be huge."""
    v = str(value)
    return repr(v) if len(v) <= limit else f"{v[:limit]!r}... ({len(v)} characters)"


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


def describe(name: str, store=None) -> RobotDescription:
    """The description of a bundled or registered robot.

    store: an ``coopload.robots.store.RobotStore`` (default: ``registry.default_store()``).
    Raises ``UnknownRobot`` (a KeyError whose message lists the available names).
    """
    b = _bundled()
    if name in b:
        return b[name]
    desc = (store if store is not None else _default_store()).get(name)
    if desc is None:
        raise UnknownRobot(name, names(store))
    if desc.catalog is not None and "refused" in desc.catalog:
        raise RefusedRobot(name, desc.catalog["refused"])
    return desc


def _default_store():
    global _default_store
    from coopload.robots.store import default_store  # registry imports this module: bound at first use

    _default_store = default_store
    return default_store()


def names(store=None) -> list[str]:
    """Every robot name: bundled first, then registered ones (sorted)."""
    from coopload.robots import store as registry

    store = store if store is not None else registry.default_store()
    return list(_bundled()) + [n for n in store.names() if n not in _bundled()]


def _load_full(desc: RobotDescription) -> pin.Model:
    if desc.text is not None:
        from coopload.robots.description import build_model

        return build_model(desc.text, desc.format)
    if desc.format == "urdf":
        return pin.buildModelFromUrdf(desc.path)
    return pin.buildModelFromMJCF(desc.path)


def _flange_placement(offset) -> pin.SE3:
    if offset is None:
        return pin.SE3.Identity()
    p, q = np.asarray(offset[:3], float), np.asarray(offset[3:7], float)
    q = q / np.linalg.norm(q)
    return pin.SE3(pin.Quaternion(q[0], q[1], q[2], q[3]).toRotationMatrix(), p)


def reduce_model(full: pin.Model, desc: RobotDescription) -> pin.Model:
    """``full`` with ``desc.locked_joints`` removed at their values and a "flange" frame added.

    Raises ValueError naming ``locked_joints.<j>`` or ``end_effector`` when a name is unknown.
    """
    q_ref = pin.neutral(full)
    lock_ids = []
    for j, value in desc.locked_joints.items():
        if not full.existJointName(j):
            raise ValueError(f"locked_joints.{j}: no joint {quote(j)} in the model")
        jid = full.getJointId(j)
        if full.joints[jid].nq != 1:
            raise ValueError(f"locked_joints.{j}: only 1-DOF joints can be locked")
        q_ref[full.joints[jid].idx_q] = float(value)
        lock_ids.append(jid)
    model = pin.buildReducedModel(full, lock_ids, q_ref) if lock_ids else pin.Model(full)
    ee = desc.end_effector
    if not model.existFrame(ee):
        raise ValueError(f"end_effector: no frame, link or site {quote(ee)} in the model")
    if ee != FLANGE or desc.flange_offset is not None:
        if model.existFrame(FLANGE):
            raise ValueError(f"end_effector: the model already has a frame named {FLANGE!r}; name it as "
                             "the end effector or rename it")
        fid = frame_id(model, ee)
        fr = model.frames[fid]
        model.addFrame(pin.Frame(FLANGE, fr.parentJoint, fid, fr.placement * _flange_placement(desc.flange_offset),
                                 pin.FrameType.OP_FRAME))
    return model


def frame_jacobian(model: pin.Model, data: pin.Data, q, frame: int) -> np.ndarray:
    """The frame's 6 x nv Jacobian (LOCAL_WORLD_ALIGNED, C order), forward kinematics included.
    Pinocchio's binding returns a 6 x 1 matrix as a flat 6-vector: shaped back here (a 1-joint arm)."""
    jac = np.ascontiguousarray(pin.computeFrameJacobian(model, data, q, frame, pin.LOCAL_WORLD_ALIGNED))
    return jac if jac.ndim == 2 else jac.reshape(6, model.nv)


#: When a name is both a link and a joint (URDF), the link's (body) frame is the end effector.
_FRAME_PREFERENCE = (pin.FrameType.OP_FRAME, pin.FrameType.BODY, pin.FrameType.FIXED_JOINT, pin.FrameType.JOINT)


def frame_id(model: pin.Model, name: str) -> int:
    """Id of the frame ``name``: a site/operational frame or a body first, then a joint frame."""
    for t in _FRAME_PREFERENCE:
        if model.existFrame(name, t):
            return model.getFrameId(name, t)
    raise ValueError(f"end_effector: no frame, link or site {quote(name)} in the model")


_lock = threading.Lock()
_models: dict[tuple, tuple[pin.Model, int]] = {}  # key -> (model, estimated bytes), oldest first
_MAX_MODELS = 64
MODEL_CACHE_ENV = settings.MODEL_CACHE_MB


def model_bytes(model: pin.Model) -> int:
    """An upper estimate of a model's memory [bytes]: frames (names, placements) and joints (their
    inertias, placements, limits) dominate."""
    return 16384 + 1024 * model.nframes + 2048 * model.njoints


def cache_budget(strict: bool = False) -> int:
    """The model cache's budget [bytes] (COOPLOAD_MODEL_CACHE_MB). A bad value: SettingError naming it
    when ``strict`` (the store checks it as it opens, so ``coopload serve`` refuses it before any
    worker starts), else the default."""
    try:
        mb = settings.get(MODEL_CACHE_ENV)
    except settings.SettingError:
        if strict:
            raise
        mb = settings.SETTINGS[MODEL_CACHE_ENV].default
    return int(mb * 2**20)


def cache_model(desc: RobotDescription, model: pin.Model) -> None:
    """Keep ``model`` as ``desc``'s reduced model; the least recently used go past _MAX_MODELS or the
    memory budget (the newest stays, whatever its size)."""
    size, budget = model_bytes(model), cache_budget()
    with _lock:
        _models.pop(desc.key, None)
        _models[desc.key] = (model, size)
        total = sum(b for _, b in _models.values())
        while len(_models) > 1 and (len(_models) > _MAX_MODELS or total > budget):
            total -= _models.pop(next(iter(_models)))[1]


def pinocchio_model(desc: RobotDescription) -> pin.Model:
    """The reduced Pinocchio model (locked joints removed, a "flange" frame at the end effector).

    Shared and cached per description: copy (``pin.Model(m)``) before changing it. Joint order is
    the model order of the free joints: the order of ``q``, ``dq`` and ``torque_limit``. When
    ``desc.torque_limit`` is given it replaces the model's ``effortLimit``.
    """
    with _lock:
        hit = _models.pop(desc.key, None)
        if hit is not None:
            _models[desc.key] = hit  # the most recently used last
            return hit[0]
    model = reduce_model(_load_full(desc), desc)
    if desc.torque_limit is not None:
        if len(desc.torque_limit) != model.nv:
            raise ValueError(f"torque_limit: {len(desc.torque_limit)} entries; the model has {model.nv} free "
                             "joints")
        model.effortLimit = np.array(desc.torque_limit, dtype=float)
    cache_model(desc, model)
    return model


def catalog_entry(desc: RobotDescription) -> dict:
    """Joints (model order, position limits [rad or m], torque ratings [N*m or N]), frames, end
    effector and total mass [kg] of one robot: a registered robot's as stored (no model is built),
    a bundled one's computed once per process."""
    if desc.catalog is not None:
        return dict(desc.catalog)
    if desc.source == "bundled" and _bundled().get(desc.name) is desc:
        return dict(_bundled_entry(desc.name))
    return entry_of(desc, pinocchio_model(desc))


@lru_cache(maxsize=None)
def _bundled_entry(name: str) -> dict:
    desc = _bundled()[name]
    return entry_of(desc, pinocchio_model(desc))


def entry_of(desc: RobotDescription, m: pin.Model) -> dict:
    """The catalog entry of ``desc`` from its reduced model ``m``."""
    joints = []
    for j in range(1, m.njoints):
        iq, iv = m.joints[j].idx_q, m.joints[j].idx_v
        lo, hi = float(m.lowerPositionLimit[iq]), float(m.upperPositionLimit[iq])
        joints.append({"name": m.names[j],
                       "position_limit": [lo if np.isfinite(lo) else None, hi if np.isfinite(hi) else None],
                       "torque_limit": float(m.effortLimit[iv])})
    frames = [f.name for f in m.frames if f.type in (pin.FrameType.OP_FRAME, pin.FrameType.BODY)]
    return {"name": desc.name, "source": desc.source, "format": desc.format, "n_joints": int(m.nv),
            "joints": joints, "frames": frames, "end_effector": desc.end_effector,
            "end_effector_frame": FLANGE, "locked_joints": dict(desc.locked_joints),
            "model_file": desc.path if desc.source == "bundled" else None, "package": desc.package,
            "mass_kg": float(sum(i.mass for i in m.inertias))}
