"""One call for the calibration workflows and `make demo`: rig + observations -> validated, written bundle.

    doc, path = build_bundle(rig, out="demo-output/bundle", water=WaterConditions.tank_fresh_20c(),
                             method="calibration", observations=obs, board=board, session="SESSION")
    # then: deploy.deploy(path, deploy.parse_target("demo-output/box"))
"""
from __future__ import annotations

from bubblebox_cal.bundle.format import make_bundle, water_section, with_validation, write_bundle
from bubblebox_cal.bundle.provenance import acquisition_from_session, session_fingerprint
from bubblebox_cal.bundle.validation import load_profile, validate_observations
from bubblebox_core.errors import InputError


def build_bundle(rig, *, out, water, method: str, observations: dict | None = None, board=None,
                 session=None, profile=None, operator: str | None = None, notes: str | None = None,
                 inputs: list | None = None, acquisition: dict | None = None, world: dict | None = None,
                 calibration_covariance: dict | None = None):
    """Make a bundle of `rig`, validate it against `observations` of `board` when given (else it stays
    NOT_VALIDATED), record `session`'s fingerprint and acquisition settings, write it atomically to `out`.
    Returns (document, file path). `water`: refractive index, dict or WaterConditions. `world`: the bundle's
    world section (`bundle.world.section`; default unknown). `calibration_covariance`: the
    calibration's covariance section (`bundle.covariance.section`), carried for the reconstruction's error bars."""

    inputs = list(inputs or [])
    if session is not None:
        inputs.append(session_fingerprint(session))
        if acquisition is None:
            acquisition = acquisition_from_session(session)
    w = water if isinstance(water, dict) else water_section(water)
    doc = make_bundle(rig, water=w, method=method, acquisition=acquisition, inputs=inputs, operator=operator,
                      notes=notes, world=world, calibration_covariance=calibration_covariance)
    if observations is not None:
        if board is None:
            raise InputError("build_bundle: observations need the board they show")
        v = validate_observations(rig, observations, board, profile if isinstance(profile, dict)
                                  else load_profile(profile))
        if session is not None:
            v["session"] = {"session": str(session)}
        doc = with_validation(doc, v)
    return doc, write_bundle(doc, out)
