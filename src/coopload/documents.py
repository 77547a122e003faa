"""How coopload reads a document it is given (a request, a batch, a sweep spec) and refuses bad input.

The commands print a refusal as ``error: <field>: <message>`` and exit 2 (coopload.cli.input). A file is read only if it is a
regular file (no device, FIFO or socket: ``/dev/zero`` and ``/dev/stdin`` are refused at once),
at most a cap of bytes (no more than cap + 1 are ever read), opened once and checked on the open
descriptor (fstat), so what is checked is what is read. A file named *by another file* (a sweep
spec's ``request``) is confined to that file's directory: no ``..`` out of it, no absolute path
elsewhere, no symbolic link on the way (each component opened with O_NOFOLLOW). Documents are
JSON or YAML nested at most ``MAX_DEPTH`` deep, with no YAML aliases; an error names the file
and the problem, never the file's content.
"""

from __future__ import annotations

import json
import os
import stat
import sys
from pathlib import Path

#: most bytes of one input document (a request, a batch of them, a sweep spec)
MAX_INPUT_BYTES = 4 << 20
#: deepest nesting of lists and mappings in a document (requests and specs need under 10)
MAX_DEPTH = 64
#: longest file name quoted back in an error
MAX_SHOWN = 200


class InputError(Exception):
    """A file that cannot be read or parsed: ``where`` (the file, as shown) and ``problem``."""

    def __init__(self, where: str, problem: str):
        self.where, self.problem = where, problem
        super().__init__(f"{where}: {problem}")


def shown(path) -> str:
    """``path`` as an error quotes it: printable ASCII (escapes for the rest), cut short."""
    text = ascii(str(path))[1:-1]
    return text if len(text) <= MAX_SHOWN else f"{text[:MAX_SHOWN]}... ({len(text)} characters)"


_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISFIFO, "a pipe"), (stat.S_ISSOCK, "a socket"))
_FLAGS = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)  # NONBLOCK: opening a FIFO never waits


def _confined_open(path: Path, under: Path) -> int:
    """Open ``path`` (relative to ``under``, or absolute and below it) one component at a time,
    following no symbolic link and never leaving ``under``."""
    rel = os.path.normpath(path if not path.is_absolute() else os.path.relpath(path, os.path.abspath(under)))
    parts = [] if rel == "." else rel.split(os.sep)
    if not parts:
        raise InputError(shown(path), "names a directory, not a file")
    if parts[0] == "..":
        raise InputError(shown(path), f"outside the directory it may name files in ({shown(under)})")
    fd = os.open(under, _FLAGS | os.O_DIRECTORY)
    try:
        for part in parts[:-1]:
            nxt = os.open(part, _FLAGS | os.O_DIRECTORY | os.O_NOFOLLOW, dir_fd=fd)
            os.close(fd)
            fd = nxt
        return os.open(parts[-1], _FLAGS | os.O_NOFOLLOW, dir_fd=fd)
    finally:
        os.close(fd)


def _open_error(exc: OSError) -> str:
    import errno

    if exc.errno == errno.ELOOP:
        return "a symbolic link (not followed)"
    if exc.errno == errno.ENOTDIR:
        return "a component of the path is not a directory (or is a symbolic link, not followed)"
    return f"cannot read: {exc.strerror or exc}"


def read_bytes(path, cap: int = MAX_INPUT_BYTES, under: Path | None = None) -> bytes:
    """The bytes of the regular file ``path``, at most ``cap`` (InputError past it). ``under``:
    the directory the file must lie in (see the module docstring); None: any path the user named."""
    path = Path(path)
    try:
        fd = _confined_open(path, under) if under is not None else os.open(path, _FLAGS)
    except OSError as exc:
        raise InputError(shown(path), _open_error(exc)) from None
    except ValueError:  # a NUL byte in the path
        raise InputError(shown(path), "the path holds a NUL byte") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = next((k for test, k in _KINDS if test(st.st_mode)), "not a plain file")
            raise InputError(shown(path), f"not a regular file ({kind}); give a file")
        if st.st_size > cap:
            raise InputError(shown(path), f"over {cap} bytes ({st.st_size})")
        chunks, left = [], cap + 1  # a file growing while read stops one byte past the cap
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    except OSError as exc:
        raise InputError(shown(path), f"cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > cap:
        raise InputError(shown(path), f"over {cap} bytes")
    return data


def decode(data: bytes, where: str) -> str:
    """UTF-8 text (a BOM allowed), or InputError naming the first bad byte's offset."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(where, f"not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start})") from None


def _too_long_number() -> str:
    return f"a number with more than {sys.get_int_max_str_digits()} digits"


def _check_depth(doc, where: str) -> None:
    stack = [(doc, 1)]
    while stack:
        node, depth = stack.pop()
        children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
        for child in children:
            if isinstance(child, (dict, list)):
                if depth + 1 > MAX_DEPTH:
                    raise InputError(where, f"nested deeper than {MAX_DEPTH} levels")
                stack.append((child, depth + 1))


def parse_json(text: str, where: str):
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(where, f"invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except RecursionError:
        raise InputError(where, f"nested deeper than {MAX_DEPTH} levels") from None
    except ValueError:  # int(): more digits than sys.get_int_max_str_digits()
        raise InputError(where, f"invalid JSON: {_too_long_number()}") from None
    _check_depth(doc, where)
    return doc


def parse_yaml(text: str, where: str, echo: bool = True):
    """YAML (safe loader) with no aliases, nested at most MAX_DEPTH: checked on the event stream
    before any node is built. ``echo``: whether the parser's problem text may be quoted (it can
    hold a tag or a character of the file); else the position alone."""
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        depth = 0
        for event in yaml.parse(text, Loader=loader):
            if isinstance(event, yaml.AliasEvent):
                raise InputError(where, f"YAML aliases (*name) are not allowed (line {event.start_mark.line + 1})")
            if isinstance(event, yaml.CollectionStartEvent):
                depth += 1
                if depth > MAX_DEPTH:
                    raise InputError(where, f"nested deeper than {MAX_DEPTH} levels")
            elif isinstance(event, yaml.CollectionEndEvent):
                depth -= 1
        return yaml.load(text, Loader=loader)  # CSafeLoader or SafeLoader: no object tags
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1} column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None)
        if problem and "nesting depth" in problem:  # libyaml's own limit, met while scanning ahead
            raise InputError(where, f"nested deeper than {MAX_DEPTH} levels") from None
        raise InputError(where, f"invalid YAML{at}" + (f": {problem}" if echo and problem else "")) from None
    except RecursionError:
        raise InputError(where, f"nested deeper than {MAX_DEPTH} levels") from None
    except (ValueError, OverflowError) as exc:  # int() of a huge literal; an impossible date
        what = _too_long_number() if "digits" in str(exc) else "a value that cannot be read (an impossible date?)"
        raise InputError(where, f"invalid YAML: {what}") from None


def load_document(path, cap: int = MAX_INPUT_BYTES, under: Path | None = None, echo: bool = True):
    """The JSON (a ``.json`` name) or YAML document in the file ``path``; InputError otherwise."""
    path = Path(path)
    text = decode(read_bytes(path, cap, under), shown(path))
    if path.suffix.lower() == ".json":
        return parse_json(text, shown(path))
    return parse_yaml(text, shown(path), echo)
