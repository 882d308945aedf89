"""`bubblebox-ctrl cameras`: list the GigE Vision / USB3 Vision cameras Aravis finds, optionally their settings."""
from __future__ import annotations

from bubblebox_core.cli import emit

HELP = "list (discover) the cameras Aravis finds; --settings reads each camera's current settings"


def add_arguments(p):
    p.add_argument("--settings", action="store_true", help="open each camera and read back its settings")


def run(args) -> int:
    from bubblebox_ctrl.cameras.aravis import CameraError, discover, open_camera

    devices = discover()
    rows = []
    for d in devices:
        row = d.to_dict()
        if args.settings:
            try:
                cam = open_camera(d.device_id, devices)
                row["settings"] = cam.read_settings()
                cam.close()
            except CameraError as e:
                row["error"] = str(e)
        rows.append(row)
    lines = [f"{len(rows)} camera(s)"]
    for r in rows:
        lines.append(f"  {r['device_id']}  serial {r['serial']}  {r['address']}  {r['vendor']} {r['model']} "
                     f"({r['protocol']})")
        if "settings" in r:
            s = r["settings"]
            lines.append(f"      {s['width']}x{s['height']} {s['pixel_format']}  exposure "
                         f"{s.get('exposure_s', float('nan')) * 1e3:.3f} ms  gain {s.get('gain')}  "
                         f"trigger {s.get('trigger_mode')}/{s.get('trigger_source')}")
        if "error" in r:
            lines.append(f"      error: {r['error']}")
    emit(args, {"cameras": rows}, "\n".join(lines))
    return 0
