"""`bubblebox-ctrl status`: every setting of the trigger box as applied, and whether it is triggering."""
from __future__ import annotations

from bubblebox_ctrl.commands._trigger import add_port, open_box

HELP = "show the trigger box's settings (as applied) and state"


def add_arguments(p):
    add_port(p)


def run(args) -> int:
    from bubblebox_core.cli import emit

    with open_box(args) as box:
        doc = box.status()
        errs = box.errors()
    doc["errors"] = [{"code": c, "message": m} for c, m in errs]
    lines = [f"{doc['idn']} at {doc['url']}"]
    units = {"frequency": "Hz", "trigger_width": "s", "led_delay": "s", "led_width": "s", "time_s": "s"}
    for k, v in doc.items():
        if k not in ("idn", "url", "errors"):
            lines.append(f"  {k:14s} {v}{' ' + units[k] if k in units else ''}")
    lines += [f"  error {c}: {m}" for c, m in errs]
    emit(args, doc, "\n".join(lines))
    return 0
