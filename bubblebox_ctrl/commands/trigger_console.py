"""`bubblebox-ctrl console`: an interactive line console to the trigger box, with history."""
from __future__ import annotations

import sys

from bubblebox_ctrl.commands._trigger import add_port, say_notes, session

HELP = "interactive protocol console to the trigger box (history with the arrow keys; Ctrl-D quits)"
JSON_OUTPUT = False


def add_arguments(p):
    add_port(p)


def run(args) -> int:
    from bubblebox_ctrl.trigger.box import DeviceError

    interactive = sys.stdin.isatty()
    if interactive:
        try:
            import readline  # noqa: F401 - enables line editing and history for input()
        except ImportError:
            pass
    with session(args) as box:
        if interactive:
            print(f"connected to {box.idn} at {args.port}; SCPI commands, e.g. TRIG:FREQ? — errors are shown as "
                  "ERR lines (read from SYST:ERR?) — Ctrl-D quits")
        while True:
            try:
                line = input("bb> " if interactive else "")
            except EOFError:
                break
            line = line.strip()
            if not line:
                continue
            try:
                r = box.command(line, timeout=max(args.timeout, 5.0))
                if r:
                    print(r)
            except DeviceError as e:
                print(f"ERR {e.code},\"{e.message}\"")
            for ev in box.events:
                print(ev)
            box.events.clear()
            say_notes(box)
    return 0
