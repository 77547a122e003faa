"""How every ``coopload`` command reads its input files and refuses bad input: the reading is
coopload.documents' (re-exported here); a refusal prints ``error: <field>: <message>`` on stderr and
exits 2."""

from __future__ import annotations

import sys

from coopload.documents import (  # noqa: F401  (re-exported: the commands' one import)
    MAX_DEPTH,
    MAX_INPUT_BYTES,
    InputError,
    decode,
    load_document,
    parse_json,
    read_bytes,
    shown,
)


# -- the commands' side: the same checks as ``error: <field>: <message>``, exit 2 ------------------


def fail(field: str, message: str):
    """``error: <field>: <message>`` on stderr, exit 2: how every command refuses bad input."""
    import typer

    typer.echo(f"error: {field}: {message}", err=True)
    raise typer.Exit(2)


def read_json(source: str, cap: int = MAX_INPUT_BYTES):
    """The JSON document in the file ``source`` (``-``: stdin, at most ``cap`` bytes read), or exit 2."""
    try:
        if source == "-":
            data = sys.stdin.buffer.read(cap + 1)
            if len(data) > cap:
                raise InputError("-", f"stdin is over {cap} bytes")
        else:
            data = read_bytes(source, cap)
        return parse_json(decode(data, shown(source)), shown(source))
    except InputError as exc:
        fail(exc.where, exc.problem)


def validated(model, data):
    """``model.model_validate(data)``, or every bad field as ``error: <field>: <message>``, exit 2."""
    import typer
    from pydantic import ValidationError

    from coopload.service.errors import format_validation_error

    try:
        return model.model_validate(data)
    except ValidationError as exc:
        for e in format_validation_error(exc):
            typer.echo(f"error: {e['field']}: {e['message']}", err=True)
        raise typer.Exit(2)
