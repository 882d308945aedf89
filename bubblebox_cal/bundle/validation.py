"""Validation gates that need no calibration engine: a bundle's rig against board observations in
synchronized stereo frames.

Observations: `{camera: {frame: (ids (K,), pixels (K,2))}}` (pixels in OpenCV convention), the `Board` they
show, and the bundle's `Rig`. Each board corner seen by two cameras in the same frame is triangulated from the
two rays (`Rig.backproject`, midpoint of the common perpendicular, rig frame, metres). Checks:

| check | value | what it catches |
|---|---|---|
| reprojection_rms_px (per camera) | RMS of triangulated points projected back vs observed | inconsistent intrinsics / poses |
| epipolar_rms_m | RMS ray-ray distance of the corner pairs | a rig pose off across the epipolar plane |
| scale_error | |s - 1|, s = median per-frame least-squares scale of triangulated vs board distances | baseline length error, convergence error |
| coverage (per camera) | fraction of a 10 x 10 image grid holding observed corners | a check that saw too little of the image |
| uncertainty_centre_m | 1-sigma worst-axis triangulation error at the corridor centre for `pixel_sigma_px` | weak geometry |
| kfold_holdout_px | mean reprojection RMS of held-out frames after recalibrating without them (profile `kfold_folds` > 0; 0 = not run) | overfitting, an unstable or under-determined rig |

Thresholds live in a profile (JSON or TOML, see docs/bundle-format.md); the shipped ones are data files in
`bundle/profiles/` (`DEFAULT_PROFILE` = `bubblebox-default-v1.json`).
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np

from bubblebox_cal.bundle.format import utc_now
from bubblebox_cal.geometry.triangulation import corridor_centre, triangulate_pixels
from bubblebox_core.errors import InputError
from bubblebox_core.jsonio import read_versioned_json
from bubblebox_core.residuals import rms_px

PROFILE_DIR = Path(__file__).with_name("profiles")
PROFILE_FORMAT = "bubblebox-validation-profile"
DEFAULT_PROFILE_NAME = "bubblebox-default-v1"


def shipped_profiles() -> dict[str, Path]:
    """The profiles shipped with bubblebox (`bundle/profiles/NAME.json`): the registry of named profiles."""
    return {p.stem: p for p in sorted(PROFILE_DIR.glob("*.json"))}


def _shipped(name: str) -> dict:
    d = read_versioned_json(shipped_profiles()[name], PROFILE_FORMAT, 1, error=ProfileError,
                            what="validation profile")
    return {k: v for k, v in d.items() if k not in ("format", "version", "comment")}


RANK = {"PASS": 0, "NOT_RUN": 0, "WARN": 1, "FAIL": 2}


class ProfileError(InputError):
    """A validation profile file that cannot be used; the message names the file and the field."""


DEFAULT_PROFILE = _shipped(DEFAULT_PROFILE_NAME)


def load_profile(path=None, overrides: dict | None = None) -> dict:
    """DEFAULT_PROFILE, updated from a shipped profile name or a JSON or TOML file (only the keys it gives),
    then `overrides`."""
    prof = copy.deepcopy(DEFAULT_PROFILE)
    sources = []
    if path is not None and str(path) in shipped_profiles():
        sources.append((str(path), _shipped(str(path))))
    elif path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as e:
            raise ProfileError(f"{p}: cannot read the validation profile ({e.strerror})") from None
        except UnicodeDecodeError:
            raise ProfileError(f"{p}: not a text file; a validation profile is JSON or TOML") from None
        try:
            if p.suffix.lower() == ".toml":
                import tomllib

                d = tomllib.loads(text)
            else:
                d = json.loads(text)
        except (ValueError, RecursionError) as e:  # tomllib.TOMLDecodeError and JSONDecodeError are ValueErrors
            raise ProfileError(f"{p}: not valid {'TOML' if p.suffix.lower() == '.toml' else 'JSON'} ({e})") from None
        sources.append((str(p), d))
    if overrides:
        sources.append(("overrides", overrides))
    for src, d in sources:
        if not isinstance(d, dict):
            raise ProfileError(f"{src}: a profile is a mapping")
        for k, v in d.items():
            if k == "thresholds":
                if not isinstance(v, dict):
                    raise ProfileError(f"{src}: field 'thresholds' must be a table of checks")
                for name, t in v.items():
                    if name not in prof["thresholds"]:
                        raise ProfileError(f"{src}: thresholds.{name} is unknown; known: "
                                           f"{', '.join(prof['thresholds'])}")
                    if not isinstance(t, dict):
                        raise ProfileError(f"{src}: thresholds.{name} must be a table like "
                                           f"{prof['thresholds'][name]}")
                    for bound, x in t.items():
                        if bound not in prof["thresholds"][name]:
                            raise ProfileError(f"{src}: thresholds.{name}.{bound} is unknown; use "
                                               f"{', '.join(prof['thresholds'][name])}")
                        if isinstance(x, bool) or not isinstance(x, (int, float)) or x != x:
                            raise ProfileError(f"{src}: thresholds.{name}.{bound} must be a number, got {x!r}")
                        prof["thresholds"][name][bound] = float(x)
            elif k in prof:
                prof[k] = _profile_value(src, k, v)
            else:
                raise ProfileError(f"{src}: field {k!r} is unknown; known: {', '.join(prof)}")
    if not float(prof["pixel_sigma_px"]) > 0:
        raise ProfileError("profile: pixel_sigma_px must be > 0")
    return prof


def _profile_value(src, k, v):
    """A top-level profile value checked against the kind of its default."""
    import math

    def number(x):
        return not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(x)
    if k == "name":
        ok = isinstance(v, str)
    elif k == "pixel_sigma_px":
        ok = number(v) and v > 0
    elif k in ("min_points", "kfold_folds"):
        ok = number(v) and v == int(v) and v >= 0
        v = int(v) if ok else v
    elif k == "coverage_grid":
        ok = isinstance(v, list) and len(v) == 2 and all(number(x) and x == int(x) and 1 <= x <= 1000 for x in v)
    elif k == "corridor_centre_rig_m":
        ok = v is None or (isinstance(v, list) and len(v) == 3 and all(number(x) for x in v))
    else:
        ok = True
    if not ok:
        raise ProfileError(f"{src}: field {k!r} = {v!r} is not valid (default: {DEFAULT_PROFILE[k]!r})")
    return v


# ---------------------------------------------------------------------------------------- geometry


def centre_uncertainty(rig, cam_a: str, cam_b: str, X, sigma_px: float, step_px: float = 0.05):
    """1-sigma triangulation error (m) at rig point X: sqrt of the largest eigenvalue of
    sigma^2 J J^T, J = d(midpoint)/d(4 pixel coordinates) by central differences. NaN if X is not seen."""
    X = np.asarray(X, float).reshape(1, 3)
    ua, va = rig.project_valid(cam_a, X)
    ub, vb = rig.project_valid(cam_b, X)
    if not (va[0] and vb[0]):
        return float("nan"), (bool(va[0]), bool(vb[0]))
    base = np.r_[ua[0], ub[0]]
    steps = np.eye(4) * step_px
    P = np.concatenate([base + steps, base - steps])  # 8 perturbed pixel quadruples
    Y, _, ok = triangulate_pixels(rig, cam_a, P[:, :2], cam_b, P[:, 2:])
    if not ok.all():
        return float("nan"), (True, True)
    J = (Y[:4] - Y[4:]).T / (2 * step_px)  # (3, 4)
    cov = sigma_px ** 2 * J @ J.T
    return float(np.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0))), (True, True)


# ---------------------------------------------------------------------------------------- gates
def _status(value, t: dict) -> str:
    if value is None or not np.isfinite(value):
        return "FAIL"
    if "fail_above" in t and value > t["fail_above"] or "fail_below" in t and value < t["fail_below"]:
        return "FAIL"
    if "warn_above" in t and value > t["warn_above"] or "warn_below" in t and value < t["warn_below"]:
        return "WARN"
    return "PASS"


def _check(name, value, unit, thresholds, camera=None, why=None, fmt="{:.3g}"):
    t = thresholds[name]
    st = _status(value, t)
    v = None if value is None or not np.isfinite(value) else float(value)
    limit = ", ".join(f"{k.replace('_', ' ')} {fmt.format(x)}" for k, x in t.items())
    shown = "not measurable" if v is None else fmt.format(v) + (f" {unit}" if unit else "")
    reason = f"{name}{f' ({camera})' if camera else ''} = {shown} [{limit}]"
    if why and st != "PASS":
        reason += f": {why}"
    c = {"name": name, "status": st, "value": v, "unit": unit, "reason": reason,
         **{k: float(x) for k, x in t.items()}}
    if camera:
        c["camera"] = camera
    return c


def _pairs(observations, cam_a, cam_b):
    """(frame keys, ids, pixels a, pixels b) of the corners seen by both cameras in the same frame."""
    A, B = observations.get(cam_a, {}), observations.get(cam_b, {})
    frames, ids, pa, pb = [], [], [], []
    for fr in sorted(set(A) & set(B), key=str):
        ia, xa = np.asarray(A[fr][0]).reshape(-1), np.asarray(A[fr][1], float).reshape(-1, 2)
        ib, xb = np.asarray(B[fr][0]).reshape(-1), np.asarray(B[fr][1], float).reshape(-1, 2)
        common, ka, kb = np.intersect1d(ia, ib, return_indices=True)
        if common.size:
            frames.append(np.full(common.size, len(frames)))
            ids.append(common)
            pa.append(xa[ka])
            pb.append(xb[kb])
    if not frames:
        return np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(frames), np.concatenate(ids), np.concatenate(pa), np.concatenate(pb)


def _scale(frames, ids, X, board):
    """Median over frames of the least-squares scale of triangulated vs board inter-corner distances, and
    the RMS (m) of neighbour-distance errors."""
    P = board.corner_points()
    scales, neigh = [], []
    for f in np.unique(frames):
        m = frames == f
        if m.sum() < 3:
            continue
        x, k = X[m], ids[m]
        iu = np.triu_indices(k.size, 1)
        dm = np.linalg.norm(x[:, None] - x[None], axis=2)[iu]
        dt = np.linalg.norm(P[k][:, None] - P[k][None], axis=2)[iu]
        scales.append(np.dot(dm, dt) / np.dot(dt, dt))
        close = np.abs(dt - board.square_size) < 1e-9
        neigh.append(dm[close] - dt[close])
    if not scales:
        return float("nan"), float("nan"), 0
    ne = np.concatenate(neigh) if neigh else np.zeros(0)
    return float(np.median(scales)), float(np.sqrt(np.mean(ne ** 2))) if ne.size else float("nan"), len(scales)


def _coverage(observations, cam, lens, grid):
    gx, gy = int(grid[0]), int(grid[1])
    hit = np.zeros((gy, gx), bool)
    for ids, px in observations.get(cam, {}).values():
        px = np.asarray(px, float).reshape(-1, 2)
        if px.size == 0:
            continue
        cx = np.clip(((px[:, 0] + 0.5) / lens.width * gx).astype(int), 0, gx - 1)
        cy = np.clip(((px[:, 1] + 0.5) / lens.height * gy).astype(int), 0, gy - 1)
        hit[cy, cx] = True
    return float(hit.mean())


def validate_observations(rig, observations: dict, board, profile: dict | None = None,
                          cameras: tuple[str, str] | None = None) -> dict:
    """Run the gates on board observations -> a bundle `validation` section (verdict, reason, checks)."""

    prof = profile or load_profile()
    th = prof["thresholds"]
    cam_a, cam_b = cameras or tuple(rig.names[:2])
    if len(rig.names) < 2:
        raise InputError("validation needs a rig of at least two cameras")
    for c in (cam_a, cam_b):
        if c not in observations:
            raise InputError(f"no observations for camera {c!r} (have: {', '.join(map(str, observations))})")
    frames, ids, pa, pb = _pairs(observations, cam_a, cam_b)
    X, dist, ok = triangulate_pixels(rig, cam_a, pa, cam_b, pb)
    n_ok = int(ok.sum())
    checks = []
    data = {"cameras": [cam_a, cam_b], "synchronized_frames": int(len(np.unique(frames))) if frames.size else 0,
            "corner_pairs": int(frames.size), "triangulated": n_ok, "board": board.spec}
    if n_ok < int(prof["min_points"]):
        checks.append({"name": "triangulated_points", "status": "FAIL", "value": float(n_ok), "unit": "",
                       "fail_below": float(prof["min_points"]),
                       "reason": f"only {n_ok} corners were seen by both cameras in the same frames and "
                                 f"triangulated (need {prof['min_points']}): capture more synchronized views"})
    else:
        Xo, fo, io = X[ok], frames[ok], ids[ok]
        for cam, px in ((cam_a, pa[ok]), (cam_b, pb[ok])):
            proj = rig.project(cam, Xo)
            # the one RMS definition (residual length, bubblebox_core.residuals), as every command reports it
            c = _check("reprojection_rms_px", rms_px(px - proj), "px", th, cam,
                       "triangulated corners do not project back onto their detections")
            c["reason"] = c["reason"].replace(" px [", " px (residual length) [", 1)
            checks.append(c)
        checks.append(_check("epipolar_rms_m", float(np.sqrt(np.mean(dist[ok] ** 2))), "m", th, None,
                             "the two rays of a corner miss each other: the relative pose or a housing is off "
                             "across the epipolar plane"))
        s, neigh_rms, nfr = _scale(fo, io, Xo, board)
        c = _check("scale_error", abs(s - 1.0), "", th, None,
                   f"triangulated board distances are {100 * (s - 1):+.3f} % off the board's "
                   f"{board.square_size * 1e3:g} mm spacing: the baseline or the convergence angle is off")
        c.update(scale=s, neighbour_rms_m=neigh_rms, frames=nfr)
        checks.append(c)
    for cam in (cam_a, cam_b):
        checks.append(_check("coverage", _coverage(observations, cam, rig.cameras[cam].lens, prof["coverage_grid"]),
                             "", th, cam, "the board covered too little of the image for a meaningful check"))
    centre = prof.get("corridor_centre_rig_m")
    try:
        Xc = np.asarray(centre, float) if centre is not None else corridor_centre(rig, cam_a, cam_b)
        u, seen = centre_uncertainty(rig, cam_a, cam_b, Xc, float(prof["pixel_sigma_px"]))
        why = ("the corridor centre is not seen by " + " and ".join(c for c, s in zip((cam_a, cam_b), seen) if not s)
               if not all(seen) else "the camera geometry triangulates the corridor poorly")
    except ValueError as e:
        Xc, u, why = None, float("nan"), str(e)
    c = _check("uncertainty_centre_m", u, "m", th, None, why)
    c["centre_rig_m"] = None if Xc is None else np.asarray(Xc, float).tolist()
    c["pixel_sigma_px"] = float(prof["pixel_sigma_px"])
    checks.append(c)
    folds = int(prof.get("kfold_folds", 0) or 0)
    if folds <= 0:
        checks.append({"name": "kfold_holdout_px", "status": "NOT_RUN", "value": None, "unit": "px",
                       "reason": "k-fold cross-validation not requested (profile kfold_folds = 0; "
                                 "bubblebox-cal validate --kfold K)"})
    else:
        from bubblebox_cal.calibration.crossval import kfold_holdout

        try:
            kf = kfold_holdout(rig, observations, board, folds=folds, cameras=(cam_a, cam_b))
            c = _check("kfold_holdout_px", kf["held_out_rms_px"], "px", th, None,
                       "held-out frames reproject worse than the frames calibrated on: the calibration does not "
                       "generalize (too few or too similar views)")
            c.update(train_rms_px=kf["train_rms_px"], folds=folds)
        except ValueError as e:
            c = {"name": "kfold_holdout_px", "status": "WARN", "value": None, "unit": "px",
                 "reason": f"k-fold cross-validation could not run: {e}"}
        checks.append(c)
    return {**summarize(checks), "validated_utc": utc_now(), "profile": prof, "checks": checks, "data": data}


def summarize(checks: list) -> dict:
    """Verdict (worst status) and the reason in words."""
    worst = max((RANK[c["status"]] for c in checks), default=0)
    verdict = {0: "PASS", 1: "WARN", 2: "FAIL"}[worst]
    if verdict == "PASS":
        ran = [c for c in checks if c["status"] == "PASS"]
        reason = f"all {len(ran)} checks within thresholds"
    else:
        bad = [c["reason"] for c in checks if RANK[c["status"]] == worst]
        reason = "; ".join(bad)
    return {"verdict": verdict, "reason": reason}
