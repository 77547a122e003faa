"""The held object as a rigid body: its inertia from a shape, and the wrench the arms must apply.

Units: mass [kg], lengths [m], inertia [kg m^2] about the COM, gravity and linear acceleration
[m/s^2], angular acceleration [rad/s^2], angular velocity [rad/s], force [N], torque [N*m].
A wrench is (fx, fy, fz, tx, ty, tz), world axes, at the object's COM.

Newton-Euler for the object alone: the arms' net wrench F_o satisfies
    f_o + m g = m a           ->  f_o = m (a - g)
    tau_o = I_w alpha + omega x (I_w omega),   I_w = R I R^T
(gravity acts at the COM, so it adds no torque there). At rest: f_o = -m g, the weight held up.
"""

from __future__ import annotations

import numpy as np

#: Standard gravity, world axes [m/s^2]: 9.81 down -z.
GRAVITY = np.array([0.0, 0.0, -9.81])


def box_inertia(mass: float, size) -> np.ndarray:
    """Inertia [kg m^2] about the COM, box axes, of a uniform box of ``size`` (x, y, z) [m]."""
    x, y, z = (float(s) for s in size)
    return mass / 12.0 * np.diag([y * y + z * z, x * x + z * z, x * x + y * y])


def cylinder_inertia(mass: float, radius: float, length: float) -> np.ndarray:
    """Inertia [kg m^2] about the COM of a uniform solid cylinder along its z axis [m]."""
    r2, l2 = radius * radius, length * length
    side = mass * (3.0 * r2 + l2) / 12.0
    return np.diag([side, side, 0.5 * mass * r2])


def principal_inertia(moments, axes: np.ndarray | None = None) -> np.ndarray:
    """The 3x3 inertia [kg m^2] from principal moments along the columns of ``axes`` (a rotation,
    object axes; None: the object axes): A diag(moments) A^T."""
    d = np.diag(np.asarray(moments, dtype=float))
    return d if axes is None else axes @ d @ axes.T


def inertia_problem(inertia: np.ndarray) -> str | None:
    """Why ``inertia`` is not a rigid body's inertia (asymmetric, not positive definite, or against
    the triangle inequality of its principal moments), or None when it is."""
    inertia = np.asarray(inertia, dtype=float)
    scale = max(float(np.abs(inertia).max()), 1e-300)
    if np.abs(inertia - inertia.T).max() > 1e-9 * scale:
        return "is not symmetric"
    moments = np.linalg.eigvalsh(inertia)
    if moments[0] <= 1e-12 * scale:
        return f"is not positive definite (principal moments {np.array2string(moments, precision=6)} kg m^2)"
    if moments[0] + moments[1] < moments[2] * (1.0 - 1e-9):
        return (f"breaks the triangle inequality of a rigid body's principal moments "
                f"({np.array2string(moments, precision=6)} kg m^2: the two smaller must sum to at least the largest)")
    return None


def object_wrench(mass: float, inertia: np.ndarray, rotation: np.ndarray, gravity=GRAVITY,
                  linear_acceleration=None, angular_acceleration=None, angular_velocity=None) -> np.ndarray:
    """The wrench (6,) the arms must apply at the COM, world axes [N, N*m], so that the object of
    ``mass`` and ``inertia`` (about the COM, object axes; ``rotation``: object axes in the world)
    moves with the given accelerations (None: zero) under ``gravity`` (world axes)."""
    a = np.zeros(3) if linear_acceleration is None else np.asarray(linear_acceleration, dtype=float)
    alpha = np.zeros(3) if angular_acceleration is None else np.asarray(angular_acceleration, dtype=float)
    omega = np.zeros(3) if angular_velocity is None else np.asarray(angular_velocity, dtype=float)
    inertia_w = rotation @ np.asarray(inertia, dtype=float) @ rotation.T
    force = mass * (a - np.asarray(gravity, dtype=float))
    torque = inertia_w @ alpha + np.cross(omega, inertia_w @ omega)
    return np.concatenate([force, torque])
