"""The contact wrench cone of a flat rectangular pad: its spec and geometry (issue 12).

The limit kind itself is ``ContactWrenchCone`` (coopload/core/limits/contact.py).

An arm that holds the object by pressing a pad against it declares a contact spec
(object axes): ``normal`` from the pad into the object, ``tangent`` perpendicular
to it (the contact frame's x; y = normal x tangent), the friction coefficient
``mu``, the pad's ``half_size`` (X, Y) [m] and ``min_normal_force`` [N]. The grasp
point is the pad's centre. With R the object rotation (object to world) the
contact frame in world axes is Rc = R [tangent, normal x tangent, normal], and
the wrench that the pad applies to the object, at the pad's centre, in contact
axes, is

    w_c = (f, tau) = blockdiag(Rc^T, Rc^T) (F_i + F_i^ext).

The contact holds when w_c is in the contact wrench cone of Caron, Pham &
Nakamura (ICRA 2015, rectangular support, friction pyramid), 17 linear rows,
each named ``<arm>.contact.<label>`` with these labels, in this order:

  min_normal              f_z >= min_normal_force                        [N]
  friction_x+ / x-        +-f_x - mu f_z <= 0                             [N]
  friction_y+ / y-        +-f_y - mu f_z <= 0                             [N]
  cop_x+ / cop_x-         -+tau_y - X f_z <= 0, i.e. -X <= p_x <= X       [N*m]
  cop_y+ / cop_y-         +-tau_x - Y f_z <= 0, i.e. -Y <= p_y <= Y       [N*m]
  yaw_min<s1><s2>         s1 (Y f_x - mu tau_x) + s2 (X f_y - mu tau_y)
                          - mu (X + Y) f_z - tau_z <= 0                   [N*m]
  yaw_max<s1><s2>         tau_z + s1 (Y f_x + mu tau_x) + s2 (X f_y + mu tau_y)
                          - mu (X + Y) f_z <= 0                           [N*m]

where p = (-tau_y, tau_x) / f_z is the centre of pressure in contact axes and
s1, s2 run over ++, +-, -+, -- (the sign cases of
-mu(X+Y) f_z + |Y f_x - mu tau_x| + |X f_y - mu tau_y| <= tau_z
<= mu(X+Y) f_z - |Y f_x + mu tau_x| - |X f_y + mu tau_y|).

Scale (what "fraction of the limit" means for these one-sided rows): row k with
coefficients a_k on w_c (plain SI numbers, N and N*m counted alike) has scale
``force_scale * |a_k|_2``; the scaled row is the signed distance of w_c to the
cone's face, in units of ``force_scale`` (default 1 N). Pass the order of the
forces the pad carries (e.g. the object's weight) for well-conditioned rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


_SIGNS = (("++", 1.0, 1.0), ("+-", 1.0, -1.0), ("-+", -1.0, 1.0), ("--", -1.0, -1.0))  # (s1, s2)

#: the row labels, in row order (see the module docstring)
ROW_LABELS: tuple[str, ...] = (
    ("min_normal", "friction_x+", "friction_x-", "friction_y+", "friction_y-",
     "cop_x+", "cop_x-", "cop_y+", "cop_y-")
    + tuple(f"yaw_min{s}" for s, _, _ in _SIGNS)
    + tuple(f"yaw_max{s}" for s, _, _ in _SIGNS)
)

_UNIT_TOL = 1e-6  # unit length and perpendicularity, as given in a request


def _vector3(value, where: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: 3 numbers expected") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: 3 finite numbers expected")
    return v


def _number(value, where: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: a number expected") from None
    if not math.isfinite(x):
        raise ValueError(f"{where}: a finite number expected")
    return x


@dataclass(frozen=True, eq=False)
class ContactSpec:
    """One arm's pad (object axes; see the module docstring). Checked when made.

    ``where`` prefixes the field in error messages (e.g. 'arms[1].contact').
    normal and tangent are stored exactly orthonormal (re-normalised within the
    1e-6 tolerance accepted on input).
    """

    normal: np.ndarray
    tangent: np.ndarray
    mu: float
    half_size: tuple[float, float]
    min_normal_force: float = 0.0
    where: str = field(default="contact", compare=False, repr=False)

    def __post_init__(self):
        w = self.where
        n = _vector3(self.normal, f"{w}.normal")
        t = _vector3(self.tangent, f"{w}.tangent")
        for name, v in (("normal", n), ("tangent", t)):
            if abs(np.linalg.norm(v) - 1.0) > _UNIT_TOL:
                raise ValueError(f"{w}.{name}: length {np.linalg.norm(v):.6g}; a unit vector expected")
        if abs(float(n @ t)) > _UNIT_TOL:
            raise ValueError(f"{w}.tangent: not perpendicular to the normal (dot product {float(n @ t):.3g})")
        mu = _number(self.mu, f"{w}.mu")
        if mu <= 0:
            raise ValueError(f"{w}.mu: {mu!r}; the friction coefficient must be > 0")
        try:
            hs = np.asarray(self.half_size, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{w}.half_size: [X, Y] expected") from None
        if hs.shape != (2,) or not np.all(np.isfinite(hs)) or np.any(hs <= 0):
            raise ValueError(f"{w}.half_size: [X, Y], two finite numbers > 0 [m] expected")
        fmin = _number(self.min_normal_force, f"{w}.min_normal_force")
        if fmin < 0:
            raise ValueError(f"{w}.min_normal_force: {fmin!r}; must be >= 0 [N]")
        n = n / np.linalg.norm(n)
        t = t - (t @ n) * n
        t = t / np.linalg.norm(t)
        for name, v in (("normal", n), ("tangent", t)):
            v.flags.writeable = False
            object.__setattr__(self, name, v)
        object.__setattr__(self, "mu", mu)
        object.__setattr__(self, "half_size", (float(hs[0]), float(hs[1])))
        object.__setattr__(self, "min_normal_force", fmin)

    def _key(self) -> tuple:
        return (tuple(self.normal.tolist()), tuple(self.tangent.tolist()), self.mu, self.half_size,
                self.min_normal_force)

    def __eq__(self, other):  # by value (the arrays), so that equal specs share a cached Allocator
        return isinstance(other, ContactSpec) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    @property
    def frame(self) -> np.ndarray:
        """[tangent, normal x tangent, normal] (3, 3): contact axes to object axes."""
        return np.column_stack([self.tangent, np.cross(self.normal, self.tangent), self.normal])


def cone_matrix(spec: ContactSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cone's rows on w_c (contact axes): (A (17, 6), lower (17,), upper (17,)), lower <= A w_c <= upper."""
    mu = spec.mu
    x, y = spec.half_size
    fx, fy, fz, tx, ty, tz = np.eye(6)
    rows = [fz,
            fx - mu * fz, -fx - mu * fz, fy - mu * fz, -fy - mu * fz,
            -ty - x * fz, ty - x * fz, tx - y * fz, -tx - y * fz]
    for _, s1, s2 in _SIGNS:
        rows.append(s1 * (y * fx - mu * tx) + s2 * (x * fy - mu * ty) - mu * (x + y) * fz - tz)
    for _, s1, s2 in _SIGNS:
        rows.append(tz + s1 * (y * fx + mu * tx) + s2 * (x * fy + mu * ty) - mu * (x + y) * fz)
    a = np.array(rows)
    lower = np.full(len(rows), -np.inf)
    upper = np.zeros(len(rows))
    lower[0], upper[0] = spec.min_normal_force, np.inf
    return a, lower, upper


def contact_wrench(spec: ContactSpec, rotation, f_i, f_ext_i=None) -> np.ndarray:
    """w_c = blockdiag(Rc^T, Rc^T)(F_i + F_i^ext), contact axes at the pad's centre [N, N*m].

    rotation: object to world (3, 3); f_i, f_ext_i: (6,) world axes at the grasp point.
    """
    rc = np.asarray(rotation, dtype=float) @ spec.frame
    total = np.asarray(f_i, dtype=float).reshape(6)
    if f_ext_i is not None:
        total = total + np.asarray(f_ext_i, dtype=float).reshape(6)
    return np.concatenate([rc.T @ total[:3], rc.T @ total[3:]])


def cone_slacks(spec: ContactSpec, w_c) -> np.ndarray:
    """Each row's slack at the contact wrench w_c (17,), in the row's unit (N or N*m); < 0 outside."""
    a, lower, upper = cone_matrix(spec)
    value = a @ np.asarray(w_c, dtype=float).reshape(6)
    return np.where(np.isfinite(upper), upper - value, value - lower)


def cone_margin(spec: ContactSpec, rotation, f_i, f_ext_i=None) -> tuple[float, str]:
    """(the smallest slack over the rows, that row's label): how far the contact is inside its cone.

    In the row's unit (N for min_normal and friction rows, N*m for cop and yaw rows);
    negative when the contact wrench is outside the cone.
    """
    slack = cone_slacks(spec, contact_wrench(spec, rotation, f_i, f_ext_i))
    k = int(np.argmin(slack))
    return float(slack[k]), ROW_LABELS[k]


@dataclass(frozen=True)
class ContactState:
    """One contact arm's reported state.

    wrench: (6,) w_c, the wrench the pad applies to the object at its centre, contact
      axes [N, N*m]. margin: the smallest slack over the 17 rows, in that row's unit
      (N or N*m); negative outside the cone. row: that row's label (ROW_LABELS).
    """

    wrench: np.ndarray
    margin: float
    row: str


def contact_state(spec: ContactSpec, rotation, f_i, f_ext_i=None) -> ContactState:
    """The ContactState of arm wrench f_i (6,) and disturbance f_ext_i (6,), world axes."""
    w_c = contact_wrench(spec, rotation, f_i, f_ext_i)
    slack = cone_slacks(spec, w_c)
    k = int(np.argmin(slack))
    return ContactState(w_c, float(slack[k]), ROW_LABELS[k])


__all__ = ["ContactSpec", "ContactState", "contact_state", "ROW_LABELS", "cone_matrix", "contact_wrench",
           "cone_slacks", "cone_margin"]
