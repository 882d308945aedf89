"""Calibration workflows on top of the one adjustment: housing, stereo extrinsics, correspondences.

Each returns a `CalibrationReport`: the adjustment result, the perspective-only fit on the same data for
comparison, warnings in words, and (stereo) the triangulation uncertainty at the corridor centre.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np

from bubblebox_cal.calibration.adjustment import Adjustment, AdjustmentResult, Estimate, View
from bubblebox_cal.calibration.diagnostics import explain_undetermined
from bubblebox_cal.calibration.initialization import initial_poses, scan_housing_lengths
from bubblebox_cal.calibration.parameters import fix_advice, select, split_spec
from bubblebox_cal.calibration.reproducible import opencv_single_thread
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.geometry.rig import Rig
from bubblebox_cal.geometry.triangulation import corridor_centre, triangulate_midpoint
from bubblebox_core.errors import InputError

MIN_VIEWS = 4
MIN_TILT_DEG = 10.0

# A parameter is reported as poorly determined (a warning suggesting --fix) when its standard deviation exceeds
# the fraction of its value or the physical scale below (whichever applies; docs/calibration.md has the table).
SIGMA_FRACTION = 0.10          # lengths (distance, thickness) and focal lengths: 10 % of the value
SIGMA_LENGTH_M = 0.010         # lengths without a scale of their own (dome centre, camera translation, a
                               # distance or thickness below 10 mm): 10 mm
SIGMA_ANGLE_RAD = np.radians(2.0)   # port normal angles and camera rotations
SIGMA_PP_FRACTION = 0.05       # principal point: 5 % of the image size


class DegenerateInputError(InputError):
    """The views cannot determine what was asked; the message says why and what to capture instead."""


@dataclasses.dataclass
class CalibrationReport:
    kind: str
    result: AdjustmentResult
    perspective: dict | None = None
    warnings: list[str] = dataclasses.field(default_factory=list)
    triangulation_std_m: float | None = None
    observed: dict | None = None        # camera -> (M,2) observed pixels, in the order of result.residuals
    corridor_centre_rig: np.ndarray | None = None
    trust: str | None = None
    notes: list[str] = dataclasses.field(default_factory=list)   # what the start did (not warnings)

    def to_json(self) -> dict:
        """result.json: `parameters[name].value` the absolute estimate (SI; angles rad), `.start` where it
        started, `.std` its standard deviation; `rms_px` the plain RMS at the solution
        (`bubblebox_core.residuals.rms_px`), the robust loss's own figures under `robust_loss`."""
        from bubblebox_core.residuals import RMS_DEFINITION

        r = self.result
        values = r.values or [float(v) for v in r.x]
        starts = r.starts or [float("nan")] * len(values)
        params = {n: {"value": float(v), "start": float(s0), "std": float(s)}
                  for n, v, s0, s in zip(r.parameter_names, values, starts, r.std) if not n.startswith("target_pose")}
        n_pts = sum(int(np.all(np.isfinite(x), axis=1).sum()) for x in r.residuals.values())
        doc = {
            "kind": self.kind,
            "rms_px": r.rms_px,
            "rms_definition": RMS_DEFINITION,
            "robust_loss": {"loss": r.loss, "f_scale_px": r.f_scale_px, "cost": r.robust_cost,
                            "rms_equivalent_px": float(np.sqrt(2.0 * r.robust_cost / max(n_pts, 1)))},
            "n_invalid_projections": r.n_invalid,
            "parameters": params,
            "cameras": {k: c.to_dict() for k, c in r.cameras.items()},
            "rig_from_camera": {k: T.tolist() for k, T in r.rig_from_camera.items()},
            "rig_from_target": {str(f): T.tolist() for f, T in r.rig_from_target.items()},
            "view_rms_px": {f"{c}/{f}": v for (c, f), v in r.view_rms.items()},
            "rank_deficient": r.rank_deficient,
            "warnings": self.warnings,
            "notes": self.notes,
            "solver": {"status": r.status, "nfev": r.nfev, "cost": r.cost,
                       "rejected_out_of_domain_steps": r.n_rejected_steps},
        }
        if self.perspective is not None:
            doc["perspective_comparison"] = self.perspective
        if self.trust:
            doc["trust"] = self.trust
        if self.triangulation_std_m is not None:
            doc["triangulation_std_at_corridor_centre_m"] = self.triangulation_std_m
            doc["corridor_centre_rig_m"] = self.corridor_centre_rig.tolist()
        return doc


def _scanned(cams: dict, views: Sequence[View], est: Estimate, notes: list[str]) -> dict:
    """The cameras with their free flat-port lengths moved to the best of a scan (see `scan_housing_lengths`)."""
    free = {c: n for c, n in (est.housing or {}).items() if n and c in cams}
    if not free:
        return cams
    cams, said = scan_housing_lengths(cams, views, free)
    notes += said
    return cams


def _observed(views: Sequence[View]) -> dict:
    return {c: np.concatenate([v.pixels for v in views if v.camera == c])
            for c in dict.fromkeys(v.camera for v in views)}


def _usable(start, warnings: list[str]) -> list[View]:
    if start.dropped:
        warnings.append(f"{len(start.dropped)} views dropped: " + "; ".join(start.dropped[:5]))
    return start.views


def _check_views(views: Sequence[View], cameras: Sequence[str]):
    for c in cameras:
        n = sum(1 for v in views if v.camera == c)
        if n < MIN_VIEWS:
            raise DegenerateInputError(f"camera {c}: {n} usable views; at least {MIN_VIEWS} are needed (20-40 "
                                       "views at varied tilt and distance, covering the whole image, are typical)")


def _tilt_check(cft: Mapping[tuple[str, int], np.ndarray], views: Sequence[View], warnings: list[str]):
    """Refuse all-fronto-parallel targets: housing and focal length are then not separable."""
    for c in sorted({v.camera for v in views}):
        tilts = []
        for v in views:
            if v.camera != c or np.ptp(v.object_points[:, 2]) > 1e-9:
                continue  # non-planar targets have no single tilt
            zt = cft[(c, v.frame)][:3, 2]  # target normal in the camera frame
            tilts.append(np.degrees(np.arccos(min(1.0, abs(zt[2])))))
        if tilts and max(tilts) < MIN_TILT_DEG:
            raise DegenerateInputError(
                f"camera {c}: every view of the board is nearly fronto-parallel (largest tilt {max(tilts):.1f}°); "
                f"tilt the board by 20-45° in several directions, or the housing and focal length cannot be told "
                "apart")
        if tilts and np.percentile(tilts, 75) < 2 * MIN_TILT_DEG:
            warnings.append(f"camera {c}: most views are nearly fronto-parallel (75th percentile tilt "
                            f"{np.percentile(tilts, 75):.1f}°); more tilted views would tighten the housing")


def _check_determined(result: AdjustmentResult):
    bad = [n for n in result.rank_deficient if not n.startswith("target_pose")]
    if bad:
        # a camera pose is held whole
        fix = list(dict.fromkeys(n.split("].")[0] + "]" if n.startswith("camera_pose[") else n for n in bad))
        raise DegenerateInputError(f"the views do not determine {', '.join(bad)}: hold them fixed with "
                                   f"{fix_advice(fix)}, or: {explain_undetermined(bad)}")


def sigma_warnings(result: AdjustmentResult) -> list[str]:
    """One warning per parameter whose standard deviation exceeds its documented scale (see SIGMA_*), with the
    `--fix` that would hold it."""
    out = []
    widths = {k: (c.width, c.height) for k, c in result.cameras.items()}
    values = result.values or list(result.x)
    for n, v, s in zip(result.parameter_names, values, result.std):
        if n.startswith("target_pose") or not np.isfinite(s):
            continue
        kind, rest = n.split("[", 1)
        key, p = rest.split("].", 1)
        limit, what = None, ""
        if kind in ("housing", "interface"):
            if p in ("normal_a", "normal_b"):
                limit, what = SIGMA_ANGLE_RAD, f"{np.degrees(SIGMA_ANGLE_RAD):.0f}°"
            elif p == "distance" or p.startswith("thickness_"):
                limit = SIGMA_FRACTION * abs(v) if abs(v) > SIGMA_LENGTH_M else SIGMA_LENGTH_M
                what = f"{SIGMA_FRACTION:.0%} of the value" if abs(v) > SIGMA_LENGTH_M else \
                    f"{SIGMA_LENGTH_M * 1e3:.0f} mm"
            elif p.startswith("centre_"):
                limit, what = SIGMA_LENGTH_M, f"{SIGMA_LENGTH_M * 1e3:.0f} mm"
        elif kind == "lens" and key in widths:
            if p in ("f", "fx", "fy"):
                limit, what = SIGMA_FRACTION * abs(v), f"{SIGMA_FRACTION:.0%} of the value"
            elif p in ("cx", "cy"):
                limit = SIGMA_PP_FRACTION * widths[key][0 if p == "cx" else 1]
                what = f"{SIGMA_PP_FRACTION:.0%} of the image size"
        elif kind == "camera_pose":
            limit, what = ((SIGMA_ANGLE_RAD, f"{np.degrees(SIGMA_ANGLE_RAD):.0f}°") if p.startswith("r")
                           else (SIGMA_LENGTH_M, f"{SIGMA_LENGTH_M * 1e3:.0f} mm"))
        if limit is not None and s > limit:
            out.append(f"{n} = {v:.6g} ± {s:.3g} is poorly determined by these views (σ above {what}): measure "
                       f"it and hold it ({fix_advice([n if kind != 'camera_pose' else f'camera_pose[{key}]'])}), "
                       "or add views that constrain it")
    return out


def _unsync_check(result: AdjustmentResult, views: Sequence[View], independent_rms, warnings: list[str]):
    """Frames where the cameras disagree: the joint fit (one target pose per frame) is much worse than each
    camera's own pose fit. Many such frames mean unsynchronized pairs or a rig that moved."""
    shared = sorted(f for f in {v.frame for v in views} if sum(1 for v in views if v.frame == f) >= 2)
    if not shared:
        return
    bad = []
    for f in shared:
        joint = max(result.view_rms[(v.camera, v.frame)] for v in views if v.frame == f)
        alone = max(independent_rms[(v.camera, v.frame)] for v in views if v.frame == f)
        if joint > 2.0 * alone + 0.5:
            bad.append(f)
    if len(bad) > 0.3 * len(shared):
        raise DegenerateInputError(
            f"{len(bad)} of {len(shared)} synchronized frames fit each camera alone but not together (joint view "
            "RMS > 2x the single-camera RMS + 0.5 px): the pairs look unsynchronized, or the rig moved during "
            "the session")
    if bad:
        warnings.append(f"frames {bad[:20]} fit each camera alone but not together (unsynchronized or a moving "
                        "board?); consider dropping them")


@opencv_single_thread()
def _perspective_fit(cameras: Mapping[str, Camera], views: Sequence[View], rig_from_camera, rig_from_target,
                     estimate_camera_poses: Sequence[str]) -> dict:
    """Best perspective model on the same data, by OpenCV: cv2.calibrateCamera (rational model, start from the
    in-air lens with the focal length scaled by n_water for flat ports) per camera, then cv2.stereoCalibrate with
    those intrinsics fixed over the synchronized views. Planar targets only (z = 0 in the target frame)."""
    import cv2

    planar = not any(np.ptp(v.object_points[:, 2]) > 1e-9 or abs(v.object_points[0, 2]) > 1e-9 for v in views)
    if not planar and estimate_camera_poses:
        return {"rms_px": None, "error": "the perspective stereo comparison needs a planar target"}
    try:
        return _perspective_fit_cv(cameras, views, estimate_camera_poses)
    except cv2.error as e:
        return {"rms_px": None, "error": f"OpenCV could not fit a perspective model: {str(e).strip()[:200]}"}


def _perspective_fit_cv(cameras, views, estimate_camera_poses) -> dict:
    import cv2
    flags = cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_USE_INTRINSIC_GUESS
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    out, Ks = {"model": "FULL_OPENCV (cv2.calibrateCamera, CALIB_RATIONAL_MODEL)", "per_camera_rms_px": {}}, {}
    for k, cam in cameras.items():
        vs = [v for v in views if v.camera == k]
        K = cam.lens.camera_matrix()
        if cam.housing is not None:
            K[:2, :2] *= cam.housing.paraxial_magnification()
        obj = [v.object_points.astype(np.float32) for v in vs]
        img = [v.pixels.astype(np.float32).reshape(-1, 1, 2) for v in vs]
        rms, K1, D1, _, _ = cv2.calibrateCamera(obj, img, (cam.width, cam.height), K, np.zeros(8), flags=flags,
                                                criteria=crit)
        Ks[k] = (K1, D1)
        out["per_camera_rms_px"][k] = float(rms)
        out.setdefault("cameras", {})[k] = LensModel.from_opencv(K1, D1.ravel()[:8], cam.width,
                                                                 cam.height).to_dict()
    names = list(cameras)
    if len(names) >= 2 and estimate_camera_poses:
        a, b = names[0], names[1]
        obj, ia, ib = [], [], []
        by = {(v.camera, v.frame): v for v in views}
        for f in sorted({v.frame for v in views}):
            va, vb = by.get((a, f)), by.get((b, f))
            if va is None or vb is None or va.ids is None or vb.ids is None:
                continue
            common, i0, i1 = np.intersect1d(va.ids, vb.ids, return_indices=True)
            if len(common) < 6:
                continue
            obj.append(va.object_points[i0].astype(np.float32))
            ia.append(va.pixels[i0].astype(np.float32).reshape(-1, 1, 2))
            ib.append(vb.pixels[i1].astype(np.float32).reshape(-1, 1, 2))
        if len(obj) < 3:
            return out | {"rms_px": None, "error": "too few synchronized views with shared corner ids"}
        rms, *_, R, T, _, _ = cv2.stereoCalibrate(obj, ia, ib, *Ks[a], *Ks[b], (cameras[a].width, cameras[a].height),
                                                  flags=cv2.CALIB_FIX_INTRINSIC | cv2.CALIB_RATIONAL_MODEL,
                                                  criteria=crit)
        out["rms_px"] = float(rms)
        cam_b_from_a = np.eye(4)
        cam_b_from_a[:3, :3], cam_b_from_a[:3, 3] = R, T.ravel()
        out["rig_from_camera"] = {a: np.eye(4).tolist(), b: poses.invert(cam_b_from_a).tolist()}
    else:
        w = [sum(len(v.pixels) for v in views if v.camera == k) for k in names]
        out["rms_px"] = float(np.sqrt(np.average([out["per_camera_rms_px"][k] ** 2 for k in names], weights=w)))
    return out


def _trust(refr_rms: float, persp: dict | None, n_residuals: int) -> str | None:
    """Which model to trust. The RMS of N residuals is known to ~1/sqrt(2N) relative; a perspective RMS more
    than 5 % (and 3 of those standard errors) above the refractive one is a measurably worse fit."""
    if not persp or persp.get("rms_px") is None:
        return None
    p = persp["rms_px"]
    margin = max(0.05, 3.0 / np.sqrt(2.0 * max(n_residuals, 1)))
    if p > refr_rms * (1.0 + margin):
        return (f"refractive: the perspective model fits {p / refr_rms:.2f}x worse ({p:.3f} px vs "
                f"{refr_rms:.3f} px); the housing's refraction is not absorbed by a perspective model")
    return (f"either: the perspective model fits as well ({p:.3f} px vs {refr_rms:.3f} px) over these views; "
            "check the caustic-check verdict for the working range before trusting it outside them")


def calibrate_housing(camera: Camera, views: Sequence[View], *, housing_params: Sequence[str] | None = None,
                      lens_params: Sequence[str] = (), compare_perspective: bool = True, estimate=None, fix=(),
                      loss: str = "soft_l1", progress=None) -> CalibrationReport:
    """Housing parameters of one camera from underwater views, in-air intrinsics given (or `lens_params` too).
    `estimate` / `fix` (names as in `parameters`, e.g. "housing,lens[cam0].fx") replace the two lists."""
    if camera.housing is None:
        raise InputError("the camera has no housing to calibrate; give the nominal port (flat or dome)")
    name = views[0].camera if views else "cam0"
    if any(v.camera != name for v in views):
        raise InputError("calibrate_housing takes the views of one camera")
    _check_views(views, [name])
    hp = tuple(housing_params or camera.housing.default_free_params)
    cams = {name: camera}
    if estimate is not None or fix:
        est, _ = select(cams, estimate if estimate is not None else "housing", fix, reference=name)
    else:
        est = Estimate(lens={name: lens_params}, housing={name: hp})
    warnings: list[str] = []
    notes: list[str] = []
    cams = _scanned(cams, views, est, notes)
    st = initial_poses(cams, views)
    views = _usable(st, warnings)
    _tilt_check(st.camera_from_target, views, warnings)
    adj = Adjustment(cams, views, st.rig_from_camera, st.rig_from_target, est)
    res = adj.solve(loss=loss, progress=progress)
    _check_determined(res)
    warnings += sigma_warnings(res)
    persp = _perspective_fit(cams, views, res.rig_from_camera, res.rig_from_target, ()) if compare_perspective else None
    return CalibrationReport("housing", res, persp, warnings, trust=_trust(res.rms_px, persp, sum(len(v.pixels) for v in views)),
                             observed=_observed(views), notes=notes)


def calibrate_stereo(cameras: Mapping[str, Camera], views: Sequence[View], *, refine_housings: bool = False,
                     housing_params: Mapping[str, Sequence[str]] | None = None,
                     lens_params: Mapping[str, Sequence[str]] | None = None,
                     compare_perspective: bool = True, n_samples: int = 200,
                     seed: int = 0, log=None, estimate=None, fix=(), ties: Sequence[Sequence[str]] = (),
                     loss: str = "soft_l1") -> CalibrationReport:
    """`rig_from_camera` of every camera (the first is the rig frame) from synchronized views of one target.
    `log(text)`, if given, is told each phase as it starts (progress for a person waiting). `estimate` / `fix`
    (names as in `parameters`) replace the other selections; `ties` are groups of cameras sharing one flat
    interface (estimated once, in the rig frame)."""
    say = log or (lambda text: None)
    names = list(cameras)
    if len(names) < 2:
        raise InputError("stereo calibration needs two or more cameras")
    _check_views(views, names)
    warnings: list[str] = []
    notes: list[str] = []
    hp = {}
    if refine_housings:
        for k, c in cameras.items():
            if c.housing is not None:
                hp[k] = tuple((housing_params or {}).get(k) or
                              c.housing.default_free_params)
    if estimate is not None or fix or ties:
        default = "pose" + (",housing" if refine_housings else "")
        est, _ = select(cameras, estimate if estimate is not None else default, fix, reference=names[0],
                        ties=ties)
    else:
        est = Estimate(lens=dict(lens_params or {}), housing=hp, camera_poses=names[1:])
    cameras = _scanned(dict(cameras), views, est, notes)
    say(f"initial poses from {len(views)} views")
    st = initial_poses(cameras, views, reference=names[0])
    views = _usable(st, warnings)
    _tilt_check(st.camera_from_target, views, warnings)
    adj = Adjustment(cameras, views, st.rig_from_camera, st.rig_from_target, est)
    say(f"bundle adjustment over {len(views)} views")
    res = adj.solve(loss=loss)
    _check_determined(res)
    warnings += sigma_warnings(res)
    _unsync_check(res, views, st.independent_rms, warnings)
    if compare_perspective:
        say("perspective-only fit on the same data")
    persp = _perspective_fit(cameras, views, res.rig_from_camera, res.rig_from_target, names[1:]) if compare_perspective else None
    rep = CalibrationReport("stereo", res, persp, warnings, trust=_trust(res.rms_px, persp, sum(len(v.pixels) for v in views)),
                            observed=_observed(views), notes=notes)
    try:
        centre = rig_corridor_centre(res.cameras, res.rig_from_camera)
    except ValueError as e:  # parallel principal rays: there is no corridor centre, the calibration stands
        centre = None
        rep.warnings.append(f"no corridor centre ({e}); the triangulation uncertainty there is not reported")
    rep.corridor_centre_rig = centre
    if n_samples > 0 and centre is not None:
        say(f"triangulation uncertainty at the corridor centre ({n_samples} samples)")
        rep.triangulation_std_m = triangulation_std(adj, res, centre, n_samples=n_samples, seed=seed)
    return rep


def solve_correspondences(cameras: Mapping[str, Camera], views: Sequence[View], estimate, fix=(), *,
                          ties: Sequence[Sequence[str]] = (), loss: str = "soft_l1",
                          compare_perspective: str = "auto") -> CalibrationReport:
    """Adjust what `estimate` names minus `fix` (groups, names and wildcards as in result.json, see
    `calibration.parameters`) from correspondences (any 3D target). `ties`: groups of cameras sharing one
    flat interface. `compare_perspective`: "auto" (when a housing parameter is poorly determined: can the data
    tell refraction from a perspective model at all?), "always" or "never"."""
    names = [k for k in cameras if any(v.camera == k for v in views)]
    if not names:
        raise InputError("no image refers to a camera in the file")
    cams = {k: cameras[k] for k in names}
    est, _ = select(cams, split_spec(estimate), fix, reference=names[0], ties=ties)
    warnings: list[str] = []
    notes: list[str] = []
    cams = _scanned(cams, views, est, notes)
    st = initial_poses(cams, views, reference=names[0])
    views = _usable(st, warnings)
    adj = Adjustment(cams, views, st.rig_from_camera, st.rig_from_target, est)
    res = adj.solve(loss=loss)
    _check_determined(res)
    sw = sigma_warnings(res)
    warnings += sw
    persp = None
    weak_housing = any(w.startswith(("housing[", "interface[")) for w in sw)
    if compare_perspective == "always" or (compare_perspective == "auto" and weak_housing):
        persp = _perspective_fit(cams, views, res.rig_from_camera, res.rig_from_target, est.camera_poses)
    trust = _trust(res.rms_px, persp, sum(len(v.pixels) for v in views)) if persp else None
    return CalibrationReport("solve", res, persp, warnings, observed=_observed(views), trust=trust, notes=notes)


def rig_corridor_centre(cameras: Mapping[str, Camera], rig_from_camera: Mapping[str, np.ndarray]) -> np.ndarray:
    """The rig-frame point nearest to the principal rays of the first two cameras: where they look together."""

    names = list(cameras)[:2]
    return corridor_centre(Rig({k: cameras[k] for k in names}, {k: rig_from_camera[k] for k in names}), *names)


def triangulation_std(adj: Adjustment, res: AdjustmentResult, point_rig: np.ndarray, *, n_samples: int = 200,
                      seed: int = 0) -> float:
    """RMS 3D spread (m) of the triangulated `point_rig` when the calibration parameters vary with their
    covariance (Monte Carlo): the calibration's share of the 3D uncertainty at that point."""
    names = adj.names[:2]
    px = {k: res.cameras[k].project(poses.transform(poses.invert(res.rig_from_camera[k]), point_rig[None]))
          for k in names}
    cam_cols = [i for i, n in enumerate(res.parameter_names) if not n.startswith("target_pose")]
    if not cam_cols:
        return 0.0
    C = res.covariance[np.ix_(cam_cols, cam_cols)]
    if not np.all(np.isfinite(C)):
        return float("inf")
    w, V = np.linalg.eigh((C + C.T) / 2)
    L = V * np.sqrt(np.maximum(w, 0))
    rng = np.random.default_rng(seed)
    pts = []
    for _ in range(n_samples):
        x = res.x.copy()
        x[cam_cols] += L @ rng.standard_normal(len(cam_cols))
        cams, Ts = adj.cameras_at(x), adj.camera_poses_at(x)
        rays = []
        for k in names:
            o, d = cams[k].backproject(px[k])
            rays += [poses.transform(Ts[k], o), poses.rotate(Ts[k], d)]
        pts.append(triangulate_midpoint(*rays)[0][0])
    pts = np.asarray(pts)
    return float(np.sqrt(np.mean(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1))))
