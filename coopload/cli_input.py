"""How every ``coopload`` command refuses bad input: ``error: <field>: <message>`` on stderr, exit 2."""

from __future__ import annotations

import typer
from pydantic import ValidationError


def fail(field: str, message: str):
    """``error: <field>: <message>`` on stderr, exit 2: how every command refuses bad input."""
    typer.echo(f"error: {field}: {message}", err=True)
    raise typer.Exit(2)


def validated(model, data):
    """``model.model_validate(data)``, or every bad field as ``error: <field>: <message>``, exit 2."""
    from allocator.errors import format_validation_error

    try:
        return model.model_validate(data)
    except ValidationError as exc:
        for e in format_validation_error(exc):
            typer.echo(f"error: {e['field']}: {e['message']}", err=True)
        raise typer.Exit(2)
