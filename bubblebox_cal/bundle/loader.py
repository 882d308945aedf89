"""`load_bundle(path)`: the box's entry point. A checked, validated bundle -> a rig in the rig frame.

Dependency-light on purpose (numpy, jsonschema, stdlib, the camera models): it runs on the box's computer and
never imports OpenCV, SciPy, mrcal or the calibration code.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from bubblebox_cal.bundle.errors import BundleNotValidatedError
from bubblebox_cal.bundle.format import read_bundle, rig_of
from bubblebox_cal.geometry.rig import Rig
from bubblebox_core.errors import InputError


@dataclasses.dataclass(frozen=True)
class BundleInfo:
    """What a loaded bundle says about itself. `water_at_calibration` is the bundle's `water` section."""
    path: Path
    bundle_id: str
    sha256: str
    verdict: str
    reason: str
    created_utc: str
    water_at_calibration: dict
    validation: dict
    provenance: dict
    acquisition: dict
    document: dict = dataclasses.field(repr=False)


@dataclasses.dataclass(frozen=True)
class BundleRig(Rig):
    """A `Rig` from a bundle: `project(name, points_rig)`, `backproject(name, pixels)` in the rig frame (m).

    `water_index` is the refractive index of the outer medium currently applied to the housings (the
    calibration water until `with_water` is called).
    """
    info: BundleInfo | None = None
    water_index: float | None = None
    water: object = None

    @property
    def verdict(self) -> str:
        return self.info.verdict

    def with_water(self, water) -> "BundleRig":
        """The same rig for other water: a refractive index, or an object with `refractive_index`
        (attribute or method, e.g. `water.WaterConditions`). Only housings are affected."""
        if isinstance(water, (int, float)):
            n = float(water)
        else:
            attr = getattr(water, "refractive_index", None)
            if attr is None:
                raise TypeError("with_water: give a refractive index or an object with refractive_index, got "
                                f"{type(water).__name__}")
            n = float(attr() if callable(attr) else attr)
        if not 1.0 <= n <= 2.0:
            raise InputError(f"with_water: refractive index {n} is outside [1, 2]")
        cams = {k: c.with_outer_index(n) for k, c in self.cameras.items()}
        return dataclasses.replace(self, cameras=cams, water_index=n, water=water)

    def with_outer_index(self, n_outer: float) -> "BundleRig":
        return self.with_water(float(n_outer))


def load_bundle(path: str | os.PathLike, *, allow_unvalidated: bool = False,
                allow_failed: bool = False) -> BundleRig:
    """Read, check and open a bundle (a .json file or a directory holding bundle.json).

    Refuses (BundleError subclasses, messages name the file and the fix): unreadable or non-JSON files,
    unknown (newer) format versions, schema violations, checksum mismatches (corruption or hand edits),
    NOT_VALIDATED bundles unless `allow_unvalidated`, FAIL bundles unless `allow_failed`. Older format
    versions are migrated in memory.
    """
    doc, f = read_bundle(path)
    v = doc["validation"]
    if v["verdict"] == "NOT_VALIDATED" and not allow_unvalidated:
        raise BundleNotValidatedError(
            f"{f}: this bundle is NOT_VALIDATED ({v['reason']}); validate it with `bubblebox-cal validate "
            "BUNDLE --session SESSION` or pass allow_unvalidated=True for tests")
    if v["verdict"] == "FAIL" and not allow_failed:
        raise BundleNotValidatedError(f"{f}: this bundle FAILED validation ({v['reason']}); do not use it — "
                                      "recalibrate, or pass allow_failed=True to inspect it")
    rig = rig_of(doc, str(f))
    info = BundleInfo(path=f, bundle_id=doc["bundle_id"], sha256=doc["checksum"]["sha256"], verdict=v["verdict"],
                      reason=v["reason"], created_utc=doc["created_utc"], water_at_calibration=doc["water"],
                      validation=v, provenance=doc["provenance"], acquisition=doc["acquisition"], document=doc)
    return BundleRig(rig.cameras, rig.rig_from_camera, info=info,
                     water_index=float(doc["water"]["refractive_index"]))
