"""What a robot is to coopload, apart from where it comes from: a ``RobotDescription`` (a URDF or MJCF
description and how to read it), the reduced Pinocchio model's frames (the "flange"), the model
cache, and the ``RobotSource`` protocol every source of robots (bundled, the store) implements.

The bottom of coopload/robots/: the sanitiser, the bundled list, the store and the library
import it; it imports none of them.
"""

from __future__ import annotations

import hashlib
import math
import threading
from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol, runtime_checkable

import numpy as np
import pinocchio as pin

from coopload import settings

#: Name of the frame added at the end effector (the flange) of every library model.
FLANGE = "flange"

FORMATS = ("urdf", "mjcf")

#: A URDF continuous joint is read as a revolute joint within +-CONTINUOUS_RANGE [rad].
CONTINUOUS_RANGE = 2 * math.pi
#: Robot names: a letter, then letters, digits, '_', '-' or '.'; at most 64 characters.
NAME_PATTERN = r"^[A-Za-z][A-Za-z0-9_.\-]{0,63}$"

@dataclass(frozen=True, eq=False)
class RobotDescription:
    """One robot: where its description is and how to read it.

    name: the value of an arm's ``robot``.
    format: "urdf" or "mjcf".
    text: the XML text (user robots; sanitised by ``allocator.description``); None for bundled files.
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

@runtime_checkable
class RobotSource(Protocol):
    """A source of robots by name: the bundled arms (``bundled.BUNDLED``), the store
    (``store.RobotStore``), or any other. ``library.describe`` asks the sources in turn."""

    def get(self, name: str) -> RobotDescription | None:
        """The robot ``name``'s description, None when this source has none of that name."""

    def names(self) -> list[str]:
        """Every name this source has."""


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

#: called with True (a hit) or False (a model built) at each model-cache lookup: the service's metrics
#: set it (coopload/http/metrics.py), so this layer counts nothing itself
cache_lookup_hook = None


def cache_lookup(hit: bool) -> None:
    hook = cache_lookup_hook
    if hook is not None:
        hook(hit)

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
