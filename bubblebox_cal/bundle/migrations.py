"""Schema evolution: `MIGRATIONS[v]` turns a version-`v` document into a version-`v+1` document.

A migration receives a document that has already passed the version-`v` schema and its version-`v` integrity
check, and returns the next version's document without a checksum (the reader seals and re-validates it).
Bundles are migrated in memory when read; the file on disk is never rewritten behind the user's back.
"""
from __future__ import annotations

import hashlib
import json

from bubblebox_cal.bundle import canonical
from bubblebox_cal.bundle.world import UNKNOWN
from bubblebox_cal.geometry.poses import invert
from bubblebox_core import __version__

CURRENT_VERSION = 2


def detect_version(doc: dict):
    """The format version of a parsed document, or None when it is not a bubblebox bundle at all."""
    if doc.get("format") == "bubblebox-calibration-bundle":
        return doc.get("version")
    if "bubblebox_bundle" in doc:  # the pre-release layout
        return doc["bubblebox_bundle"]
    return None


# ------------------------------------------------------------------------------------------ version 0
def v0_checksum_problem(doc: dict):
    """v0 kept sha256 = SHA-256 of json.dumps(everything but sha256, sort_keys=True) (no canonical form)."""
    body = {k: v for k, v in doc.items() if k != "sha256"}
    actual = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    if actual != doc["sha256"]:
        return f"its v0 sha256 field says {doc['sha256']} but the content hashes to {actual}"
    return None


def migrate_v0_to_v1(doc: dict) -> dict:
    """v0: cameras as a mapping with 16-number row-major `pose` = camera_from_rig, `size` = [w, h],
    `water_index`, boolean `validated` (no thresholds kept, so it becomes NOT_VALIDATED)."""
    import numpy as np

    cams = []
    for name, c in doc["cameras"].items():
        cam = {"name": name,
               "lens": {"model": c["model"], "parameters": list(c["params"]), "width": int(c["size"][0]),
                        "height": int(c["size"][1])},
               "rig_from_camera": invert(np.asarray(c["pose"], float).reshape(4, 4)).tolist()}
        if c.get("housing"):
            cam["housing"] = c["housing"]
        cams.append(cam)
    created = doc.get("created") or "1970-01-01T00:00:00Z"
    was = "validated" if doc.get("validated") else "not validated"
    return {
        "format": "bubblebox-calibration-bundle",
        "version": 1,
        "bundle_id": "v0-" + doc["sha256"][:12],
        "created_utc": created,
        "rig": {"frame": "rig", "cameras": cams},
        "water": {"refractive_index": float(doc.get("water_index", 1.333)), "source": "v0 water_index"},
        "acquisition": {},
        "provenance": {
            "software": {"name": "bubblebox", "version": __version__},
            "created_utc": created, "method": "migrated from bundle format v0", "operator": None,
            "notes": None, "inputs": [{"kind": "bundle-v0", "sha256": doc["sha256"]}],
            "history": [{"event": "migrated", "from_version": 0, "to_version": 1}]},
        "validation": {"verdict": "NOT_VALIDATED",
                       "reason": f"migrated from format v0 ({was} there, without recorded thresholds); "
                                 "run `bubblebox-cal validate` against a session", "checks": []},
    }


# ------------------------------------------------------------------------------------------ version 1
def v1_checksum_problem(doc: dict):
    """v1 kept the RFC 8785 content checksum of the current format."""

    return canonical.checksum_problem(doc)


def migrate_v1_to_v2(doc: dict) -> dict:
    """v2 adds the `world` section (world_from_rig, source, uncertainty); a v1 bundle's world is unknown. The
    verdict is kept: v1 recorded its thresholds, and the rig did not change."""

    new = {k: v for k, v in doc.items() if k != "checksum"}
    new["version"] = 2
    new["world"] = dict(UNKNOWN)
    prov = dict(new["provenance"])
    prov["history"] = list(prov.get("history", [])) + [
        {"event": "migrated", "from_version": 1, "to_version": 2, "world": "unknown"}]
    new["provenance"] = prov
    return new


# `MIGRATIONS[v]`: (schema file of version v, integrity check of version v, migration v -> v+1)
MIGRATIONS = {
    0: ("bundle-v0.schema.json", v0_checksum_problem, migrate_v0_to_v1),
    1: ("bundle-v1.schema.json", v1_checksum_problem, migrate_v1_to_v2),
}
