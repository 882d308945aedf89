"""Shared pieces of the trigger-box subcommands (status, set, start, stop, flash, save, console)."""
from __future__ import annotations

import os

DEFAULT_PORT = os.environ.get("BUBBLEBOX_TRIGGER", "/dev/ttyUSB0")
ALIASES = {  # CLI names (case-insensitive) -> TriggerBox setting names
    "FREQ": "frequency", "FREQUENCY": "frequency", "TRIG_WIDTH": "trigger_width", "WIDTH": "trigger_width",
    "BURST": "burst", "LED_DELAY": "led_delay", "LED_WIDTH": "led_width", "LED": "led", "LED_DUTY": "led_duty",
    "DUTY": "led_duty", "PATTERN": "sync_pattern", "SYNC_PATTERN": "sync_pattern", "HOLD": "sync_hold",
    "SYNC_HOLD": "sync_hold", "EVENTS": "events",
}


def add_port(p):
    p.add_argument("--port", default=DEFAULT_PORT,
                   help=f"pyserial URL of the trigger box (default $BUBBLEBOX_TRIGGER or {DEFAULT_PORT}); "
                        "e.g. /dev/ttyUSB0, socket://boxpc:7000, rfc2217://boxpc:7000")
    p.add_argument("--timeout", type=float, default=1.0, help="reply timeout, s (1)")
    p.add_argument("--boot-wait", type=float, default=3.0,
                   help="how long to wait for the boot banner after opening (Arduino reset on open), s (3)")


def open_box(args):
    from bubblebox_ctrl.trigger.box import TriggerBox

    return TriggerBox(args.port, timeout=args.timeout, boot_wait=args.boot_wait)


def simple(line_method: str, help_text: str):
    """A module body for a subcommand that sends one command (start, stop, flash, save)."""
    def add_arguments(p):
        add_port(p)

    def run(args) -> int:
        from bubblebox_core.cli import emit
        from bubblebox_ctrl.trigger.box import DeviceError

        with open_box(args) as box:
            try:
                getattr(box, line_method)()
            except DeviceError as e:
                emit(args, {"ok": False, "error": {"code": e.code, "message": e.message}}, str(e))
                return 1
            emit(args, {"ok": True, "command": line_method}, f"{line_method}: OK")
        return 0

    return help_text, add_arguments, run
