"""Shared CLI plumbing for `bubblebox-cal` and `bubblebox-ctrl`.

Exit codes: 0 ok, 1 check failed, 2 usage or input error (`bubblebox_core.errors`), 70 an internal error
(a bug: one line on stderr, the traceback in a file named there), 130 interrupted, 141 stdout closed by
the reader. Each subcommand lives in its own module with
`HELP` (one line), `add_arguments(parser)` and `run(args) -> int`; heavy imports go inside `run` so that
`--help` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import tempfile
import traceback
from typing import Sequence

from bubblebox_core.errors import EXIT_CHECK_FAILED, EXIT_INTERNAL, EXIT_OK, EXIT_USAGE, BubbleboxError

EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE


def build_parser(prog: str, description: str, commands: Sequence[tuple[str, str]], version: str):
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--version", action="version", version=f"{prog} {version}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in commands:
        mod = importlib.import_module(module_name)
        p = sub.add_parser(name, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        if getattr(mod, "JSON_OUTPUT", True):
            p.add_argument("--json", action="store_true", help="print a JSON document for scripts")
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def run_cli(prog: str, description: str, commands, version: str, argv=None) -> int:
    parser = build_parser(prog, description, commands, version)
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        rc = args._run(args)
        sys.stdout.flush()
    except BubbleboxError as e:
        word = "check failed" if e.exit_code == EXIT_CHECK_FAILED else "error"
        print(f"{prog}: {word}: {e}", file=sys.stderr)
        return e.exit_code
    except BrokenPipeError:
        # the reader went away (`| head -1`): stop quietly with the status of a tool killed by SIGPIPE, as
        # Unix tools do, so that `set -o pipefail` still sees the output was cut
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except OSError as e:
        if e.filename is None:
            return _internal_error(prog, e)
        print(f"{prog}: error: {e.filename}: {e.strerror or e}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as e:  # noqa: BLE001 - the one place a bug is turned into a report
        return _internal_error(prog, e)
    return EXIT_OK if rc is None else int(rc)


def _silence_stdout() -> None:
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def _internal_error(prog: str, e: BaseException) -> int:
    """One line on stderr, the whole traceback in a file: no traceback reaches the user's terminal."""
    text = "".join(traceback.format_exception(e))
    where = None
    try:
        fd, where = tempfile.mkstemp(prefix=f"{prog}-traceback-", suffix=".txt")
        with os.fdopen(fd, "w") as f:
            f.write(f"{prog} {' '.join(sys.argv[1:])}\n\n{text}")
    except OSError:
        where = None
    detail = f"{type(e).__name__}: {e}".splitlines()[0][:300]
    tail = f"; the traceback is in {where}" if where else ""
    print(f"{prog}: internal error ({detail}){tail}. Please report it with that file.", file=sys.stderr)
    return EXIT_INTERNAL


def emit(args, document: dict, text: str | None = None) -> None:
    """Print `document` as JSON when --json was given, else `text` (or a readable dump of the document)."""
    if getattr(args, "json", False):
        json.dump(document, sys.stdout, indent=2, default=_json_default)
        sys.stdout.write("\n")
    else:
        print(text if text is not None else json.dumps(document, indent=2, default=_json_default))


def _json_default(o):
    try:
        import numpy as np
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    if hasattr(o, "__fspath__"):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")
