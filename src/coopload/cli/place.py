"""``coopload place REQUEST.json``: joint angles per arm that put each flange (or tool frame) on its grasp,
printed as the complete allocation request (JSON on stdout); ``error: <field>: ...``, exit 2, otherwise."""

from __future__ import annotations

import json
import sys

import typer

from coopload.cli.input import fail, read_json, validated


def place(source: str = typer.Argument(..., help="Placement request JSON: an allocation request whose "
                                       "robot-model arms give robot, base and grasp (object axes, from the "
                                       "COM), no q; or - for stdin.")):
    """Place the arms by inverse kinematics (pink): print the allocation request with each arm's q and a
    placement report (position error [m], orientation error [rad], joint-limit margin, manipulability)."""
    from coopload.service.placement import placed
    from coopload.service.schemas.placement import PlacementRequest
    from coopload.errors import RequestError

    data = read_json(source)
    if not isinstance(data, dict):
        fail("(request)", "one placement request (a JSON object) expected")
    validated(PlacementRequest, data)  # every bad field at once, before any IK
    try:
        out = placed(data)
    except RequestError as exc:
        fail(exc.field, exc.message)
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")


def register(app: typer.Typer) -> None:
    app.command(name="place")(place)
