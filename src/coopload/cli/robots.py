"""``coopload robots add|list|show|remove``: the robot registry from the command line.

The same schema (coopload/service/schemas/robots.py) and store (coopload/robots/store.py) as POST/GET/DELETE
/v1/robots. Errors print ``error: <field>: <message>`` and exit with status 2.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from coopload.cli.input import InputError, decode, fail, read_bytes, shown, validated

robots = typer.Typer(add_completion=False, no_args_is_help=True,
                     help="Bundled and registered robots (URDF/MJCF), kept in the data directory's store.")

_DATA_DIR = typer.Option(None, "--data-dir", help="Data directory (default: COOPLOAD_DATA_DIR, else "
                         "the state dir, as coopload serve); the store is <data dir>/robots.db.")
_URL = typer.Option(None, "--database-url", help="SQLAlchemy database URL of the store (overrides --data-dir).")


def _store(data_dir: str | None, url: str | None):
    from coopload.robots import store as registry

    try:
        return registry.configure(data_dir, url, listen=False)  # one command: no notices to wait for
    except Exception as exc:  # noqa: BLE001 - a bad URL or an unwritable folder, said in one line
        fail("--database-url" if url else "--data-dir", f"cannot open the store: {exc}")


def _format_of(path: Path, text: str) -> str:
    if path.suffix.lower() == ".urdf":
        return "urdf"
    head = text.lstrip()[:2000]
    return "mjcf" if "<mujoco" in head else "urdf"


def _read_description(file: Path) -> str:
    """The file's text: a regular file, UTF-8 (a BOM allowed), at most MAX_DESCRIPTION_BYTES; read
    no further (a device, a pipe or a huge file costs nothing)."""
    from coopload.robots.description import MAX_DESCRIPTION_BYTES

    try:
        return decode(read_bytes(file, MAX_DESCRIPTION_BYTES), shown(file))
    except InputError as exc:
        fail("description", str(exc))


@robots.command("add")
def add(
    file: Path = typer.Argument(..., help="URDF or MJCF file."),
    name: str = typer.Option(..., "--name", help="Robot name (the value of an arm's 'robot')."),
    end_effector: str = typer.Option(..., "--end-effector", help="Frame, link or site that is the flange."),
    lock: list[str] = typer.Option([], "--lock", help="J=V: hold joint J at V [rad or m] (repeatable)."),
    fmt: str | None = typer.Option(None, "--format", help="urdf or mjcf (default: from the file)."),
    torque_limit: str | None = typer.Option(None, "--torque-limit", help="Comma-separated |tau| ratings per "
                                            "free joint [N*m], model order (default: the file's)."),
    data_dir: str | None = _DATA_DIR, database_url: str | None = _URL,
):
    """Register a robot from a URDF or MJCF file and print its catalog entry (JSON)."""

    from sqlalchemy.exc import SQLAlchemyError

    from coopload.robots import store as registry
    from coopload.robots.description import DescriptionError
    from coopload.service.schemas.robots import RobotRegistration

    text = _read_description(file)
    locked = {}
    for item in lock:
        j, sep, v = item.partition("=")
        if not sep or not j:
            fail("--lock", f"{item!r}: expected JOINT=VALUE")
        try:
            locked[j] = float(v)
        except ValueError:
            fail(f"locked_joints.{j}", f"{v!r} is not a number")
    limits = None
    if torque_limit is not None:
        try:
            limits = [float(x) for x in torque_limit.split(",") if x.strip()]
        except ValueError:
            fail("torque_limit", f"{torque_limit!r}: expected comma-separated numbers")
    body = {"name": name, "format": fmt or _format_of(file, text), "description": text,
            "end_effector": end_effector, "locked_joints": locked, "torque_limit": limits}
    reg = validated(RobotRegistration, body)
    store = _store(data_dir, database_url)
    try:
        entry = registry.register(reg, store)
    except DescriptionError as exc:
        fail(exc.field, exc.message)
    except (registry.NameTaken, registry.StoreFull, registry.RegistryUnavailable) as exc:
        field, _, message = str(exc).partition(": ")
        fail(field, message)
    except SQLAlchemyError as exc:  # a locked or read-only database, said in one line
        fail("--database-url" if database_url else "--data-dir", f"cannot write the store: {type(exc).__name__}")
    json.dump(entry, sys.stdout, indent=2)
    sys.stdout.write("\n")


@robots.command("list")
def list_(source: str | None = typer.Option(None, "--source", help="bundled or user (default both)."),
          data_dir: str | None = _DATA_DIR, database_url: str | None = _URL):
    """One line per robot: name, source, joints, flange frame, mass."""
    from coopload.robots.kinematics import robot_catalog

    if source not in (None, "bundled", "user"):
        fail("--source", f"{source!r} is not 'bundled' or 'user'")
    store = _store(data_dir, database_url)
    for e in robot_catalog(store):
        if source is None or e["source"] == source:
            typer.echo(f"{e['name']:<16} {e['source']:<8} {e['n_joints']:>2} joints  flange {e['end_effector']:<16} "
                       f"{e['mass_kg']:.2f} kg")


@robots.command("show")
def show(name: str = typer.Argument(..., help="Robot name."), data_dir: str | None = _DATA_DIR,
         database_url: str | None = _URL):
    """Print one robot's catalog entry (JSON)."""
    from coopload.robots.library import UnknownRobot, catalog_entry, describe

    store = _store(data_dir, database_url)
    try:
        entry = catalog_entry(describe(name, store))
    except UnknownRobot as exc:
        fail("name", str(exc))
    json.dump(entry, sys.stdout, indent=2)
    sys.stdout.write("\n")


@robots.command("remove")
def remove(name: str = typer.Argument(..., help="Registered robot name."), data_dir: str | None = _DATA_DIR,
           database_url: str | None = _URL):
    """Remove a registered robot (bundled ones cannot be removed)."""
    from coopload.robots import store as registry
    from coopload.robots.library import quote

    store = _store(data_dir, database_url)
    try:
        removed = store.remove(name)
    except registry.BundledRobot as exc:
        fail("name", str(exc).partition(": ")[2])
    except registry.RegistryUnavailable as exc:
        fail("(registry)", str(exc).partition(": ")[2])
    if not removed:
        fail("name", f"no registered robot {quote(name)}")
    typer.echo(f"removed {name}")


def register(app: typer.Typer) -> None:
    app.add_typer(robots, name="robots")
