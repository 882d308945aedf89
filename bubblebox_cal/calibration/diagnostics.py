"""Does a calibration know it is lost? Findings (FAIL / WARN) from an `AdjustmentResult` or an `IntrinsicsResult`.

Every figure uses the one RMS definition (`bubblebox_core.residuals.rms_px`: RMS residual length, px).

- iteration limit: the solver stopped at its evaluation limit — the result is not a minimum (FAIL);
- RMS far above the detection noise (default 4 x 0.25 px) — WARN naming the likely cause and the images that carry
  most of the residual;
- outliers (residual length > 5 robust sigmas and > 0.5 px, or the intrinsics' own rejection) above a few percent
  of the corners — WARN;
- a lens model degenerate for the data: its radial map folds inside the image, its radial coefficients are beyond
  the bounds of a real (non-fisheye) lens, or its projection uncertainty exceeds 1 px at the working distance
  (`lens_model_problems`; intrinsics then refits a smaller model, `SMALLER_MODEL`).
- undetermined parameters explained in words (`explain_undetermined`).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from bubblebox_core.residuals import rms_px

__all__ = ["Finding", "verdict", "diagnose_adjustment", "diagnose_intrinsics", "lens_model_problems",
           "explain_undetermined", "SMALLER_MODEL", "EXPECTED_NOISE_PX", "HIGH_RMS_FACTOR",
           "OUTLIER_FRACTION", "RADIAL_COEFFICIENT_BOUND", "MAX_UNCERTAINTY_PX"]

EXPECTED_NOISE_PX = 0.25        # RMS residual length of good sub-pixel corner detections, px
HIGH_RMS_FACTOR = 4.0           # "far above the noise": RMS > 4 x EXPECTED_NOISE_PX = 1 px
OUTLIER_FRACTION = 0.03         # more outliers than this fraction of the corners is a WARN
OUTLIER_SIGMAS = 5.0
RADIAL_COEFFICIENT_BOUND = 10.0  # |k1..k6| of a real non-fisheye lens seen by its whole image stay well below
MAX_UNCERTAINTY_PX = 1.0        # worst projection uncertainty at the working distance
SMALLER_MODEL = {"FULL_OPENCV": "OPENCV", "OPENCV": "PINHOLE"}
ITERATION_LIMIT_TEXT = "maximum number of function evaluations"
WORST_IMAGES = 5


@dataclasses.dataclass
class Finding:
    """One thing a person must know about a calibration: `level` FAIL | WARN, a `code`, the `message` (what, the
    likely cause, what to do) and the `images` that carry most of the residual ([{"image", "rms_px", "share"}])."""
    level: str
    code: str
    message: str
    images: list = dataclasses.field(default_factory=list)

    def to_dict(self) -> dict:
        return {"level": self.level, "code": self.code, "message": self.message, "images": self.images}

    def line(self) -> str:
        tail = ""
        if self.images:
            tail = "; worst images: " + ", ".join(f"{i['image']} ({i['rms_px']:.3g} px)" for i in self.images)
        return f"{self.level}: {self.message}{tail}"


def verdict(findings) -> str:
    """FAIL if any finding fails, else WARN if any, else OK."""
    levels = {f.level for f in findings}
    return "FAIL" if "FAIL" in levels else "WARN" if levels else "OK"


# ------------------------------------------------------------------------------------------------ helpers
def _robust_sigma(lengths: np.ndarray) -> float:
    """Per-axis sigma of isotropic Gaussian residuals from the median residual length (Rayleigh: 1.1774 sigma)."""
    return float(np.median(lengths)) / math.sqrt(2 * math.log(2)) if lengths.size else float("nan")


def _worst(per_image: dict, n: int = WORST_IMAGES) -> list[dict]:
    """per_image: {label: (rms_px, n_points)} -> up to `n` images with the largest share of the squared residual,
    only those carrying more than an equal share (1 / number of images)."""
    ss = {k: (r ** 2) * m for k, (r, m) in per_image.items() if np.isfinite(r)}
    total = sum(ss.values()) or 1.0
    top = [k for k in sorted(ss, key=ss.get, reverse=True) if ss[k] / total > 1.0 / len(ss)][:n]
    return [{"image": str(k), "rms_px": float(per_image[k][0]), "share": float(ss[k] / total)} for k in top]


def _shares(per_image: dict) -> list[float]:
    """Each image's share of the squared residual, largest first."""
    ss = [(r ** 2) * m for r, m in per_image.values() if np.isfinite(r)]
    total = sum(ss) or 1.0
    return sorted((v / total for v in ss), reverse=True)


def _concentrated(shares: list[float], n_images: int) -> bool:
    """Do the worst tenth of the images (at least one) carry more than half of the squared residual?"""
    k = max(1, int(math.ceil(0.1 * n_images)))
    return n_images >= 3 and sum(shares[:k]) > 0.5


def _rms_and_outlier_findings(rms: float, n_points: int, n_outliers: int, per_image: dict, *, what: str,
                              model_hint: str, expected_noise_px: float) -> list[Finding]:
    out = []
    concentrated = _concentrated(_shares(per_image), len(per_image))
    worst_all = _worst(per_image, n=len(per_image))
    if concentrated:
        cause = ("bad detections in a few images (a wrong grid: turned 90°, shifted by a row, or running onto the "
                 "board's border) — look at the worst images and drop or re-detect them")
    else:
        cause = (f"the residual is spread over all images: a wrong target spec (square size; inner-corner count, "
                 f"not squares) or a wrong model ({model_hint}); bad detections in every image are possible too")
    limit = HIGH_RMS_FACTOR * expected_noise_px
    if np.isfinite(rms) and rms > limit:
        out.append(Finding("WARN", "high-rms", f"{what} RMS {rms:.3g} px (residual length) is far above the "
                           f"detection noise (~{expected_noise_px:g} px; limit {limit:g} px): likely {cause}",
                           worst_all[:WORST_IMAGES]))
    if n_points and n_outliers > OUTLIER_FRACTION * n_points:
        out.append(Finding("WARN", "many-outliers", f"{n_outliers} of {n_points} corners "
                           f"({100 * n_outliers / n_points:.1f} %, limit {100 * OUTLIER_FRACTION:g} %) are outliers: "
                           f"likely {cause}", worst_all[:WORST_IMAGES]))
    return out


# --------------------------------------------------------------------------------------------- adjustment
def diagnose_adjustment(result, *, expected_noise_px: float = EXPECTED_NOISE_PX, view_sizes: dict | None = None,
                        labels: dict | None = None,
                        model_hint: str = "housing kind or dimensions, or the in-air lens") -> list[Finding]:
    """Findings of one bundle adjustment (`adjustment.AdjustmentResult`). `view_sizes` {(camera, frame): n
    points} weights each view's share of the residual (equal weights without it); `labels` {(camera, frame):
    image file} names the images (default "camera/frame")."""
    out = []
    status = str(result.status or "")
    if ITERATION_LIMIT_TEXT in status.lower():
        out.append(Finding("FAIL", "iteration-limit",
                           f"the solve stopped at the iteration limit after {result.nfev} evaluations (solver: "
                           f"{status.strip()!r}) without converging: the result is not a minimum. Likely a start far "
                           "off (housing dimensions or their units, the starting centre), wrong detections, or a "
                           "model that cannot fit; fix the input rather than raising the limit"))
    parts = [np.asarray(r, float).reshape(-1, 2) for r in result.residuals.values()]
    allr = np.concatenate(parts) if parts else np.zeros((0, 2))
    ok = np.all(np.isfinite(allr), axis=1)
    e = np.linalg.norm(allr[ok], axis=1)
    sigma = _robust_sigma(e)
    n_out = int(np.sum(e > max(OUTLIER_SIGMAS * sigma, 0.5))) if e.size else 0
    per_image = {(labels or {}).get((c, f)) or f"{c}/{f}": (float(v), (view_sizes or {}).get((c, f), 1))
                 for (c, f), v in result.view_rms.items()}
    out += _rms_and_outlier_findings(rms_px(allr), int(ok.sum()), n_out, per_image, what="the adjustment's",
                                     model_hint=model_hint, expected_noise_px=expected_noise_px)
    if result.n_invalid:
        out.append(Finding("WARN", "invalid-projections", f"{result.n_invalid} points cannot be projected through "
                           "the fitted model (they fall outside the housing's field or behind it): check the housing "
                           "dimensions and the detections"))
    return out


# --------------------------------------------------------------------------------------------- intrinsics
def _image_corner_radius(lens) -> float:
    """Largest distorted normalized radius of the four image corners (pinhole approximation), unitless."""
    fx, fy, cx, cy = lens.intrinsics()
    u = np.array([-0.5, lens.width - 0.5])
    v = np.array([-0.5, lens.height - 0.5])
    return float(np.max(np.hypot((u[:, None] - cx) / fx, (v[None, :] - cy) / fy)))


def lens_model_problems(lens, uncertainty: dict | None = None, *,
                        max_uncertainty_px: float = MAX_UNCERTAINTY_PX) -> list[tuple[str, str]]:
    """Why a fitted perspective lens (our LensModel) is degenerate for the data: [(code, reason)], empty if fine.

    codes: "fold" (the radial map stops increasing inside the image: points there are imaged twice),
    "coefficients" (a radial coefficient beyond +-RADIAL_COEFFICIENT_BOUND: numerator and denominator of the
    model cancel, the fit is steered by noise), "uncertainty" (mrcal's worst projection uncertainty above
    `max_uncertainty_px` at the working distance)."""
    out = []
    if lens is None or lens.is_fisheye or not lens.has_distortion:
        pass
    else:
        r_img = _image_corner_radius(lens)
        rf = lens.fold_radius
        if np.isfinite(rf):
            fx, fy, cx, cy = lens.intrinsics()
            u, v = lens.distort(np.array([[rf, 0.0]]))[0]
            rd = float(np.hypot((u - cx) / fx, (v - cy) / fy))  # distorted normalized radius at the fold
            if rd < 1.02 * r_img:
                out.append(("fold", f"its radial distortion folds inside the image (the map stops increasing at "
                                    f"{rd / r_img:.0%} of the image-corner radius)"))
        d = lens.distortion()
        radial = {"k1": d[0], "k2": d[1], "k3": d[4]} | (
            {"k4": d[5], "k5": d[6], "k6": d[7]} if len(d) >= 8 else {})
        big = {k: float(v) for k, v in radial.items() if abs(v) > RADIAL_COEFFICIENT_BOUND}
        if big:
            out.append(("coefficients", "radial coefficients beyond the bounds of a real lens (|k| > "
                        f"{RADIAL_COEFFICIENT_BOUND:g}): " + ", ".join(f"{k} {v:.4g}" for k, v in big.items())))
    if uncertainty and np.isfinite(uncertainty.get("max_px", np.nan)) and uncertainty["max_px"] > max_uncertainty_px:
        out.append(("uncertainty", f"its projection uncertainty reaches {uncertainty['max_px']:.3g} px at "
                                   f"{uncertainty['distance_m']:g} m (limit {max_uncertainty_px:g} px): the views do "
                                   "not determine its parameters"))
    return out


def diagnose_intrinsics(res, *, expected_noise_px: float = EXPECTED_NOISE_PX, labels: dict | None = None,
                        lens_problems: bool = True) -> list[Finding]:
    """Findings of one intrinsic calibration (`intrinsics.IntrinsicsResult`). `labels` {frame: image file}."""
    labels = labels or {}
    per_image = {}
    n_points = 0
    for f in res.frames:
        r = np.asarray(res.residuals[f], float)
        n_points += len(r)
        per_image[labels.get(f, f"frame {f}")] = (rms_px(r), len(r))  # all corners: outliers are the symptom
    out = _rms_and_outlier_findings(res.rms_px, n_points, len(res.outliers), per_image, what=f"{res.model}",
                                    model_hint="a lens model too small for the lens, e.g. PINHOLE for a "
                                               "distorted lens; a splined model for a wide one",
                                    expected_noise_px=expected_noise_px)
    if lens_problems:
        probs = lens_model_problems(res.lens, res.uncertainty)
        if probs:
            out.append(Finding("WARN", "degenerate-model", f"lens model {res.model} is degenerate for these views: "
                               + "; ".join(p for _, p in probs) + ". Take more views (tilted, into the image "
                               "corners, nearer) or use a smaller --model"))
    return out


# ------------------------------------------------------------------------------------------ undetermined
def explain_undetermined(names) -> str:
    """Words for parameters the views do not determine: what trades off against what, and what to do."""
    names = list(names)
    lens = [n for n in names if n.startswith("lens[")]
    housing = [n for n in names if n.startswith("housing[")]
    parts = []
    if any(n.endswith((".cx", ".cy")) for n in lens) or (lens and housing):
        parts.append("the principal point (cx, cy) trades off against the housing's decentring (a dome centre "
                     "off the lens axis, a tilted flat port): both shift the image the same way, so underwater views "
                     "alone cannot tell them apart. Calibrate the lens in air first (`bubblebox-cal intrinsics`) "
                     "and run `housing` without --estimate-intrinsics, or hold cx, cy fixed")
    elif lens:
        parts.append("the lens parameters are not separable from the housing over these views: calibrate the lens "
                     "in air and hold it fixed, or add views with more tilt and distance range")
    if housing and not lens:
        parts.append("add views with more tilt, a wider distance range and coverage of the whole image, or hold "
                     "these housing parameters fixed; a wrong housing dimension (e.g. a radius in millimetres "
                     "instead of metres) also leaves the problem undetermined")
    if not parts:
        parts.append("add views with more tilt, distance range and image coverage, or hold these parameters fixed")
    return "; ".join(parts)
