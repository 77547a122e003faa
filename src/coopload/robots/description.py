"""Untrusted robot descriptions (URDF or MJCF text): checked, stripped of geometry, built.

The dynamics need only the kinematic tree and the inertials, so every element that would make a
parser read a file is refused or removed before Pinocchio sees the text:

- DTDs, entities and external entities are refused (defusedxml; an XML bomb is refused at its
  DTD, before anything expands), as are texts that are not Unicode (lone surrogates), over
  ``MAX_DESCRIPTION_BYTES``, with more than ``MAX_ELEMENTS`` elements, nested deeper than
  ``MAX_DEPTH``, with more than ``MAX_BODIES`` links/bodies, ``MAX_SITES`` sites, ``MAX_GEOMS``
  geoms (URDF visuals and collisions) or ``MAX_TOTAL_JOINTS`` moving joints (counted before
  Pinocchio builds anything; the message names the cap), or with an attribute over
  ``MAX_ATTRIBUTE_CHARS`` once geometry is stripped.
- Every numeric attribute the parsers read (``_NUMBERS``) is parsed here, strictly: its count of
  plain decimal numbers, finite, within bounds; then lower <= upper, efforts and velocities >= 0,
  each inertial a mass > 0 with a positive-definite inertia (or all zeros: a massless link), each
  free joint's rating within the schema's [MIN_LIMIT, MAX_LIMIT]. The error names the element
  (and its nearest named ancestor) and the attribute.
- MJCF ``<include>`` (in any namespace) and XInclude are refused; so is any file reference that
  points at the server's disk (an absolute path, ``..``, ``file:`` or any URI scheme other than
  ``package://``) in any attribute that names a file or a directory (``filename``, ``file``,
  ``meshdir``, ...).
- Other geometry is ignored: URDF ``<visual>``/``<collision>``, MJCF ``<asset>``, ``<geom>`` and the
  compiler's directories are removed, so nothing is ever read from disk.
- A URDF continuous joint is read as a revolute one within +-2 pi (q stays one angle [rad]).
- A moving link or body without an inertial, a joint without an effort limit
  (unless ``torque_limit`` is given), a multi-DOF (ball, free, planar) joint, a joint offset over
  ``MAX_OFFSET``, a free joint that does not move the flange, an unknown ``end_effector`` or
  locked joint, a model Pinocchio cannot build, and more free joints than ``schema.MAX_JOINTS``
  are refused.

Errors are ``DescriptionError(field, message)``: the request field (``description``,
``format``, ``end_effector``, ``locked_joints.<joint>``, ``torque_limit``) and a message naming
the XML element where useful.
"""

from __future__ import annotations

import math
import os
import re
import xml.etree.ElementTree as ET

import defusedxml.ElementTree as DET
import numpy as np
import pinocchio as pin
from defusedxml import DefusedXmlException

from coopload.bounds import MAX_ABS, MAX_JOINTS, MAX_LIMIT, MIN_LIMIT
from coopload.robots.base import CONTINUOUS_RANGE, FLANGE, FORMATS, RobotDescription, frame_jacobian, quote, reduce_model

#: Largest description accepted [bytes of UTF-8]: the largest bundled URDF is ~50 kB.
MAX_DESCRIPTION_BYTES = 512 * 1024
#: Most XML elements: bounds the work of checking and building (the bundled panda URDF has ~200).
MAX_ELEMENTS = 5000
#: Most MJCF <site> elements: each becomes a frame of the model, kept in memory by every worker.
MAX_SITES = 256
#: Most MJCF <geom> / URDF <visual> and <collision> elements (stripped, but parsed first).
MAX_GEOMS = 1024
#: Most moving joints before locking (the reduced model must have at most schema.MAX_JOINTS).
MAX_TOTAL_JOINTS = 64
#: Most URDF links or MJCF bodies.
MAX_BODIES = 512
#: Deepest element nesting (an MJCF chain of MAX_TOTAL_JOINTS bodies fits): deeper trees are refused
#: before anything recursive (serialising, Pinocchio's parsers) walks them.
MAX_DEPTH = 128
#: Longest attribute value kept (names, numbers): longer ones are refused after geometry is stripped
#: (inline mesh data goes with its asset).
MAX_ATTRIBUTE_CHARS = 4096
XINCLUDE_NS = "{http://www.w3.org/2001/XInclude}"

_ROOT = {"urdf": "robot", "mjcf": "mujoco"}
#: Attributes that name a file or a folder (URDF filename; MJCF file, fileright, ..., meshdir, ...).
_DIR_ATTRS = frozenset({"meshdir", "texturedir", "assetdir"})


def _is_file_attr(attr: str) -> bool:
    a = attr.lower()
    return a.startswith("file") or a in _DIR_ATTRS


class DescriptionError(ValueError):
    """A refused description; ``field`` is the request field it concerns."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


def _where(el: ET.Element) -> str:
    name = el.get("name")
    return f"<{quote(el.tag)[1:-1]}{f' name={quote(name)}' if name else ''}>"


def _hostile_path(value: str) -> bool:
    v = value.strip()
    if v.startswith("package://"):
        rest = v[len("package://"):]
        return ".." in rest.split("/")
    if re.match(r"^[A-Za-z][A-Za-z0-9+.\-]*:", v):  # file:, http:, C:, ...
        return True
    return os.path.isabs(v) or v.startswith("~") or ".." in re.split(r"[/\\]", v)


def parse(text: str, fmt: str) -> ET.Element:
    """The XML tree of ``text`` (DTDs and entities refused, size and element count capped)."""
    if fmt not in FORMATS:
        raise DescriptionError("format", f"{quote(fmt)} is not one of {', '.join(FORMATS)}")
    if not isinstance(text, str) or not text.strip():
        raise DescriptionError("description", "empty; give the URDF or MJCF text")
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_DESCRIPTION_BYTES:
        raise DescriptionError("description", f"{size} bytes; at most {MAX_DESCRIPTION_BYTES} "
                               "(MAX_DESCRIPTION_BYTES)")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise DescriptionError("description", f"not Unicode text: a lone surrogate at character {exc.start}") from None
    try:
        root = DET.fromstring(text, forbid_dtd=True, forbid_entities=True, forbid_external=True)
    except DefusedXmlException as exc:
        raise DescriptionError("description", f"DTDs and entities are not allowed ({type(exc).__name__})") from None
    except ET.ParseError as exc:
        raise DescriptionError("description", f"not well-formed XML: {exc}") from None
    count = sum(1 for _ in root.iter())
    if count > MAX_ELEMENTS:
        raise DescriptionError("description", f"{count} XML elements; at most {MAX_ELEMENTS} (MAX_ELEMENTS)")
    _check_depth(root)
    want = _ROOT[fmt]
    if root.tag != want:
        other = [f for f, t in _ROOT.items() if t == root.tag]
        hint = f" (is it {other[0].upper()}?)" if other else ""
        raise DescriptionError("format", f"the root element is <{quote(root.tag)[1:-1]}>; format {fmt!r} expects "
                               f"<{want}>{hint}")
    return root


def _check_depth(root: ET.Element) -> None:
    # iterative: the tree may be deeper than Python's recursion limit
    stack = [(root, 1)]
    while stack:
        el, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise DescriptionError("description", f"{_where(el)} is nested {depth} elements deep; at most "
                                   f"{MAX_DEPTH}")
        stack.extend((child, depth + 1) for child in el)


_SITE_TAGS = {"urdf": (), "mjcf": ("site",)}
_GEOM_TAGS = {"urdf": ("visual", "collision"), "mjcf": ("geom",)}


def _check_counts(root: ET.Element, fmt: str) -> None:
    """Links/bodies and moving joints, counted in the XML before any model is built."""
    if fmt == "urdf":
        bodies, what = sum(1 for _ in root.iter("link")), "links"
        moving = sum(1 for j in root.iter("joint") if j.get("type", "fixed") != "fixed")
    else:
        bodies, what = sum(1 for _ in root.iter("body")), "bodies"
        moving = sum(1 for _ in root.iter("joint")) + sum(1 for _ in root.iter("freejoint"))
    if bodies > MAX_BODIES:
        raise DescriptionError("description", f"{bodies} {what}; at most {MAX_BODIES} (MAX_BODIES)")
    for tags, cap, label in (_SITE_TAGS[fmt], MAX_SITES, "MAX_SITES"), (_GEOM_TAGS[fmt], MAX_GEOMS, "MAX_GEOMS"):
        count = sum(1 for el in root.iter() if el.tag in tags)
        if count > cap:
            raise DescriptionError("description", f"{count} {'/'.join(f'<{t}>' for t in tags)} elements; at most "
                                   f"{cap} ({label})")
    if moving > MAX_TOTAL_JOINTS:
        raise DescriptionError("description", f"{moving} joints; at most {MAX_TOTAL_JOINTS} before locking")


def _check_attributes(root: ET.Element) -> None:
    for el in root.iter():
        for attr, value in el.attrib.items():
            if len(value) > MAX_ATTRIBUTE_CHARS:
                raise DescriptionError("description", f"{_where(el)} {quote(attr)[1:-1]} is {len(value)} "
                                       f"characters; at most {MAX_ATTRIBUTE_CHARS}")


def _refuse_files(root: ET.Element) -> None:
    for el in root.iter():
        tag = el.tag if isinstance(el.tag, str) else ""
        if tag.startswith(XINCLUDE_NS):
            raise DescriptionError("description", f"XInclude {_where(el)} is not allowed: give the whole model "
                                   "in one text")
        if tag == "include" or tag.endswith("}include"):
            raise DescriptionError("description", f"MJCF <include file={quote(el.get('file'))}> is not allowed: "
                                   "give the whole model in one text")
        for attr, value in el.attrib.items():
            if _is_file_attr(attr) and _hostile_path(value):
                raise DescriptionError("description", f"{_where(el)} {quote(attr)[1:-1]}={quote(value)} refers to "
                                       "a file on the server; only the inertials are used (relative or package:// mesh "
                                       "references are ignored)")


def _strip(root: ET.Element, fmt: str) -> None:
    # MJCF: geometry, and what may refer to it (the dynamics need bodies, joints and inertials only)
    drop = {"visual", "collision", "material", "gazebo", "transmission"} if fmt == "urdf" else {
        "asset", "geom", "skin", "contact", "tendon", "sensor", "actuator", "equality", "keyframe", "visual",
        "extension", "custom", "deformable", "flexcomp", "composite", "attach"}
    for parent in list(root.iter()):
        for child in list(parent):
            if child.tag in drop:
                parent.remove(child)
    if fmt == "mjcf":
        for el in root.iter():
            for attr in [a for a in el.attrib if _is_file_attr(a) or a == "material"]:
                del el.attrib[attr]
        for el in root.iter("compiler"):
            el.set("inertiafromgeom", "false")  # the geoms are gone: inertials only


_ORIENT = {"quat": 4, "axisangle": 4, "euler": 3, "xyaxes": 6, "zaxis": 3}
#: Every numeric attribute the parsers read, per element: how many numbers it holds. Each is parsed
#: here, strictly: Pinocchio's MJCF parser leaves a field it cannot read uninitialised.
_NUMBERS = {
    "urdf": {"origin": {"xyz": 3, "rpy": 3}, "axis": {"xyz": 3},
             "limit": {"lower": 1, "upper": 1, "effort": 1, "velocity": 1}, "mass": {"value": 1},
             "inertia": dict.fromkeys(("ixx", "ixy", "ixz", "iyy", "iyz", "izz"), 1),
             "dynamics": {"damping": 1, "friction": 1}, "calibration": {"rising": 1, "falling": 1},
             "safety_controller": dict.fromkeys(("soft_lower_limit", "soft_upper_limit", "k_position",
                                                 "k_velocity"), 1),
             "mimic": {"multiplier": 1, "offset": 1}},
    "mjcf": {"body": {"pos": 3, **_ORIENT}, "frame": {"pos": 3, **_ORIENT},
             "inertial": {"pos": 3, **_ORIENT, "mass": 1, "diaginertia": 3, "fullinertia": 6},
             "joint": {"pos": 3, "axis": 3, "range": 2, "actuatorfrcrange": 2, "ref": 1, "springref": 1,
                       "damping": 1, "armature": 1, "frictionloss": 1, "stiffness": 1, "margin": 1},
             "site": {"pos": 3, **_ORIENT, "size": (1, 2, 3), "fromto": 6},
             "compiler": {"boundmass": 1, "boundinertia": 1, "settotalmass": 1},
             "option": {"timestep": 1, "gravity": 3}},
}
#: Attributes that are positions [m]: bounded as joint offsets are.
_POSITIONS = frozenset({"xyz", "pos", "fromto"})
#: Attributes that are force or torque ratings: bounded as the schema's limits are.
_RATINGS = frozenset({"effort", "actuatorfrcrange"})
#: A decimal number as XML writers print it (no inf/nan, no '_' or hex as Python's float() reads).
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


def _attr(el: ET.Element, attr: str, parents: dict | None = None) -> str:
    """``<joint name='j1'> <limit> effort``: the element and its nearest named ancestor."""
    where, up = _where(el), el
    while parents and up.get("name") is None and up in parents:
        up = parents[up]
        if up.get("name") is not None:
            where = f"{_where(up)} {where}"
    return f"{where} {quote(attr)[1:-1]}"


def numbers(el: ET.Element, attr: str, arity, parents: dict | None = None) -> list[float] | None:
    """The numbers of ``el``'s attribute (None if absent): each a finite decimal within +-MAX_ABS
    (+-MAX_OFFSET for positions), as many as ``arity`` says, or DescriptionError naming both."""
    value = el.get(attr)
    if value is None:
        return None
    tokens = value.split()
    counts = arity if isinstance(arity, tuple) else (arity,)
    bound, unit = (MAX_OFFSET, " m") if attr in _POSITIONS else (MAX_LIMIT, "") if attr in _RATINGS else (MAX_ABS, "")
    if len(tokens) not in counts or not all(_NUMBER.fullmatch(t) for t in tokens):
        raise DescriptionError("description", f"{_attr(el, attr, parents)}={quote(value, 40)}: must be "
                               f"{' or '.join(map(str, counts))} finite decimal number{'s' if counts[-1] > 1 else ''}")
    out = [float(t) for t in tokens]
    if not all(math.isfinite(x) and abs(x) <= bound for x in out):
        raise DescriptionError("description", f"{_attr(el, attr, parents)}={quote(value, 40)}: every number must be "
                               f"finite and within +-{bound:g}{unit}")
    return out


def _check_numbers(root: ET.Element, fmt: str) -> None:
    """Every numeric attribute strictly parsed; then the ones whose meaning has a range."""
    table = _NUMBERS[fmt]
    parents = {child: el for el in root.iter() for child in el}
    for el in root.iter():
        spec = table.get(el.tag)
        if spec:
            values = {a: numbers(el, a, n, parents) for a, n in spec.items()}
            _check_ranges(el, values, parents)
    _check_masses(root, fmt, parents)


def _check_ranges(el: ET.Element, v: dict, parents: dict) -> None:
    pairs = [("range", v.get("range")), ("actuatorfrcrange", v.get("actuatorfrcrange"))]
    if el.tag == "limit" and v["lower"] is not None and v["upper"] is not None:
        pairs.append(("lower", [v["lower"][0], v["upper"][0]]))
    for attr, pair in pairs:
        if pair is not None and pair[0] > pair[1]:
            what = "lower > upper" if attr == "lower" else "its first number > its second"
            raise DescriptionError("description", f"{_attr(el, attr, parents)}: {what} ({pair[0]:g} > {pair[1]:g})")
    for attr in ("effort", "velocity", "damping", "armature", "frictionloss", "stiffness"):
        x = v.get(attr)
        if x is not None and x[0] < 0:
            raise DescriptionError("description", f"{_attr(el, attr, parents)}={x[0]:g}: must be >= 0")


def _check_masses(root: ET.Element, fmt: str, parents: dict) -> None:
    """Every inertial: a mass > 0 kg and a positive-definite inertia [kg*m^2], or all zeros (a massless
    placeholder link, as URDF tool frames are)."""
    for inertial in root.iter("inertial"):
        if fmt == "urdf":
            m_el, i_el = inertial.find("mass"), inertial.find("inertia")
            if m_el is None or m_el.get("value") is None or i_el is None:
                raise DescriptionError("description", f"{_attr(inertial, 'inertial', parents)}: needs <mass value> "
                                       "and <inertia>")
            mass, where = float(m_el.get("value")), _attr(m_el, "value", parents)
            g = {k: float(i_el.get(k, "0")) for k in _NUMBERS["urdf"]["inertia"]}
            inertia = np.array([[g["ixx"], g["ixy"], g["ixz"]], [g["ixy"], g["iyy"], g["iyz"]],
                                [g["ixz"], g["iyz"], g["izz"]]])
        else:
            if inertial.get("mass") is None:
                raise DescriptionError("description", f"{_attr(inertial, 'mass', parents)}: missing")
            mass, where = float(inertial.get("mass")), _attr(inertial, "mass", parents)
            inertia = _mjcf_inertia(inertial, parents)
        if mass == 0 and not inertia.any():
            continue
        if not mass > 0:
            raise DescriptionError("description", f"{where}={mass:g}: a mass must be > 0 kg (or the whole inertial "
                                   "zero, for a massless link)")
        if np.linalg.eigvalsh(inertia).min() <= 0:
            where = _attr(i_el, "ixx..izz", parents) if fmt == "urdf" else _attr(inertial, "diaginertia", parents)
            raise DescriptionError("description", f"{where}: the inertia must be positive-definite [kg*m^2]")


def _mjcf_inertia(inertial: ET.Element, parents: dict) -> np.ndarray:
    if inertial.get("fullinertia") is not None:
        xx, yy, zz, xy, xz, yz = (float(t) for t in inertial.get("fullinertia").split())
        return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    if inertial.get("diaginertia") is None:
        raise DescriptionError("description", f"{_attr(inertial, 'diaginertia', parents)}: missing (or fullinertia)")
    return np.diag([float(t) for t in inertial.get("diaginertia").split()])


def _check_inertials(root: ET.Element, fmt: str) -> None:
    if fmt == "urdf":
        links = {l.get("name"): l for l in root.iter("link")}
        for j in root.iter("joint"):
            if j.get("type", "fixed") == "fixed":
                continue
            child = j.find("child")
            link = links.get(child.get("link") if child is not None else None)
            if link is not None and link.find("inertial") is None:
                raise DescriptionError("description", f"{_where(link)} (moved by <joint name={quote(j.get('name'))}>) "
                                       "has no <inertial>")
    else:
        for body in root.iter("body"):
            moving = body.find("joint") is not None or body.find("freejoint") is not None
            if moving and body.find("inertial") is None:
                raise DescriptionError("description", f"{_where(body)} has a joint and no <inertial> (geoms are "
                                       "ignored, so the mass must be explicit)")


def _check_urdf_limits(root: ET.Element, has_torque_limit: bool, locked) -> None:
    # urdfdom refuses a <limit> without effort or velocity with a bare "not a valid URDF": say which
    # joint, and fill in what the dynamics do not read (velocity; effort where torque_limit or a lock
    # replaces it).
    for j in root.iter("joint"):
        kind = j.get("type", "")
        if kind not in ("revolute", "prismatic", "continuous"):
            continue
        name = j.get("name")
        lim = j.find("limit")
        if kind == "continuous":
            # one angle q [rad] like every other joint (Pinocchio would give it cos/sin coordinates);
            # the allocator never bounds q, the limits only serve planning and the catalog
            j.set("type", "revolute")
            if lim is None:
                lim = ET.SubElement(j, "limit")
            lim.set("lower", repr(-CONTINUOUS_RANGE))
            lim.set("upper", repr(CONTINUOUS_RANGE))
        if lim is None:
            if name not in locked:
                raise DescriptionError("description", f"<joint name={quote(name)} type={quote(kind)}> has no "
                                       "<limit>: give lower, upper and effort")
            lim = ET.SubElement(j, "limit", {"lower": "0", "upper": "0"})
        if lim.get("effort") is None:
            if not has_torque_limit and name not in locked:
                raise DescriptionError("torque_limit", f"<joint name={quote(name)}> has no effort limit; give one in "
                                       "the description (<limit effort>) or 'torque_limit'")
            lim.set("effort", "0")
        if lim.get("velocity") is None:
            lim.set("velocity", "0")


def _build(xml: str, fmt: str) -> pin.Model:
    try:
        if fmt == "urdf":
            return pin.buildModelFromXML(xml)
        # Pinocchio's MJCF parser reads a path: an anonymous in-memory file, nothing on disk.
        fd = os.memfd_create("coopload-mjcf")
        try:
            os.write(fd, xml.encode())
            return pin.buildModelFromMJCF(f"/proc/self/fd/{fd}")
        finally:
            os.close(fd)
    except Exception as exc:  # Pinocchio raises RuntimeError/ValueError with its reason
        raise DescriptionError("description", f"Pinocchio cannot build the model: {exc}") from None


#: Largest joint offset from its parent [m] (as the requests' positions): a model beyond it is an error.
MAX_OFFSET = 10.0


def _check_physics(model: pin.Model) -> None:
    """Finite, non-negative masses, finite inertias and joint offsets within MAX_OFFSET; every free
    joint moves the flange (no zero axis); J and b finite at the neutral configuration."""
    for j in range(1, model.njoints):
        joint = f"<joint name={quote(model.names[j])}>"
        inertia, placement = model.inertias[j], model.jointPlacements[j]
        if not (math.isfinite(inertia.mass) and inertia.mass >= 0):
            raise DescriptionError("description", f"the links moved by {joint}: mass {inertia.mass} kg; must be "
                                   "finite and >= 0")
        if not (np.isfinite(inertia.lever).all() and np.isfinite(inertia.inertia).all()):
            raise DescriptionError("description", f"the links moved by {joint}: the centre of mass or inertia is "
                                   "not finite")
        t = np.abs(placement.translation)
        if not (np.isfinite(t).all() and np.isfinite(placement.rotation).all()) or t.max() > MAX_OFFSET:
            raise DescriptionError("description", f"{joint} is offset {t.max():.3g} m from its parent along an "
                                   f"axis; at most {MAX_OFFSET:g} m")
    data = model.createData()
    q, v = pin.neutral(model), np.zeros(model.nv)
    jac = frame_jacobian(model, data, q, model.getFrameId(FLANGE))
    bias = pin.rnea(model, data, q, v, v)
    if not (np.isfinite(jac).all() and np.isfinite(bias).all()):
        raise DescriptionError("description", "the Jacobian or the gravity torques are not finite at the neutral "
                               "configuration")
    for j in range(1, model.njoints):
        if not np.any(jac[:, model.joints[j].idx_v]):
            raise DescriptionError("description", f"<joint name={quote(model.names[j])}> does not move the flange "
                                   "(a zero axis, or a joint off the flange's chain: lock it with locked_joints)")


def sanitise(text: str, fmt: str, has_torque_limit: bool = True, locked=()) -> str:
    """The description with geometry removed, after the refusals above (the text that is stored)."""
    root = parse(text, fmt)
    _refuse_files(root)
    _check_counts(root, fmt)
    _check_inertials(root, fmt)
    if fmt == "urdf":
        _check_urdf_limits(root, has_torque_limit, locked)
    _strip(root, fmt)
    _check_attributes(root)
    _check_numbers(root, fmt)
    return ET.tostring(root, encoding="unicode")


def build_model(text: str, fmt: str) -> pin.Model:
    """The full Pinocchio model of a (sanitised or raw) description: it is sanitised again first."""
    return _build(sanitise(text, fmt), fmt)


def validate(name: str, fmt: str, text: str, end_effector: str, locked_joints: dict[str, float] | None = None,
             torque_limit=None, flange_offset=None) -> tuple[RobotDescription, pin.Model]:
    """Check a user description; return its (sanitised) RobotDescription and reduced model.

    Raises DescriptionError naming the field (``description``, ``format``, ``end_effector``,
    ``locked_joints.<j>``, ``torque_limit``).
    """
    clean = sanitise(text, fmt, torque_limit is not None, tuple(locked_joints or ()))
    full = _build(clean, fmt)
    if full.njoints - 1 > MAX_TOTAL_JOINTS:
        raise DescriptionError("description", f"{full.njoints - 1} joints; at most {MAX_TOTAL_JOINTS} before locking")
    locked = {str(k): float(v) for k, v in (locked_joints or {}).items()}
    for j, v in locked.items():
        if not np.isfinite(v):
            raise DescriptionError(f"locked_joints.{j}", "must be a finite number [rad or m]")
    desc = RobotDescription(name=name, format=fmt, text=clean, path=None, package_dirs=(),
                            end_effector=end_effector, locked_joints=locked,
                            torque_limit=None if torque_limit is None else tuple(float(x) for x in torque_limit),
                            source="user", flange_offset=None if flange_offset is None else tuple(flange_offset))
    try:
        model = reduce_model(full, desc)
    except ValueError as exc:
        field, _, message = str(exc).partition(": ")
        raise DescriptionError(field, message) from None
    for j in range(1, model.njoints):
        jm = model.joints[j]
        if jm.nv != 1 or jm.nq != 1:
            kind = "continuous (unbounded)" if jm.nq == 2 and jm.nv == 1 else f"{jm.shortname()}"
            raise DescriptionError("description", f"<joint name={quote(model.names[j])}> is {kind}: only revolute and "
                                   "prismatic joints with limits are supported (lock it, or give it limits)")
    if model.nv > MAX_JOINTS:
        raise DescriptionError("description", f"{model.nv} free joints; at most {MAX_JOINTS} per arm (lock the "
                               "others with locked_joints)")
    if model.nv == 0:
        raise DescriptionError("description", "no free joints")
    _check_physics(model)
    if torque_limit is not None:
        tl = np.asarray(desc.torque_limit, dtype=float)
        if tl.shape != (model.nv,):
            raise DescriptionError("torque_limit", f"{tl.size} entries; the model has {model.nv} free joints "
                                   f"({', '.join(model.names[1:])})")
        if not (np.isfinite(tl).all() and (tl > 0).all()):
            raise DescriptionError("torque_limit", "every entry must be a finite number > 0 [N*m or N]")
        model.effortLimit = tl
    else:
        _check_efforts(model)
    return desc, model


def _check_efforts(model: pin.Model) -> None:
    """Every free joint's rating from the description within the schema's [MIN_LIMIT, MAX_LIMIT]."""
    for j in range(1, model.njoints):
        e = float(model.effortLimit[model.joints[j].idx_v])
        joint = f"<joint name={quote(model.names[j])}>"
        if e == 0 or e == math.inf:  # what the parsers leave for a missing effort
            raise DescriptionError("torque_limit", f"{joint} has no effort limit; give one in the description (URDF "
                                   "<limit effort>, MJCF actuatorfrcrange) or 'torque_limit'")
        if not (np.isfinite(e) and MIN_LIMIT <= e <= MAX_LIMIT):
            raise DescriptionError("description", f"{joint} effort (URDF <limit effort>, MJCF actuatorfrcrange's "
                                   f"upper bound) is {e:g}; must be in [{MIN_LIMIT:g}, {MAX_LIMIT:g}] N*m or N")
