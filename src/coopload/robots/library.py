"""The robot library: bundled arms and registered (user) robots, as descriptions and Pinocchio models.

A ``RobotDescription`` names a URDF or MJCF description (a bundled file, or the XML text of a
registered robot), the end-effector frame that is the arm's flange, the joints locked at fixed
values (gripper fingers) and optional torque ratings. ``pinocchio_model`` turns it into the
reduced model the allocator uses: locked joints removed, a frame named ``"flange"`` at the end
effector. The same files feed the MuJoCo scenes in ``coopload/sim/`` (paths and ``package_dirs``).

Names resolve through ``RobotSource``s (coopload/robots/base.py): the bundled arms
(coopload/robots/bundled.py), then the store of registered robots (coopload/robots/store.py).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pinocchio as pin

# re-exported: library.X has been the one address of these names
from coopload.robots.base import (FLANGE, FORMATS, MAX_LISTED, MODEL_CACHE_ENV, NAME_PATTERN, RefusedRobot,  # noqa: F401
                                  RobotDescription, RobotSource, UnknownRobot, _lock, _models, cache_budget,
                                  cache_lookup, cache_model, entry_of, frame_id, frame_jacobian, listing, model_bytes, quote,
                                  reduce_model)
from coopload.robots.bundled import (BUNDLED, ERD_DISTRIBUTION, _bundled, bundled, erd_robots_dir,  # noqa: F401
                                     resolve_package_uri)


def sources(store: RobotSource | None = None):
    """The robot sources in the order names resolve: the bundled arms, then ``store`` (default: the
    process's store, opened only when a name is not bundled)."""
    yield BUNDLED
    if store is None:
        from coopload.robots.store import default_store  # SQLAlchemy: loaded when a name is not bundled

        store = default_store()
    yield store


def describe(name: str, store: RobotSource | None = None, among=None) -> RobotDescription:
    """The description of the robot ``name`` from the first source that has it.

    store: the registered robots' source (default: ``store.default_store()``); among: the sources
    to ask instead (any ``RobotSource``s, in order; default ``sources(store)``).
    Raises ``UnknownRobot`` (a KeyError whose message lists the available names).
    """
    desc = None
    for source in sources(store) if among is None else among:
        desc = source.get(name)
        if desc is not None:
            break
    if desc is None:
        raise UnknownRobot(name, names(store, among))
    if desc.catalog is not None and "refused" in desc.catalog:
        raise RefusedRobot(name, desc.catalog["refused"])
    return desc


def names(store: RobotSource | None = None, among=None) -> list[str]:
    """Every robot name: bundled first, then registered ones (sorted); each name once."""
    out, seen = [], set()
    for source in sources(store) if among is None else among:
        new = [n for n in source.names() if n not in seen]
        out += new
        seen.update(new)
    return out


def _load_full(desc: RobotDescription) -> pin.Model:
    if desc.text is not None:  # a registered robot: the sanitiser (defusedxml) loaded for it
        from coopload.robots.description import build_model

        return build_model(desc.text, desc.format)
    if desc.format == "urdf":
        return pin.buildModelFromUrdf(desc.path)
    return pin.buildModelFromMJCF(desc.path)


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
    cache_lookup(hit is not None)
    if hit is not None:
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


