"""Perspective (in-air, intrinsic) calibration of one camera from board detections: OpenCV and mrcal backends.

Both backends take the same inputs (`observations` {frame: (corner ids, pixels)}, a `Board`, the image size)
and return the same `IntrinsicsResult`: the lens model, a mrcal `.cameramodel`, RMS and per-image / per-corner
residuals, outliers with the reason, `camera_from_board` poses, a coverage map, mrcal's projection uncertainty
at a given distance and plain-language advice.

RMS convention: the project's one definition (`bubblebox_core.residuals`): `rms_px` is the RMS residual
*length* over the inlier corners, px — OpenCV's figure, the same as housing / stereo / solve / validate.
`rms_px_per_axis` (= rms_px / sqrt(2), mrcal's `rms_reproj_error__pixels` without regularization) is reported
beside it, named as such; for Gaussian noise of sigma px per axis it tends to sigma. `rms_opencv_px` is what
cv2.calibrateCamera returned (OpenCV backend) or the same length figure (mrcal backend).

Degenerate models: a fitted lens whose radial map folds inside the image, whose radial coefficients are beyond
a real lens's bounds, or whose projection uncertainty exceeds 1 px at the working distance is refused in favour
of the next smaller model (FULL_OPENCV -> OPENCV -> PINHOLE), with the reason (`diagnostics.lens_model_problems`,
`IntrinsicsResult.model_refusals`); `keep_model=True` keeps it with a WARN.

Model names: our LensModel names (PINHOLE, OPENCV, FULL_OPENCV, OPENCV_FISHEYE) for the OpenCV backend; the
mrcal backend takes PINHOLE / OPENCV / FULL_OPENCV (= LENSMODEL_PINHOLE / _OPENCV4 / _OPENCV8) or any mrcal
name (LENSMODEL_OPENCV8, LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=100, or `splined`).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from bubblebox_cal.calibration import diagnostics
from bubblebox_cal.calibration.reproducible import opencv_single_thread
from bubblebox_cal.calibration.targets import Board
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.geometry.poses import matrix_from_rt, rt_from_matrix
from bubblebox_cal.io.camera_files import camera_file_dict
from bubblebox_core.atomic import atomic_write_bytes, atomic_write_json
from bubblebox_core.errors import InputError, MissingDependency, require_mrcal
from bubblebox_core.residuals import RMS_DEFINITION, rms_px

BACKENDS = ("opencv", "mrcal")
OPENCV_MODELS = ("PINHOLE", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE")
_ALIASES = {"RATIONAL": "FULL_OPENCV", "FISHEYE": "OPENCV_FISHEYE", "LENSMODEL_OPENCV8": "FULL_OPENCV",
            "LENSMODEL_OPENCV4": "OPENCV", "LENSMODEL_PINHOLE": "PINHOLE", "OPENCV8": "FULL_OPENCV",
            "OPENCV4": "OPENCV"}
_TO_MRCAL = {"PINHOLE": "LENSMODEL_PINHOLE", "OPENCV": "LENSMODEL_OPENCV4", "FULL_OPENCV": "LENSMODEL_OPENCV8"}
_FROM_MRCAL = {v: k for k, v in _TO_MRCAL.items()}


class CalibrationError(InputError):
    """The calibration cannot be made from these inputs; the message says why and what to do."""


@dataclasses.dataclass
class IntrinsicsResult:
    """What a calibration produced. Pixels in OpenCV convention; poses `camera_from_board` (4x4, metres)."""
    backend: str
    model: str                      # our LensModel name, or the mrcal name for splined models
    lens: LensModel | None          # None for models our LensModel does not hold (splined)
    mrcal_model: object | None      # mrcal.cameramodel (None for OPENCV_FISHEYE: mrcal has no such model)
    image_size: tuple[int, int]
    frames: list[int]               # frame of each view, in order
    camera_from_board: dict[int, np.ndarray]
    ids: dict[int, np.ndarray]
    pixels: dict[int, np.ndarray]
    residuals: dict[int, np.ndarray]  # observed - projected, px, (N,2) per frame
    inlier: dict[int, np.ndarray]     # (N,) bool per frame
    outliers: list[dict]             # {"frame", "id", "residual_px", "reason"}
    rms_px: float                    # RMS residual length over the inliers, px (bubblebox_core.residuals)
    rms_opencv_px: float
    opencv_flags: int | None = None
    uncertainty: dict | None = None   # {"distance_m", "grid_u", "grid_v", "stdev_px" (Ny,Nx), "max_px", ...}
    coverage: dict | None = None
    advice: list[str] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)
    findings: list = dataclasses.field(default_factory=list)      # diagnostics.Finding
    model_refusals: list[dict] = dataclasses.field(default_factory=list)  # {"model", "reasons", "rms_px"}

    @property
    def rms_px_per_axis(self) -> float:
        return self.rms_px / math.sqrt(2.0)

    @property
    def verdict(self) -> str:
        return diagnostics.verdict(self.findings)

    def per_image_rms(self) -> dict[int, float]:
        """RMS residual length over each image's inlier corners, px."""
        return {f: rms_px(self.residuals[f][self.inlier[f]]) for f in self.frames}

    def summary(self) -> dict:
        d = {"backend": self.backend, "model": self.model, "image_size": list(self.image_size),
             "views": len(self.frames), "corners": int(sum(len(v) for v in self.ids.values())),
             "outliers": len(self.outliers), "rms_px": self.rms_px, "rms_px_per_axis": self.rms_px_per_axis,
             "rms_definition": RMS_DEFINITION, "rms_opencv_px": self.rms_opencv_px,
             "per_image_rms_px": {str(k): v for k, v in self.per_image_rms().items()},
             "verdict": self.verdict, "findings": [f.to_dict() for f in self.findings],
             "model_refusals": self.model_refusals, "advice": self.advice, "notes": self.notes}
        if self.lens is not None:
            d["lens"] = self.lens.to_dict()
        if self.mrcal_model is not None:
            lm, p = self.mrcal_model.intrinsics()
            d["mrcal"] = {"lensmodel": lm, "intrinsics": np.asarray(p).tolist()}
        if self.uncertainty:
            d["uncertainty"] = {k: self.uncertainty[k] for k in ("distance_m", "max_px", "median_px",
                                                                  "centre_px")}
        if self.coverage:
            d["coverage"] = {k: self.coverage[k] for k in ("quarters", "fraction_cells_covered")}
        if self.opencv_flags is not None:
            d["opencv_flags"] = int(self.opencv_flags)
        return d


# ---------------------------------------------------------------------------------------------- inputs
def _check_inputs(observations: dict, board: Board, image_size, source: str, min_views: int = 3):
    if not observations:
        raise CalibrationError(f"{source}: no usable board detections (every image was not found, rejected "
                               "or unreadable); check --target against the printed board's margin label, and "
                               "the detections' reasons (`bubblebox-cal detect` lists them)")
    if len(observations) < min_views:
        raise CalibrationError(f"{source}: only {len(observations)} usable views; a calibration needs at least "
                               f"{min_views} (take 20-40 views, tilted, covering the whole image)")
    w, h = image_size
    for f, (ids, px) in observations.items():
        ids = np.asarray(ids)
        if ids.size and (ids.min() < 0 or ids.max() >= board.n_corners):
            raise CalibrationError(f"{source}: frame {f} has corner ids outside 0..{board.n_corners - 1}; the "
                                   f"detections were not made with {board.spec}")


def normalize_model(backend: str, model: str | None) -> str:
    """Canonical model name for a backend (CalibrationError if the backend cannot fit it)."""
    if backend not in BACKENDS:
        raise CalibrationError(f"backend {backend!r} unknown; use one of {BACKENDS}")
    m = (model or "FULL_OPENCV").strip()
    up = m.upper()
    m = _ALIASES.get(up, up if not up.startswith("LENSMODEL_SPLINED") else m)
    if backend == "opencv":
        if m not in OPENCV_MODELS:
            raise CalibrationError(f"model {model!r} is not an OpenCV-backend model; use one of {OPENCV_MODELS} "
                                   "(splined models need --backend mrcal)")
        return m
    if m in _TO_MRCAL:
        return m
    if m.upper() == "SPLINED":
        return "LENSMODEL_SPLINED_STEREOGRAPHIC"
    if m.startswith("LENSMODEL_SPLINED_STEREOGRAPHIC"):
        return m
    raise CalibrationError(f"model {model!r} is not a mrcal-backend model; use PINHOLE, OPENCV, FULL_OPENCV "
                           "(LENSMODEL_OPENCV8) or LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=.._Ny=.._fov_x_deg=.."
                           " (or 'splined'); OPENCV_FISHEYE needs --backend opencv")


def opencv_flags_for(model: str) -> int:
    """The cv2.calibrateCamera / cv2.fisheye.calibrate flags used for one of our models."""
    import cv2

    if model == "OPENCV_FISHEYE":
        return cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    if model == "PINHOLE":
        return (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST)
    if model == "OPENCV":
        return cv2.CALIB_FIX_K3
    return cv2.CALIB_RATIONAL_MODEL


def opencv_inputs(observations: dict, board: Board):
    """(frames, object points list (N,1,3) float32, image points list (N,1,2) float32) as OpenCV takes them."""
    P = board.corner_points()
    frames = sorted(observations)
    obj = [P[np.asarray(observations[f][0], int)].astype(np.float32).reshape(-1, 1, 3) for f in frames]
    img = [np.asarray(observations[f][1], float).astype(np.float32).reshape(-1, 1, 2) for f in frames]
    return frames, obj, img


# ------------------------------------------------------------------------------------------------ entry
def calibrate_intrinsics(observations: dict, board: Board, image_size, *, backend: str = "opencv",
                         model: str | None = None, source: str = "observations",
                         outlier_sigma: float = 5.0, uncertainty_distance_m: float | None = 1.0,
                         reject_outliers: bool = True, keep_model: bool = False,
                         labels: dict | None = None) -> IntrinsicsResult:
    """Calibrate one camera. `observations`: {frame: (ids (N,), pixels (N,2))}; `image_size` (width, height).

    `outlier_sigma`: the OpenCV backend drops corners whose residual exceeds this many robust sigmas and
    refits (mrcal uses its own rejection). `uncertainty_distance_m`: distance (m) of the uncertainty map (the
    working distance). A fitted model degenerate for the data (`diagnostics.lens_model_problems`) is refused in
    favour of the next smaller one unless `keep_model`; each refusal is in `model_refusals` and `notes`.
    `labels` {frame: image file} names the images in the findings.
    """
    model = normalize_model(backend, model)
    _check_inputs(observations, board, image_size, source)
    observations = {int(f): (np.asarray(i, int), np.asarray(p, float).reshape(-1, 2))
                    for f, (i, p) in observations.items()}
    res = _calibrate_one(observations, board, image_size, backend, model, outlier_sigma, reject_outliers,
                         uncertainty_distance_m)
    refusals, refused_notes = [], []
    while not keep_model and res.model in diagnostics.SMALLER_MODEL:
        probs = diagnostics.lens_model_problems(res.lens, res.uncertainty)
        if not probs:
            break
        smaller = diagnostics.SMALLER_MODEL[res.model]
        alt = _calibrate_one(observations, board, image_size, backend, smaller, outlier_sigma, reject_outliers,
                             uncertainty_distance_m)
        alt_probs = diagnostics.lens_model_problems(alt.lens, alt.uncertainty)
        codes = {c for c, _ in probs}
        # the smaller model replaces it only when it fits as well (RMS within the ~1/sqrt(2N) spread of an RMS of
        # N residuals, and 5 %): an impossible model (folding, absurd coefficients) then always goes, one only
        # too uncertain when the smaller one is better determined. A smaller model that fits worse is no cure (a
        # pinhole for a distorted lens whose fit folds just inside the image corners): the model stays, with the
        # degenerate-model WARN of the findings
        n = sum(int(v.sum()) for v in res.inlier.values())
        fits = alt.rms_px <= res.rms_px * (1.0 + max(0.05, 3.0 / math.sqrt(2.0 * max(n, 1))))
        u_big = (res.uncertainty or {}).get("max_px", math.inf)
        u_small = (alt.uncertainty or {}).get("max_px", math.inf)
        better = fits and (bool(codes & {"fold", "coefficients"}) or len(alt_probs) < len(probs)
                           or u_small < 0.8 * u_big)
        if not better:
            break
        refusals.append({"model": res.model, "reasons": [p for _, p in probs], "rms_px": res.rms_px,
                         "replaced_by": smaller, "replacement_rms_px": alt.rms_px})
        refused_notes.append(f"{res.model} refused: " + "; ".join(p for _, p in probs) +
                         f" (RMS {res.rms_px:.3g} px); {smaller} fitted instead (RMS {alt.rms_px:.3g} px). "
                         "Pass --keep-model to keep the larger model anyway")
        res = alt
    res.model_refusals = refusals
    res.notes[:0] = refused_notes
    res.advice = advice(res, board)
    res.findings = diagnostics.diagnose_intrinsics(res, labels=labels)
    return res


def _calibrate_one(observations, board, image_size, backend, model, outlier_sigma, reject_outliers,
                   uncertainty_distance_m) -> IntrinsicsResult:
    if backend == "opencv":
        res = _calibrate_opencv(observations, board, image_size, model, outlier_sigma, reject_outliers)
    else:
        res = _calibrate_mrcal(observations, board, image_size, model, reject_outliers)
    res.coverage = coverage_map(res)
    if uncertainty_distance_m and res.mrcal_model is not None:
        try:
            res.uncertainty = projection_uncertainty_map(res.mrcal_model, uncertainty_distance_m)
        except Exception as e:  # noqa: BLE001 - uncertainty is a diagnostic; say why it is missing
            res.notes.append(f"projection uncertainty not computed: {type(e).__name__}: {e}")
    elif uncertainty_distance_m and not any("projection uncertainty map" in n for n in res.notes):
        res.notes.append(f"projection uncertainty needs a mrcal model; {res.model} has none in mrcal")
    return res


# ----------------------------------------------------------------------------------------------- OpenCV
@opencv_single_thread()
def _calibrate_opencv(obs, board, image_size, model, outlier_sigma, reject_outliers) -> IntrinsicsResult:
    import cv2

    flags = opencv_flags_for(model)
    keep = {f: np.ones(len(obs[f][0]), bool) for f in obs}
    outliers: list[dict] = []
    for _ in range(4):  # fit, drop gross outliers, refit (converges in one or two rounds)
        sub = {f: (obs[f][0][keep[f]], obs[f][1][keep[f]]) for f in obs if keep[f].sum() >= 4}
        frames, objp, imgp = opencv_inputs(sub, board)
        w, h = image_size
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        try:
            if model == "OPENCV_FISHEYE":
                rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
                    [o.reshape(1, -1, 3).astype(np.float64) for o in objp],
                    [i.reshape(1, -1, 2).astype(np.float64) for i in imgp], (w, h), None, None,
                    flags=flags, criteria=crit)
                lens = LensModel.from_opencv(K, D.reshape(-1), w, h, fisheye=True)
            else:
                rms, K, D, rvecs, tvecs = cv2.calibrateCamera(objp, imgp, (w, h), None, None, flags=flags)
                d = np.zeros(8)
                D = D.reshape(-1)
                d[:min(8, D.size)] = D[:8]
                if model == "FULL_OPENCV":
                    lens = LensModel("FULL_OPENCV", np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], d], w, h)
                elif model == "OPENCV":
                    lens = LensModel("OPENCV", np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], d[:4]], w, h)
                else:
                    lens = LensModel("PINHOLE", np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], w, h)
        except cv2.error as e:
            raise CalibrationError(f"OpenCV could not calibrate {model} from {len(frames)} views: "
                                   f"{str(e).strip().splitlines()[-1]}; check the board spec and the views")
        poses = {f: matrix_from_rt(np.asarray(r).reshape(3), np.asarray(t).reshape(3))
                 for f, r, t in zip(frames, rvecs, tvecs)}
        resid = {}
        for f in frames:
            resid[f] = obs[f][1] - _project_opencv(lens, board.corner_points()[obs[f][0]], poses[f])
        if not reject_outliers:
            break
        allr = np.concatenate([resid[f][keep[f]] for f in frames]).reshape(-1)
        sigma = 1.4826 * np.median(np.abs(allr - np.median(allr)))
        thr = max(outlier_sigma * sigma, 0.05)
        new = False
        for f in frames:
            n = np.linalg.norm(resid[f], axis=1)
            bad = keep[f] & (n > thr)
            for j in np.flatnonzero(bad):
                outliers.append({"frame": f, "id": int(obs[f][0][j]), "residual_px": float(n[j]),
                                 "reason": f"residual {n[j]:.2f} px > {outlier_sigma:g} robust sigma "
                                           f"({thr:.2f} px)"})
                new = True
            keep[f] &= ~bad
        if not new:
            break
    # views that lost too many corners are dropped from the result
    frames = [f for f in frames if f in poses]
    inlier = {f: keep[f] for f in frames}
    ids = {f: obs[f][0] for f in frames}
    px = {f: obs[f][1] for f in frames}
    r_in = np.concatenate([resid[f][inlier[f]] for f in frames])
    res = IntrinsicsResult("opencv", model, lens, None, tuple(image_size), frames, poses, ids, px, resid,
                           inlier, outliers, rms_px(r_in), float(rms), opencv_flags=flags)
    if model != "OPENCV_FISHEYE":
        try:
            res.mrcal_model = _mrcal_model_from_solution(res, board)
        except MissingDependency as e:
            res.notes.append(f"no .cameramodel and no projection uncertainty map: {e}")
    else:
        res.notes.append("mrcal has no OpenCV fisheye (Kannala-Brandt) model: no .cameramodel written")
    return res


def _project_opencv(lens: LensModel, P, camera_from_board):
    import cv2

    rvec, tvec = rt_from_matrix(camera_from_board)
    if lens.is_fisheye:
        q, _ = cv2.fisheye.projectPoints(P.reshape(1, -1, 3).astype(np.float64), rvec, tvec,
                                         lens.camera_matrix(), lens.distortion())
    else:
        q, _ = cv2.projectPoints(P.astype(np.float64), rvec, tvec, lens.camera_matrix(), lens.distortion())
    return q.reshape(-1, 2)


# ------------------------------------------------------------------------------------------------ mrcal
def _mrcal_board_shift(board: Board) -> np.ndarray:
    """ours_from_mrcalboard (4x4): mrcal's board frame has inner corner (0,0) at its origin, ours at (s, s)."""
    T = np.eye(4)
    T[:2, 3] = board.square_size
    return T


def _mrcal_inputs(obs, board, image_size, lensmodel, intrinsics, poses, frames):
    mrcal = require_mrcal("the mrcal intrinsics backend, .cameramodel output and projection uncertainty")

    W, H = board.inner_x, board.inner_y
    ob = np.zeros((len(frames), H, W, 3))
    ob[..., 2] = -1.0
    for i, f in enumerate(frames):
        ids, px = obs[f]
        r, c = np.divmod(ids, W)
        ob[i, r, c, :2] = px
        ob[i, r, c, 2] = 1.0
    shift = _mrcal_board_shift(board)
    rt_ref_frame = np.array([mrcal.rt_from_Rt(_Rt_from_T(poses[f] @ shift)) for f in frames])
    idx = np.array([[i, 0, -1] for i in range(len(frames))], dtype=np.int32)
    return dict(intrinsics=np.asarray(intrinsics, float).reshape(1, -1).copy(),
                rt_cam_ref=np.zeros((0, 6)), rt_ref_frame=rt_ref_frame, points=None,
                observations_board=ob, indices_frame_camintrinsics_camextrinsics=idx,
                observations_point=None, indices_point_camintrinsics_camextrinsics=None,
                lensmodel=lensmodel, imagersizes=np.array([image_size], dtype=np.int32),
                calibration_object_spacing=board.square_size,
                do_optimize_intrinsics_core=True, do_optimize_intrinsics_distortions=True,
                do_optimize_extrinsics=False, do_optimize_frames=True, do_optimize_calobject_warp=False,
                do_apply_outlier_rejection=True, do_apply_regularization=True, verbose=False)


def _Rt_from_T(T):
    return np.vstack([T[:3, :3], T[:3, 3]])


def _T_from_rt(rt):
    mrcal = require_mrcal("the mrcal intrinsics backend, .cameramodel output and projection uncertainty")

    Rt = mrcal.Rt_from_rt(np.asarray(rt, float))
    T = np.eye(4)
    T[:3, :3] = Rt[:3]
    T[:3, 3] = Rt[3]
    return T


def _mrcal_model_from_solution(res: IntrinsicsResult, board: Board):
    """A mrcal.cameramodel holding an OpenCV-backend solution and its optimization inputs (for uncertainty)."""
    mrcal = require_mrcal("the mrcal intrinsics backend, .cameramodel output and projection uncertainty")

    lm = _TO_MRCAL[res.model]
    p = res.lens.params
    intr = p[:4] if res.model == "PINHOLE" else np.r_[p[:4], res.lens.distortion()[:4 if res.model == "OPENCV" else 8]]
    obs = {f: (res.ids[f][res.inlier[f]], res.pixels[f][res.inlier[f]]) for f in res.frames}
    inputs = _mrcal_inputs(obs, board, res.image_size, lm, intr, res.camera_from_board, res.frames)
    inputs["do_apply_outlier_rejection"] = False
    return mrcal.cameramodel(optimization_inputs=inputs, icam_intrinsics=0)


def _splined_name(name: str, lens_seed: LensModel) -> str:
    if "_order=" in name:
        return name
    w, h = lens_seed.width, lens_seed.height
    fx = lens_seed.intrinsics()[0]
    fov = 2 * math.degrees(math.atan(w / 2 / fx)) * 1.1
    nx = 12
    ny = max(4, int(round(nx * h / w)))
    return f"LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx={nx}_Ny={ny}_fov_x_deg={fov:.0f}"


def _calibrate_mrcal(obs, board, image_size, model, reject_outliers) -> IntrinsicsResult:
    mrcal = require_mrcal("intrinsics --backend mrcal (the default; --backend opencv works without it)")

    # seed: OpenCV pinhole+k1k2 fit (closed-form Zhang init inside), then mrcal core, then the full model
    seed = _calibrate_opencv(obs, board, image_size, "OPENCV", 5.0, False)
    frames = seed.frames
    fx, fy, cx, cy = seed.lens.intrinsics()
    if model.startswith("LENSMODEL_SPLINED"):
        lm = _splined_name(model, seed.lens)
        # stereographic core: near the centre it equals the pinhole
        cfg = mrcal.lensmodel_metadata_and_config(lm)
        nparams = mrcal.lensmodel_num_params(lm)
        stereo = _mrcal_inputs(obs, board, image_size, "LENSMODEL_STEREOGRAPHIC", [fx, fy, cx, cy],
                               seed.camera_from_board, frames)
        stereo["do_apply_outlier_rejection"] = False
        mrcal.optimize(**stereo)
        intr = np.r_[stereo["intrinsics"][0], np.zeros(nparams - 4)]
        del cfg
        inputs = _mrcal_inputs(obs, board, image_size, lm, intr, seed.camera_from_board, frames)
        inputs["rt_ref_frame"] = stereo["rt_ref_frame"].copy()
    else:
        lm = _TO_MRCAL[model]
        n = mrcal.lensmodel_num_params(lm)
        intr = np.r_[fx, fy, cx, cy, np.zeros(n - 4)]
        inputs = _mrcal_inputs(obs, board, image_size, lm, intr, seed.camera_from_board, frames)
        inputs["do_optimize_intrinsics_distortions"] = False
        inputs["do_apply_outlier_rejection"] = False
        mrcal.optimize(**inputs)
        inputs["do_optimize_intrinsics_distortions"] = True
    inputs["do_apply_outlier_rejection"] = bool(reject_outliers)
    try:
        stats = mrcal.optimize(**inputs)
    except Exception as e:  # noqa: BLE001 - mrcal raises plain exceptions
        raise CalibrationError(f"mrcal could not fit {lm}: {e}") from None
    mmodel = mrcal.cameramodel(optimization_inputs=inputs, icam_intrinsics=0)
    intr = inputs["intrinsics"][0]
    shift_inv = np.linalg.inv(_mrcal_board_shift(board))
    poses = {f: _T_from_rt(inputs["rt_ref_frame"][i]) @ shift_inv for i, f in enumerate(frames)}
    W = board.inner_x
    P = board.corner_points()
    resid, inlier, outliers = {}, {}, []
    for i, f in enumerate(frames):
        ids, px = obs[f]
        pc = (poses[f][:3, :3] @ P[ids].T).T + poses[f][:3, 3]
        q = mrcal.project(np.ascontiguousarray(pc), lm, np.ascontiguousarray(intr))
        resid[f] = px - q
        r, c = np.divmod(ids, W)
        inlier[f] = inputs["observations_board"][i, r, c, 2] > 0
        for j in np.flatnonzero(~inlier[f]):
            outliers.append({"frame": f, "id": int(ids[j]), "residual_px": float(np.linalg.norm(resid[f][j])),
                             "reason": "mrcal outlier rejection (residual inconsistent with the solve's noise)"})
    r_in = np.concatenate([resid[f][inlier[f]] for f in frames])
    rms = rms_px(r_in)
    lens = None
    if lm in _FROM_MRCAL:
        ours = _FROM_MRCAL[lm]
        w, h = image_size
        if ours == "PINHOLE":
            lens = LensModel("PINHOLE", intr[:4], w, h)
        elif ours == "OPENCV":
            lens = LensModel("OPENCV", intr[:8], w, h)
        else:
            lens = LensModel("FULL_OPENCV", intr[:12], w, h)
    res = IntrinsicsResult("mrcal", ours if lens else lm, lens, mmodel, tuple(image_size), frames, poses,
                           {f: obs[f][0] for f in frames}, {f: obs[f][1] for f in frames}, resid, inlier,
                           outliers, rms, rms)
    res.notes.append(f"mrcal rms_reproj_error__pixels {stats['rms_reproj_error__pixels']:.4f} (per axis, "
                     f"includes regularization), {stats.get('Noutliers', len(outliers))} outliers")
    return res


# ------------------------------------------------------------------------------------------ diagnostics
def projection_uncertainty_map(mmodel, distance_m: float, nx: int = 16, ny: int = 12) -> dict:
    """mrcal's worst-direction projection stdev (px) over an nx x ny pixel grid, points at `distance_m`."""
    mrcal = require_mrcal("the mrcal intrinsics backend, .cameramodel output and projection uncertainty")

    lm, intr = mmodel.intrinsics()
    w, h = mmodel.imagersize()
    u = np.linspace(0.05 * (w - 1), 0.95 * (w - 1), nx)
    v = np.linspace(0.05 * (h - 1), 0.95 * (h - 1), ny)
    q = np.stack(np.meshgrid(u, v), axis=-1)
    p = mrcal.unproject(q, lm, intr, normalize=True) * distance_m
    s = mrcal.projection_uncertainty(p, model=mmodel, what="worstdirection-stdev")
    s = np.asarray(s, float)
    qc = np.array([[(w - 1) / 2, (h - 1) / 2]])
    pc = mrcal.unproject(qc, lm, intr, normalize=True) * distance_m
    sc = float(np.asarray(mrcal.projection_uncertainty(pc, model=mmodel, what="worstdirection-stdev")).ravel()[0])
    return {"distance_m": float(distance_m), "grid_u": u.tolist(), "grid_v": v.tolist(), "stdev_px": s.tolist(),
            "max_px": float(np.nanmax(s)), "median_px": float(np.nanmedian(s)), "centre_px": sc}


def coverage_map(res: IntrinsicsResult, nx: int = 8, ny: int = 8) -> dict:
    """Corner counts on an nx x ny grid over the imager, and per image quarter (inliers only)."""
    w, h = res.image_size
    pts = np.concatenate([res.pixels[f][res.inlier[f]] for f in res.frames])
    H, _, _ = np.histogram2d(pts[:, 1], pts[:, 0], bins=(ny, nx), range=((-0.5, h - 0.5), (-0.5, w - 0.5)))
    left, top = pts[:, 0] < w / 2, pts[:, 1] < h / 2
    quarters = {"top-left": int(np.sum(left & top)), "top-right": int(np.sum(~left & top)),
                "bottom-left": int(np.sum(left & ~top)), "bottom-right": int(np.sum(~left & ~top))}
    return {"counts": H.astype(int).tolist(), "nx": nx, "ny": ny, "quarters": quarters,
            "fraction_cells_covered": float(np.mean(H > 0))}


def board_tilts_deg(res: IntrinsicsResult) -> np.ndarray:
    """Angle (deg) between each view's board normal and the optical axis."""
    n = np.array([res.camera_from_board[f][:3, 2] for f in res.frames])
    return np.degrees(np.arccos(np.clip(np.abs(n[:, 2]), 0, 1)))


def advice(res: IntrinsicsResult, board: Board) -> list[str]:
    """Plain-language advice on the views and the fit, most important first."""
    out = []
    total = sum(res.coverage["quarters"].values()) if res.coverage else 0
    if len(res.frames) < 10:
        out.append(f"only {len(res.frames)} usable views; take 20-40 views for a reliable calibration")
    if res.coverage:
        for q, n in res.coverage["quarters"].items():
            if n < 0.03 * total:
                out.append(f"no corners in the {q} quarter of the image; hold the board there too"
                           if n == 0 else f"few corners ({n}) in the {q} quarter; add views there")
        w, h = res.image_size
        pts = np.concatenate([res.pixels[f][res.inlier[f]] for f in res.frames])
        rr = np.hypot((pts[:, 0] - w / 2) / (w / 2), (pts[:, 1] - h / 2) / (h / 2)) / math.sqrt(2)
        if np.max(rr) < 0.7:
            out.append("no corners near the image corners: distortion there is extrapolated; bring the board "
                       "into the corners of the image")
    tilts = board_tilts_deg(res)
    if tilts.size and np.percentile(tilts, 90) < 20:
        out.append(f"the board is nearly face-on in all views (90th percentile tilt {np.percentile(tilts, 90):.0f}"
                   " deg); tilt the board more (30-45 deg) so the focal length is well determined")
    d = np.array([res.camera_from_board[f][2, 3] for f in res.frames])
    if d.size >= 3 and np.max(d) / max(np.min(d), 1e-9) < 1.15:
        out.append(f"all views at about the same distance ({np.median(d):.2f} m); vary the distance too")
    n_all = sum(len(v) for v in res.ids.values())
    if res.outliers and len(res.outliers) > 0.05 * n_all:
        out.append(f"{len(res.outliers)} of {n_all} corners rejected as outliers: look first at the images the "
                   "findings name (wrong detections: a grid turned or on the board's border), then for blurred "
                   "frames, a bent board or a wrong --target")
    if res.rms_px > 1.0:
        out.append(f"RMS residual {res.rms_px:.2f} px is high: try a richer model (FULL_OPENCV, splined), "
                   "check the board is flat and the spec is right")
    if res.uncertainty and res.uncertainty["max_px"] > 0.5:
        out.append(f"projection uncertainty reaches {res.uncertainty['max_px']:.2f} px at "
                   f"{res.uncertainty['distance_m']:g} m; add views where the uncertainty map is bright, "
                   "closer to the camera and tilted")
    if not out:
        out.append("coverage, tilt and residuals look good")
    return out


# ---------------------------------------------------------------------------------------------- outputs
REPORT_FILE = "intrinsics-report.json"


def write_camera_file(res: IntrinsicsResult, path, *, source: str = "") -> "Path":
    """Our camera file (`*.camera.json`, camera.camera_file_dict) for the fitted lens, plus a `calibration`
    block (backend, model, RMS, views, source) that readers ignore."""
    from pathlib import Path

    meta = {"backend": res.backend, "model": res.model, "rms_px": res.rms_px, "views": len(res.frames),
            "source": source}
    return atomic_write_json(Path(path), camera_file_dict(Camera(res.lens)) | {"calibration": meta})


def write_outputs(res: IntrinsicsResult, out_dir, *, name: str = "camera", source: str = "",
                  plots: bool = True) -> dict:
    """Write NAME.camera.json, NAME.cameramodel, intrinsics-report.json and the PNG plots into `out_dir`.

    Returns {"camera": path|None, "cameramodel": path|None, "report": path, "plots": [paths]}.
    """
    import io
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = {"camera": None, "cameramodel": None, "plots": []}
    if res.lens is not None:
        written["camera"] = str(write_camera_file(res, out / f"{name}.camera.json", source=source))
    else:
        res.notes.append(f"{res.model} is not one of our LensModel models: the result is {name}.cameramodel "
                         "(camera.load_camera reads it as a MrcalLens camera)")
    if res.mrcal_model is not None:
        buf = io.StringIO()
        res.mrcal_model.write(buf, note=f"bubblebox intrinsics ({res.backend}, {res.model}) from {source}")
        atomic_write_bytes(out / f"{name}.cameramodel", buf.getvalue().encode())
        written["cameramodel"] = str(out / f"{name}.cameramodel")
    report = res.summary() | {
        "source": source,
        "images": [{"frame": f, "rms_px": r, "corners": int(len(res.ids[f])),
                    "outliers": int((~res.inlier[f]).sum()),
                    "camera_from_board": res.camera_from_board[f].tolist(),
                    "ids": res.ids[f].tolist(), "residuals_px": np.round(res.residuals[f], 5).tolist()}
                   for f, r in res.per_image_rms().items()],
        "outlier_list": res.outliers, "coverage_map": res.coverage, "uncertainty_map": res.uncertainty}
    if plots:
        from bubblebox_cal.calibration.intrinsics_plots import write_plots

        written["plots"] = [str(p) for p in write_plots(res, out)]
    atomic_write_json(out / REPORT_FILE, report | {"files": written})
    written["report"] = str(out / REPORT_FILE)
    written["html"] = str(write_html_report(res, out, name, source, written))
    return written


def write_html_report(res: IntrinsicsResult, out, name: str, source: str, written: dict):
    """`report.html` of an intrinsics run: RMS, outliers, coverage, uncertainty, advice, plots."""
    import sys
    from pathlib import Path

    from bubblebox_core.html_report import file_input, write_report

    figures = [{"name": "reprojection RMS (residual length, OpenCV's figure)", "value": res.rms_px, "unit": "px"},
               {"name": "reprojection RMS per axis (mrcal's figure)", "value": res.rms_px_per_axis, "unit": "px"},
               {"name": "views used", "value": len(res.frames)},
               {"name": "outliers", "value": len(res.outliers)}]
    if res.coverage:
        figures.append({"name": "imager cells with corners", "value": res.coverage.get("fraction_cells_covered"),
                        "unit": "fraction"})
    if res.uncertainty:
        u = res.uncertainty
        figures += [{"name": f"projection uncertainty at {u['distance_m']:g} m, worst", "value": u["max_px"],
                     "unit": "px"}, {"name": "projection uncertainty, image centre", "value": u["centre_px"],
                                     "unit": "px"}]
    verdict = res.verdict if res.findings else ("WARN" if res.advice else "OK")
    files = [p for p in (written.get("camera"), written.get("cameramodel")) if p]
    return write_report(Path(out) / "report.html", title=f"intrinsics of {name}", command=" ".join(sys.argv),
                        verdict=verdict, summary=f"{res.backend} {res.model}: RMS {res.rms_px:.4g} px over "
                        f"{len(res.frames)} views ({source})", figures=figures,
                        images=written.get("plots", []),
                        warnings=[f.line() for f in res.findings] + list(res.notes),
                        next_steps=list(res.advice) or [
                            "calibrate the housing in water: `bubblebox-cal housing SESSION --intrinsics "
                            f"{files[0] if files else name + '.camera.json'}`"],
                        inputs=[file_input(f, "written") for f in files])
