"""`bubblebox-ctrl session-info SESSION`: what a capture session holds and how far it got."""
from __future__ import annotations

from bubblebox_core.cli import emit
from bubblebox_core.session import open_session

HELP = "show a capture session's cameras, frame counts, state and synchronized sets"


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
    }
    lines = [f"session {s.root} ({doc['source']}, {s.state}, medium {s.medium})"]
    lines += [f"  {c}: {n} frames" for c, n in doc["cameras"].items()]
    lines.append(f"  synchronized sets: {doc['synchronized_frames']}")
    emit(args, doc, "\n".join(lines))
    return 0
