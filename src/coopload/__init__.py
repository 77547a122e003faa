"""coopload: optimisation-based load distribution for cooperative manipulation.

The public API, by name (``from coopload import Allocator, ArmConfig, allocate, Session``):

* the allocator (coopload.core): ``Allocator``, ``ArmConfig``, ``Allocation``, ``ContactSpec``,
  ``available_solvers``, ``solver_info``;
* requests and responses (coopload.service): ``allocate``, ``compare``, ``resolve``,
  ``AllocationRequest``, ``AllocationResponse``, ``ResolvedRequest``, ``RequestError``;
* robots (coopload.robots): ``describe_robot``, ``robot_names``, ``RobotDescription``,
  ``RobotSource``, ``ArmKinematics``;
* capacity (coopload.capacity): ``CapacityModel``, ``force_polytope``, ``capacity_of``;
* streaming sessions (coopload.streaming): ``Session``, ``SessionError``, ``TickResult``,
  ``MomentumObserver``;
* the client of a remote server (coopload.client): ``Client``, ``AsyncClient``.

Each name is imported at first use (PEP 562), so ``import coopload`` (which every submodule
import and every ``coopload`` command runs) stays light: no NumPy, Pinocchio, pydantic or FastAPI
until a name needs them.
"""

from __future__ import annotations

from importlib import import_module

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (tens of ms)

__version__ = "0.1.0"

#: public name -> (module, name there)
_EXPORTS = {
    "Allocator": ("coopload.core.allocator", "Allocator"),
    "ArmConfig": ("coopload.core.allocator", "ArmConfig"),
    "Allocation": ("coopload.core.result", "Allocation"),
    "ContactSpec": ("coopload.core.contact", "ContactSpec"),
    "available_solvers": ("coopload.core.solvers", "available_solvers"),
    "solver_info": ("coopload.core.solvers", "solver_info"),
    "allocate": ("coopload.service.allocate", "allocate"),
    "compare": ("coopload.service.allocate", "compare"),
    "resolve": ("coopload.service.allocate", "resolve"),
    "ResolvedRequest": ("coopload.service.allocate", "ResolvedRequest"),
    "RequestError": ("coopload.service.allocate", "RequestError"),
    "AllocationRequest": ("coopload.service.schemas.allocation", "AllocationRequest"),
    "AllocationResponse": ("coopload.service.schemas.allocation", "AllocationResponse"),
    "describe_robot": ("coopload.robots.library", "describe"),
    "robot_names": ("coopload.robots.library", "names"),
    "RobotDescription": ("coopload.robots.base", "RobotDescription"),
    "RobotSource": ("coopload.robots.base", "RobotSource"),
    "ArmKinematics": ("coopload.robots.kinematics", "ArmKinematics"),
    "CapacityModel": ("coopload.capacity.polytope", "CapacityModel"),
    "force_polytope": ("coopload.capacity.polytope", "force_polytope"),
    "capacity_of": ("coopload.capacity.polytope", "capacity"),
    "Session": ("coopload.streaming.session", "Session"),
    "SessionError": ("coopload.streaming.session", "SessionError"),
    "TickResult": ("coopload.streaming.session", "TickResult"),
    "MomentumObserver": ("coopload.streaming.observer", "MomentumObserver"),
    "Client": ("coopload.client.remote", "Client"),
    "AsyncClient": ("coopload.client.remote", "AsyncClient"),
}

#: names behind an extra: the hint when it is not installed
_EXTRAS = {"Client": "client", "AsyncClient": "client"}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    try:
        module, attr = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'coopload' has no attribute {name!r}") from None
    try:
        value = getattr(import_module(module), attr)
    except ImportError as exc:
        if name not in _EXTRAS:
            raise
        raise ImportError(f"coopload.{name} needs the '{_EXTRAS[name]}' extra: pip install "
                          f"'coopload[{_EXTRAS[name]}]' ({exc})") from exc
    globals()[name] = value  # once: later lookups are plain attribute reads
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


if TYPE_CHECKING:  # the same names, for type checkers and IDEs
    from coopload.capacity.polytope import CapacityModel, force_polytope
    from coopload.capacity.polytope import capacity as capacity_of
    from coopload.client.remote import AsyncClient, Client
    from coopload.core.allocator import Allocator, ArmConfig
    from coopload.core.contact import ContactSpec
    from coopload.core.result import Allocation
    from coopload.core.solvers import available_solvers, solver_info
    from coopload.robots.base import RobotDescription, RobotSource
    from coopload.robots.kinematics import ArmKinematics
    from coopload.robots.library import describe as describe_robot
    from coopload.robots.library import names as robot_names
    from coopload.service.allocate import RequestError, ResolvedRequest, allocate, compare, resolve
    from coopload.service.schemas.allocation import AllocationRequest, AllocationResponse
    from coopload.streaming.observer import MomentumObserver
    from coopload.streaming.session import Session, SessionError, TickResult
