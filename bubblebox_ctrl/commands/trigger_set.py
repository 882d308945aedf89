"""`bubblebox-ctrl set FREQ=120 LED_WIDTH=2ms ...`: change settings, all or none; each is read back and checked."""
from __future__ import annotations

from bubblebox_core.errors import InputError
from bubblebox_ctrl.commands._trigger import add_port, session
from bubblebox_ctrl.trigger import protocol as P


def _num(v) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:g}"


def _names() -> str:
    """One line per setting, from the generated protocol tables."""
    by_name: dict[str, list[str]] = {}
    for alias, name in P.ALIASES.items():
        by_name.setdefault(name, []).append(alias)
    out = []
    for name, aliases in by_name.items():
        c = P.COMMANDS[P.SETTINGS[name]]
        if c.type == "bool":
            what = f"ON/OFF, default {'ON' if c.default else 'OFF'}"
        elif c.type == "bits":
            what = f"{c.minimum}-{c.maximum} bits of 0/1, default {c.default}"
        else:
            what = f"{_num(c.minimum)}..{_num(c.maximum)} {P.UNITS[name]}".rstrip() + f", default {_num(c.default)}"
        out.append(f"  {'/'.join(aliases):26s} {what}: {c.help.split(';')[0].split(' (')[0]}")
    return "\n".join(out)


HELP = "change trigger-box settings, all or none (FREQ=120 LED_WIDTH=2ms LED_DELAY=-0.5ms LED=ON BURST=600 ...)"
DESCRIPTION = HELP + f"""

Names:
{_names()}

Values take units: 2ms, 100us, 0.1kHz. Settings are applied at a frame boundary and read back. If the firmware
refuses one (out of range, or an inconsistent combination), the others are put back as they were and nothing
changes (exit 1). A reset of the box during the sequence is detected and the whole set re-applied. `save`
stores them."""


def add_arguments(p):
    add_port(p)
    p.add_argument("settings", nargs="+", metavar="NAME=VALUE")


def run(args) -> int:
    from bubblebox_core.cli import emit
    from bubblebox_ctrl.trigger.box import SettingsRefused, parse_value

    todo = {}
    for item in args.settings:
        name, sep, text = item.partition("=")
        key = P.ALIASES.get(name.strip().upper())
        if not sep or key is None:
            raise InputError(f"{item!r}: expected NAME=VALUE with NAME one of {', '.join(sorted(P.ALIASES))}")
        try:
            todo[key] = parse_value(text, P.COMMANDS[P.SETTINGS[key]].type)
        except ValueError as e:
            raise InputError(f"{name}: {e}") from None
    name_of = {h: n for n, h in P.SETTINGS.items()}
    with session(args) as box:
        try:
            got = box.apply(todo)
        except SettingsRefused as e:
            refused = {name_of[h]: {"code": d.code, "message": d.message, "asked": todo[name_of[h]]}
                       for h, d in e.refused.items()}
            text = "\n".join(f"{n} = {r['asked']!r} refused: {r['code']} {r['message']}" for n, r in refused.items())
            text += "\n" + ("could not restore: " + ", ".join(f"{name_of[h]} (now {v!r})"
                                                              for h, v in e.unrestored.items())
                            if e.unrestored else "nothing was changed")
            emit(args, {"applied": {}, "refused": refused,
                        "unrestored": {name_of[h]: v for h, v in e.unrestored.items()}, "resets": box.resets}, text)
            return 1
        applied = {name_of[h]: v for h, v in got.items()}
        emit(args, {"applied": applied, "resets": box.resets}, "\n".join(f"{k} = {v}" for k, v in applied.items()))
    return 0
