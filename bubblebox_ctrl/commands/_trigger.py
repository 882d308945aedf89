"""Shared pieces of the trigger-box subcommands (status, set, start, stop, flash, save, console)."""
from __future__ import annotations

import contextlib
import os
import sys

from bubblebox_core.arg_types import nonneg_float, positive_float

DEFAULT_PORT = os.environ.get("BUBBLEBOX_TRIGGER", "/dev/ttyUSB0")


def add_port(p):
    p.add_argument("--port", default=DEFAULT_PORT,
                   help=f"pyserial URL of the trigger box (default $BUBBLEBOX_TRIGGER or {DEFAULT_PORT}); "
                        "e.g. /dev/ttyUSB0, socket://boxpc:7000, rfc2217://boxpc:7000, spy:///dev/ttyUSB0")
    p.add_argument("--timeout", type=positive_float, default=1.0, help="reply timeout, s (1)")
    p.add_argument("--boot-wait", type=nonneg_float, default=3.0,
                   help="how long to keep asking while the box boots after opening (Arduino reset on open), s (3)")
    p.add_argument("--reconnect-timeout", type=nonneg_float, default=5.0,
                   help="how long to wait for a lost port to come back (unplugged cable, USB reset), s (5)")


def open_box(args):
    from bubblebox_ctrl.trigger.box import TriggerBox

    return TriggerBox(args.port, timeout=args.timeout, boot_wait=args.boot_wait,
                      reconnect_timeout=args.reconnect_timeout)


@contextlib.contextmanager
def session(args):
    """The box for one command (a lost or failing box is a TriggerBoxError: exit 2); resets are said on stderr."""
    box = open_box(args)
    try:
        yield box
    finally:
        say_notes(box)
        box.close()


def say_notes(box) -> None:
    for n in box.notes:
        print(f"bubblebox-ctrl: {n}", file=sys.stderr)
    box.notes.clear()


def simple(line_method: str, help_text: str):
    """A module body for a subcommand that sends one command (start, stop, flash, save)."""
    def add_arguments(p):
        add_port(p)

    def run(args) -> int:
        from bubblebox_core.cli import emit
        from bubblebox_ctrl.trigger.box import DeviceError

        with session(args) as box:
            try:
                getattr(box, line_method)()
            except DeviceError as e:
                emit(args, {"ok": False, "error": {"code": e.code, "message": e.message}}, str(e))
                return 1
            emit(args, {"ok": True, "command": line_method, "resets": box.resets}, f"{line_method}: OK")
        return 0

    return help_text, add_arguments, run
