"""`bubblebox-ctrl console`: an interactive line console to the trigger box, with history."""
from __future__ import annotations

import sys

from bubblebox_ctrl.commands._trigger import add_port, open_box

HELP = "interactive protocol console to the trigger box (history with the arrow keys; Ctrl-D quits)"
JSON_OUTPUT = False


def add_arguments(p):
    add_port(p)


def run(args) -> int:
    from bubblebox_ctrl.trigger.box import DeviceError, TriggerBoxError

    interactive = sys.stdin.isatty()
    if interactive:
        try:
            import readline  # noqa: F401 - enables line editing and history for input()
        except ImportError:
            pass
    with open_box(args) as box:
        if interactive:
            print(f"connected to {box.idn} at {args.port}; protocol commands, e.g. TRIG:FREQ? — Ctrl-D quits")
        while True:
            try:
                line = input("bb> " if interactive else "")
            except EOFError:
                break
            line = line.strip()
            if not line:
                continue
            try:
                print(box.command(line))
            except DeviceError as e:
                print(f"ERR {e.code},\"{e.message}\"")
            except TriggerBoxError as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
            for ev in box.events:
                print(ev)
            box.events.clear()
    return 0
