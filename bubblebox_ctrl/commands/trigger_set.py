"""`bubblebox-ctrl set FREQ=120 LED_WIDTH=2ms ...`: change settings; each is read back and checked."""
from __future__ import annotations

from bubblebox_core.errors import InputError
from bubblebox_ctrl.commands._trigger import ALIASES, add_port, open_box

HELP = "change trigger-box settings (FREQ=120 LED_WIDTH=2ms LED_DELAY=-0.5ms LED=ON BURST=600 ...)"
DESCRIPTION = HELP + """

Names: FREQ (Hz), WIDTH (trigger pulse, s), BURST (frames, 0 = free run), LED_DELAY (s, negative = before the
exposure), LED_WIDTH (s, <= 5 ms), LED (ON/OFF), DUTY (max LED duty cycle), PATTERN (sync-flash bits), HOLD
(frames per bit), EVENTS (ON/OFF). Values take units: 2ms, 100us, 0.1kHz. Settings are applied at a frame
boundary and read back; the firmware rejects inconsistent combinations (exit 1). `save` stores them."""


def add_arguments(p):
    add_port(p)
    p.add_argument("settings", nargs="+", metavar="NAME=VALUE")


def run(args) -> int:
    from bubblebox_core.cli import emit
    from bubblebox_ctrl.trigger import protocol as P
    from bubblebox_ctrl.trigger.box import SETTINGS, DeviceError, parse_value

    todo = []
    for item in args.settings:
        name, sep, text = item.partition("=")
        key = ALIASES.get(name.strip().upper())
        if not sep or key is None:
            raise InputError(f"{item!r}: expected NAME=VALUE with NAME one of {', '.join(sorted(ALIASES))}")
        try:
            todo.append((key, parse_value(text, P.COMMANDS[SETTINGS[key]].type)))
        except ValueError as e:
            raise InputError(f"{name}: {e}") from None
    applied = {}
    with open_box(args) as box:
        for key, value in todo:
            try:
                applied[key] = box.set(key, value)
            except DeviceError as e:
                emit(args, {"applied": applied, "error": {"setting": key, "code": e.code, "message": e.message}},
                     f"{key} = {value!r} refused: {e.code} {e.message}")
                return 1
    emit(args, {"applied": applied}, "\n".join(f"{k} = {v}" for k, v in applied.items()))
    return 0
