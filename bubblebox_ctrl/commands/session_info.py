"""`bubblebox-ctrl session-info SESSION`: what a capture session holds and how far it got."""
from __future__ import annotations

from bubblebox_core.cli import emit
from bubblebox_core.session import open_session

HELP = "show a capture session's cameras, frame counts, state and synchronized sets; exit 1 if files are missing"


def add_arguments(p):
    p.add_argument("session", nargs="+", help="session folder, or one or two folders of images")


def run(args) -> int:
    s = open_session(args.session)
    doc = {
        "root": str(s.root),
        "source": s.manifest.get("source"),
        "state": s.state,
        "medium": s.medium,
        "cameras": {c: len(s.frames(c)) for c in s.cameras},
        "synchronized_frames": len(s.synchronized_frames()),
        "frames_written": s.manifest.get("frames_written"),
        "missing": s.missing,
    }
    lines = [f"session {s.root} ({doc['source']}, {s.state}, medium {s.medium})"]
    lines += [f"  {c}: {n} frames" for c, n in doc["cameras"].items()]
    lines.append(f"  synchronized sets: {doc['synchronized_frames']}")
    if s.missing:
        lines.append(f"  MISSING ({len(s.missing)}): written by the capture but not on disk:")
        lines += [f"    {m}" for m in s.missing[:50]]
        if len(s.missing) > 50:
            lines.append(f"    ... and {len(s.missing) - 50} more (--json lists all)")
    emit(args, doc, "\n".join(lines))
    return 1 if s.missing else 0
