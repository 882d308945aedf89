"""Provenance helpers: fingerprints of input sessions and the acquisition settings they were recorded with.

Used by `bundle import --session`, `validate --session` and the calibration workflows (which pass a session's
acquisition and fingerprint to `format.make_bundle`).
"""
from __future__ import annotations

import hashlib
import statistics
from pathlib import Path

from bubblebox_cal.bundle.errors import BundleError
from bubblebox_core.session import SessionError, open_session


def session_fingerprint(path) -> dict:
    """{kind: "session", path, sha256, files, bytes}: SHA-256 over the session's manifest, frame lists and the
    bytes of every image they name (relative path + NUL + content, sorted), so any changed frame changes it."""

    try:
        s = open_session(path)
    except SessionError as e:
        raise BundleError(str(e)) from None
    root = Path(s.root)
    files = sorted({p for p in root.glob("*.json") if p.name != "detections.json"}
                   | set(root.glob("*/frames.jsonl"))
                   | {Path(r.path) for c in s.cameras for r in s.frames(c)})
    h = hashlib.sha256()
    total = 0
    for p in files:
        data = p.read_bytes()
        total += len(data)
        try:
            rel = p.relative_to(root)
        except ValueError:
            rel = p
        h.update(str(rel).encode() + b"\0" + hashlib.sha256(data).digest())
    return {"kind": "session", "path": str(path), "sha256": h.hexdigest(), "files": len(files), "bytes": total}


def acquisition_from_session(path) -> dict:
    """The bundle's `acquisition` section from a session: trigger settings from its `meta.trigger`, and per
    camera the median `exposure_s` / `gain_db` of the frames that recorded them."""

    s = open_session(path)
    acq: dict = {}
    meta = s.manifest.get("meta") or {}
    trig = meta.get("trigger")
    if isinstance(trig, dict):
        acq["trigger"] = {k: trig[k] for k in ("source", "rate_hz", "strobe_s") if k in trig}
    for key in ("exposure_s", "gain_db"):
        per = {}
        for c in s.cameras:
            vals = [float(r.meta[key]) for r in s.frames(c) if isinstance(r.meta.get(key), (int, float))]
            if vals:
                per[c] = statistics.median(vals)
        if per:
            acq[key] = per
    pf = {s.camera_info(c).pixel_format for c in s.cameras}
    if len(pf) == 1:
        acq["pixel_format"] = pf.pop()
    return acq
