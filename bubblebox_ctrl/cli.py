"""`bubblebox-ctrl`: the instrument side (trigger box, cameras, capture, video sync)."""
from __future__ import annotations

from . import __version__
from .cli_common import run_cli

# (subcommand, module). Each module: HELP, add_arguments(parser), run(args) -> exit code.
COMMANDS: list[tuple[str, str]] = [
    ("session-info", "bubblebox_ctrl.commands.session_info"),
    ("cameras", "bubblebox_ctrl.commands.cameras"),
    ("capture", "bubblebox_ctrl.commands.capture"),
    ("sync-videos", "bubblebox_ctrl.commands.sync_videos"),
    ("status", "bubblebox_ctrl.commands.trigger_status"),
    ("set", "bubblebox_ctrl.commands.trigger_set"),
    ("start", "bubblebox_ctrl.commands.trigger_start"),
    ("stop", "bubblebox_ctrl.commands.trigger_stop"),
    ("flash", "bubblebox_ctrl.commands.trigger_flash"),
    ("save", "bubblebox_ctrl.commands.trigger_save"),
    ("console", "bubblebox_ctrl.commands.trigger_console"),
]


def main(argv=None) -> int:
    return quiet_on_closed_pipe(lambda: run_cli(
        "bubblebox-ctrl", "Bubble Box instrument control: trigger/LED box, GigE cameras, capture.",
        COMMANDS, __version__, argv))


def quiet_on_closed_pipe(fn) -> int:
    """Run fn(); if the reader of stdout went away (`| head -1`), stop quietly with 141 (128 + SIGPIPE) as
    Unix tools do, instead of a BrokenPipeError traceback."""
    import os
    import sys

    try:
        rc = fn()
        sys.stdout.flush()
        return rc
    except BrokenPipeError:
        # stdout is gone: point it at /dev/null so the interpreter's final flush does not complain again
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141


if __name__ == "__main__":
    raise SystemExit(main())
