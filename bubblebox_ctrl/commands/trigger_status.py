"""`bubblebox-ctrl status`: every setting of the trigger box as applied, whether it is triggering, its errors."""
from __future__ import annotations

from bubblebox_ctrl.commands._trigger import add_port, session

HELP = "show the trigger box's settings (as applied), state and queued errors (exit 1 if there are errors)"


def add_arguments(p):
    add_port(p)


def run(args) -> int:
    from bubblebox_core.cli import emit
    from bubblebox_ctrl.trigger import protocol as P

    with session(args) as box:
        doc = box.status()
        errs = box.errors()
        doc["power_on"] = box.power_on
        doc["resets"] = box.resets
    doc["errors"] = [{"code": c, "message": m} for c, m in errs]
    lines = [f"{doc['idn']} at {doc['url']}"]
    units = dict(P.UNITS, time_s="s")
    for k, v in doc.items():
        if k not in ("idn", "url", "errors"):
            u = units.get(k, "")
            lines.append(f"  {k:14s} {v}{' ' + u if u else ''}")
    lines += [f"  error {c}: {m}" for c, m in errs]
    if errs:
        lines.append(f"  {len(errs)} error(s) were queued in the box (read and cleared now)")
    emit(args, doc, "\n".join(lines))
    return 1 if errs else 0
