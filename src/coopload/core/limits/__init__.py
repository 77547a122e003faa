"""Limit kinds: each contributes rows value = L F + c, lower <= value <= upper (base.py).

One file per kind; a new kind is a ``Limit`` subclass in its own file here, plus
one variant of ``LimitSpec`` (coopload/service/schemas/limits.py) for the service.
"""

from coopload.core.limits.base import BoxLimit, Limit, LimitRows, Tick
from coopload.core.limits.contact import ContactWrenchCone
from coopload.core.limits.internal import InternalLimit
from coopload.core.limits.torque import TorqueLimit
from coopload.core.limits.wrench_box import WrenchBoxLimit

__all__ = ["Tick", "LimitRows", "Limit", "BoxLimit", "TorqueLimit", "InternalLimit", "ContactWrenchCone",
           "WrenchBoxLimit"]
