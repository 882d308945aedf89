"""The calibration bundle document: build, seal (checksum), write atomically, read + migrate + validate.

A bundle is one JSON file (`bundle.json`); wherever a bundle path is expected, a directory holding
`bundle.json` is accepted too. Layout: docs/bundle-format.md; schema: schema/bundle-v2.schema.json.
Dependencies: numpy, jsonschema, stdlib (this module is imported by `load_bundle` on the box).
"""
from __future__ import annotations

import datetime as _dt
import functools
import getpass
import json
import os
import secrets
import socket
from pathlib import Path

from bubblebox_cal.bundle import canonical
from bubblebox_cal.bundle import world as _world
from bubblebox_cal.bundle.errors import BundleCorruptError, BundleError, BundleVersionError
from bubblebox_cal.bundle.migrations import CURRENT_VERSION, MIGRATIONS, detect_version
from bubblebox_cal.geometry.lenses.models import MODEL_NAMES
from bubblebox_cal.geometry.rig import Rig
from bubblebox_core import __version__
from bubblebox_core.atomic import atomic_write_bytes

FORMAT = "bubblebox-calibration-bundle"
FILE_NAME = "bundle.json"
VERDICTS = ("PASS", "WARN", "FAIL", "NOT_VALIDATED")
SCHEMA_DIR = Path(__file__).with_name("schema")


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


@functools.lru_cache(maxsize=None)
def schema(name: str = f"bundle-v{CURRENT_VERSION}.schema.json") -> dict:
    """A shipped JSON Schema (package data) by file name."""
    return json.loads((SCHEMA_DIR / name).read_text(encoding="utf-8"))


@functools.lru_cache(maxsize=None)
def _validator(name: str):
    import jsonschema

    s = schema(name)
    cls = jsonschema.validators.validator_for(s)
    cls.check_schema(s)
    return cls(s)


def schema_problems(doc: dict, name: str = f"bundle-v{CURRENT_VERSION}.schema.json") -> list[str]:
    """Human-readable schema violations (`field.path: message`), empty when `doc` is valid."""
    out = []
    for e in sorted(_validator(name).iter_errors(doc), key=lambda e: list(map(str, e.absolute_path))):
        where = ".".join(str(p) for p in e.absolute_path) or "(top level)"
        out.append(f"{where}: {e.message}")
    return out


def _plain(obj):
    """A JSON-native copy (numpy scalars/arrays -> Python numbers/lists); refuses NaN/inf."""
    def default(o):
        if hasattr(o, "tolist"):
            return o.tolist()
        if hasattr(o, "__fspath__"):
            return os.fspath(o)
        raise TypeError(f"not JSON serializable: {type(o).__name__}")
    return json.loads(json.dumps(obj, default=default, allow_nan=False))


def seal(doc: dict, schema_name: str = f"bundle-v{CURRENT_VERSION}.schema.json") -> dict:
    """A copy of `doc` with its content checksum (re)computed, after checking it against the schema (of the
    current version; a migration step seals against the schema of the version it produced)."""
    body = _plain({k: v for k, v in doc.items() if k != canonical.CHECKSUM_FIELD})
    body[canonical.CHECKSUM_FIELD] = {"algorithm": "sha256", "canonicalization": canonical.CANONICALIZATION,
                                      "sha256": canonical.content_sha256(body)}
    problems = schema_problems(body, schema_name)
    if problems:
        raise BundleError("bundle does not follow the schema: " + "; ".join(problems[:8]))
    return body


def make_bundle(rig, *, water, method: str, acquisition: dict | None = None, inputs: list | None = None,
                operator: str | None = None, notes: str | None = None, validation: dict | None = None,
                bundle_id: str | None = None, rig_description: str | None = None, world: dict | None = None,
                calibration_covariance: dict | None = None) -> dict:
    """A sealed bundle document from a `Rig`.

    calibration_covariance: the optional `calibration_covariance` section (`bundle.covariance.section`; the
    calibration's parameter covariance, which the reconstruction's error bars use); omitted when None.

    world: the `world` section (`world.section(...)`); default unknown (reconstruct then needs `--up auto`).

    water: refractive index (float) or a dict with at least `refractive_index` (the water the housings were
    calibrated in). inputs: [{"kind": "session"|"calibmar-camera"|..., "path": ..., "sha256": ...}].
    validation: a validation section (see validation.py); default NOT_VALIDATED.
    """

    for name, cam in rig.cameras.items():
        if cam.lens.name not in MODEL_NAMES:
            raise BundleError(f"camera {name}: lens model {cam.lens.name.split('_order=')[0]} is mrcal-only and "
                              "cannot go into a bundle (the box evaluates COLMAP models without mrcal: "
                              f"{', '.join(MODEL_NAMES)}); calibrate it with --model FULL_OPENCV or OPENCV")
    now = utc_now()
    if isinstance(water, (int, float)):
        water = {"refractive_index": float(water)}
    if hasattr(water, "to_dict") and not isinstance(water, dict):
        water = water_section(water)
    rig_d = {"frame": "rig", "cameras": rig.to_dict()["cameras"]}
    if rig_description:
        rig_d["description"] = rig_description
    try:
        op = operator if operator is not None else getpass.getuser()
    except (KeyError, OSError):  # no login name and no passwd entry (containers)
        op = None
    doc = {
        "format": FORMAT,
        "version": CURRENT_VERSION,
        "bundle_id": bundle_id or f"bb-{now[:19].replace('-', '').replace(':', '')}Z-{secrets.token_hex(3)}",
        "created_utc": now,
        "rig": rig_d,
        "world": dict(world) if world else dict(_world.UNKNOWN),
        "water": dict(water),
        "acquisition": dict(acquisition or {}),
        "provenance": {"software": {"name": "bubblebox", "version": __version__}, "created_utc": now,
                       "method": method, "operator": op, "host": socket.gethostname(), "notes": notes,
                       "inputs": list(inputs or []), "history": [{"event": "created", "utc": now,
                                                                   "method": method}]},
        "validation": validation or {"verdict": "NOT_VALIDATED",
                                     "reason": "not validated yet: run `bubblebox-cal validate`",
                                     "checks": []},
    }
    if calibration_covariance is not None:
        doc["calibration_covariance"] = dict(calibration_covariance)
    return seal(doc)


def water_section(w) -> dict:
    """The `water` section from a refractive index or an object with `refractive_index` (+ `to_dict`)."""
    if isinstance(w, (int, float)):
        return {"refractive_index": float(w)}
    n = w.refractive_index
    n = float(n() if callable(n) else n)
    d = {"refractive_index": n}
    if hasattr(w, "to_dict"):
        d["conditions"] = _plain(w.to_dict())
    return d


def with_validation(doc: dict, validation: dict) -> dict:
    """A re-sealed copy of `doc` with a new validation section (and a provenance history entry)."""
    new = {k: v for k, v in doc.items() if k != canonical.CHECKSUM_FIELD}
    new["validation"] = validation
    prov = dict(new["provenance"])
    prov["history"] = list(prov.get("history", [])) + [
        {"event": "validated", "utc": validation.get("validated_utc", utc_now()), "verdict": validation["verdict"]}]
    new["provenance"] = prov
    return seal(new)


def with_world(doc: dict, world: dict) -> dict:
    """A re-sealed copy of `doc` with a new `world` section (and a provenance history entry). The verdict is
    kept: the world frame does not change the rig the gates checked."""
    new = {k: v for k, v in doc.items() if k != canonical.CHECKSUM_FIELD}
    new["world"] = dict(world)
    prov = dict(new["provenance"])
    prov["history"] = list(prov.get("history", [])) + [
        {"event": "world-frame-set", "utc": utc_now(), "source": world["source"]}]
    new["provenance"] = prov
    return seal(new)


def bundle_file(path: str | os.PathLike) -> Path:
    """The JSON file of a bundle path: the path itself, or `PATH/bundle.json` for a directory."""
    p = Path(path)
    return p / FILE_NAME if p.is_dir() else p


def write_bundle(doc: dict, path: str | os.PathLike) -> Path:
    """Write a sealed bundle atomically. `path` ending in .json is the file; otherwise a directory gets
    `bundle.json`. Returns the file written."""

    problem = canonical.checksum_problem(doc)
    if problem:
        raise BundleCorruptError(f"refusing to write a bundle whose checksum is stale: {problem}; call seal()")
    p = Path(path)
    f = p if p.suffix.lower() == ".json" else p / FILE_NAME
    text = json.dumps(doc, indent=1, ensure_ascii=False, allow_nan=False) + "\n"
    return atomic_write_bytes(f, text.encode("utf-8"))


def parse_bundle(data: bytes, source: str = "bundle") -> dict:
    """Bytes of a bundle file -> the current-version document, checked: JSON, version (migrating older
    versions), schema, checksum. Raises BundleError subclasses naming `source`."""
    try:
        return _parse_bundle(data, source)
    except RecursionError:
        raise BundleError(f"{source}: JSON nested too deeply to be a bundle (a bundle is a few levels deep); "
                          "the file is damaged or not a bundle") from None


def _parse_bundle(data: bytes, source: str) -> dict:
    try:
        doc = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise BundleCorruptError(f"{source}: not UTF-8 text ({e}); the file is damaged — redeploy or re-export it")
    except json.JSONDecodeError as e:
        raise BundleCorruptError(f"{source}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg}); "
                                 "the file is truncated or damaged — redeploy or re-export it")
    if not isinstance(doc, dict):
        raise BundleError(f"{source}: a bundle is a JSON object, got {type(doc).__name__}")
    version = detect_version(doc)
    if version is None:
        raise BundleError(f"{source}: not a bubblebox calibration bundle (no 'format': '{FORMAT}' field)")
    if not isinstance(version, int) or isinstance(version, bool):
        raise BundleVersionError(f"{source}: field 'version' must be an integer, got {version!r}")
    if version > CURRENT_VERSION:
        raise BundleVersionError(f"{source}: bundle format version {version} is newer than this software "
                                 f"understands (up to {CURRENT_VERSION}); install a newer bubblebox here")
    while version < CURRENT_VERSION:
        if version not in MIGRATIONS:
            raise BundleVersionError(f"{source}: bundle format version {version} is unknown and cannot be "
                                     f"migrated (known: {sorted(MIGRATIONS)} -> {CURRENT_VERSION})")
        schema_name, integrity, migrate = MIGRATIONS[version]
        problems = schema_problems(doc, schema_name)
        if problems:
            raise BundleError(f"{source}: not a valid version-{version} bundle: " + "; ".join(problems[:8]))
        bad = integrity(doc)
        if bad:
            raise BundleCorruptError(f"{source}: {bad}; the file was corrupted or edited")
        doc = seal(migrate(doc), f"bundle-v{version + 1}.schema.json")
        version = detect_version(doc)
    # integrity first (a damaged or hand-edited file is reported as such), then the schema
    bad = canonical.checksum_problem(doc)
    if bad:
        raise BundleCorruptError(f"{source}: {bad}. Do not use it; redeploy or re-export the bundle "
                                 "(tools that change a bundle re-seal it)")
    problems = schema_problems(doc)
    if problems:
        raise BundleError(f"{source}: does not follow the bundle schema v{CURRENT_VERSION}: "
                          + "; ".join(problems[:8]) + " — fix the named fields or rebuild the bundle")
    return doc


def read_bundle(path: str | os.PathLike) -> tuple[dict, Path]:
    """Read and check a bundle (file or directory). Returns (current-version document, file path)."""
    f = bundle_file(path)
    try:
        data = f.read_bytes()
    except FileNotFoundError:
        raise BundleError(f"{f}: no such bundle file; give a bundle .json file or a directory with "
                          f"{FILE_NAME}") from None
    except OSError as e:
        raise BundleError(f"{f}: cannot read the bundle ({e.strerror})") from None
    return parse_bundle(data, str(f)), f


def rig_of(doc: dict, source: str = "bundle"):
    """The `Rig` of a checked bundle document."""

    try:
        return Rig.from_dict({"cameras": doc["rig"]["cameras"]}, source=f"{source}: rig")
    except (ValueError, KeyError) as e:
        raise BundleError(f"{source}: rig: {e}") from None


def short_id(doc: dict) -> str:
    """First 12 hex digits of the content checksum (names deployed copies)."""
    return doc[canonical.CHECKSUM_FIELD]["sha256"][:12]
