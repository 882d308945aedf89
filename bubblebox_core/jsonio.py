"""Reading the project's versioned JSON documents: parse, check `format` and `version`, name the file."""
from __future__ import annotations

import json
import os
from typing import Iterable

from bubblebox_core.errors import InputError


def parse_json_text(text: str, source: str, *, error: type[Exception] = InputError):
    """`text` parsed as JSON; a syntax error or nesting too deep to read names `source` and the line."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{source}: not valid JSON (line {e.lineno}: {e.msg})") from None
    except RecursionError:
        raise error(f"{source}: JSON nested too deeply to be a bubblebox file") from None


def read_json(path: str | os.PathLike, *, error: type[Exception] = InputError, what: str = "file"):
    """The JSON document in `path`; unreadable or invalid files raise `error` naming the file."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise error(f"{path}: is a folder, expected a {what}") from None
    except OSError as e:
        raise error(f"{path}: cannot read {what} ({e.strerror})") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file (expected a JSON {what})") from None
    return parse_json_text(text, str(path), error=error)


def check_header(doc, source: str, fmt: str, versions: int | Iterable[int], *,
                 error: type[Exception] = InputError) -> dict:
    """`doc` if it is an object whose `format` is `fmt` and whose `version` is one of `versions`."""
    if not isinstance(doc, dict):
        raise error(f"{source}: expected a JSON object with 'format': {fmt!r}, got {type(doc).__name__}")
    if doc.get("format") != fmt:
        raise error(f"{source}: field 'format' is {doc.get('format')!r}, expected {fmt!r}")
    allowed = (versions,) if isinstance(versions, int) else tuple(versions)
    if doc.get("version") not in allowed:
        readable = " or ".join(str(v) for v in allowed)
        raise error(f"{source}: field 'version' is {doc.get('version')!r}; this bubblebox reads version "
                    f"{readable} (a newer file needs a newer bubblebox)")
    return doc


def read_versioned_json(path: str | os.PathLike, fmt: str, versions: int | Iterable[int], *,
                        error: type[Exception] = InputError, what: str = "file") -> dict:
    """Read `path` and check its header (see `check_header`)."""
    return check_header(read_json(path, error=error, what=what), str(path), fmt, versions, error=error)


__all__ = ["parse_json_text", "read_json", "check_header", "read_versioned_json"]
