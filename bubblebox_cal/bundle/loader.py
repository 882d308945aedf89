"""`load_bundle(path)`: the box's entry point. A checked, validated bundle -> a rig in the rig frame.

Dependency-light on purpose (numpy, jsonschema, stdlib, the camera models): it runs on the box's computer and
never imports OpenCV, SciPy, mrcal or the calibration code.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from bubblebox_cal.bundle.errors import BundleNotValidatedError
from bubblebox_cal.bundle.format import read_bundle, rig_of
from bubblebox_cal.bundle.world import HOW_TO_SET, UNKNOWN, WorldFrameError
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
    world: dict = dataclasses.field(default_factory=lambda: dict(UNKNOWN))
    # the calibration's covariance section (`bundle.covariance`), None for a bundle made without one
    calibration_covariance: dict | None = None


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

    @property
    def world_from_rig(self) -> np.ndarray | None:
        """The bundle's world frame (4x4; +z up against gravity), None when the bundle does not know it."""
        T = self.info.world.get("world_from_rig") if self.info else None
        return None if T is None else np.asarray(T, float)

    def in_world(self, world_from_rig=None) -> Rig:
        """The same cameras with poses `world_from_camera` (this bundle's world frame, or the 4x4 given):
        every position the rig projects or back-projects is then in the world frame."""
        W = self.world_from_rig if world_from_rig is None else np.asarray(world_from_rig, float)
        if W is None:
            raise WorldFrameError(f"{self.info.path}: the bundle has no world frame (where up is); {HOW_TO_SET}")
        return Rig(dict(self.cameras), {k: W @ T for k, T in self.rig_from_camera.items()})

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
                      validation=v, provenance=doc["provenance"], acquisition=doc["acquisition"], document=doc,
                      world=doc["world"], calibration_covariance=doc.get("calibration_covariance"))
    return BundleRig(rig.cameras, rig.rig_from_camera, info=info,
                     water_index=float(doc["water"]["refractive_index"]))
