"""Field health check of a bundle from bubble footage alone (no board in the corridor).

A camera that moved since calibration shows in the footage: the second view's bubble centres leave the first
view's refractive epipolar curves (px) and the two centre rays stop meeting (mm); fewer bubbles find a partner;
the bubbles no longer rise along the bundle's vertical; rise speeds and sizes leave physical bounds.
Thresholds and their measured sensitivity: docs/reconstruction.md ("Field health check"), docs/benchmarks.md.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from bubblebox_cal.bundle.world import optical_axes_meeting_point, world_from_up
from bubblebox_cal.reconstruction import vertical
from bubblebox_cal.reconstruction.options import ReconstructionError, ReconstructionOptions
from bubblebox_cal.reconstruction.pipeline import reconstruct

MIN_MATCHED = 100
# wider than the pipeline's 4 px / 3 mm gates, so that a moved camera's residuals are measured, not cut off
HEALTH_GATE_PX = 15.0
HEALTH_RAY_GAP_M = 0.010
THRESHOLDS = {
    # robust RMS distance of the second view's centres from the first view's epipolar curves (px): the true
    # bundle gives ~0.2-0.3 px on simulated footage (silhouette centroids are not exact projections of the
    # centres)
    "epipolar_rms_px": {"warn_above": 0.18, "fail_above": 0.5},
    # robust RMS distance between the two centre rays (mm)
    "epipolar_rms_mm": {"warn_above": 0.035, "fail_above": 0.1},
    # stereo pairs / detections of the less busy view: overlapping bubbles keep it below 1 on a good rig
    "matched_fraction": {"warn_below": 0.5, "fail_below": 0.3},
    # angle between the bubbles' mean rise direction and the bundle's vertical, beyond 3 standard errors (deg)
    "up_deviation_deg": {"warn_above": vertical.UP_DEVIATION_FLAG_DEG, "fail_above": 5.0},
    # physical bounds: rise speeds of 1-10 mm bubbles in water, bubble sizes the box resolves
    "median_rise_speed_m_s": {"fail_below": 0.05, "fail_above": 0.45},
    "median_diameter_m": {"fail_below": 0.0003, "fail_above": 0.02},
}


@dataclasses.dataclass
class HealthReport:
    verdict: str
    values: dict
    checks: list

    def to_dict(self) -> dict:
        return {"verdict": self.verdict, **self.values, "checks": self.checks, "thresholds": THRESHOLDS}


def _status(name, value, margin: float = 0.0) -> str:
    if value is None or not np.isfinite(value):
        return "NOT_RUN"
    t = THRESHOLDS[name]
    if value > t.get("fail_above", np.inf) + margin or value < t.get("fail_below", -np.inf):
        return "FAIL"
    if value > t.get("warn_above", np.inf) + margin or value < t.get("warn_below", -np.inf):
        return "WARN"
    return "PASS"


def check(bundle_rig, session, options: ReconstructionOptions | None = None) -> HealthReport:
    """Run the pipeline on `session` with wide matching gates and grade the bundle (PASS / WARN / FAIL).

    The vertical is the bundle's world frame; without one, the cameras' image-up axes stand in for it
    (`vertical.upright_guess`) and the vertical is not checked.
    ReconstructionError (bad input) when fewer than MIN_MATCHED stereo observations are matched."""

    opt = dataclasses.replace(options or ReconstructionOptions(), epipolar_gate_px=HEALTH_GATE_PX,
                              max_ray_gap_m=HEALTH_RAY_GAP_M, shape_method="moments")
    up = "bundle" if bundle_rig.world_from_rig is not None else "none"
    if up == "bundle":
        world = vertical.world_frame(bundle_rig)
    else:
        W = world_from_up(vertical.upright_guess(bundle_rig), optical_axes_meeting_point(bundle_rig))
        world = {"world_from_rig": W, "up_in_rig": W[2, :3].copy(), "up_source": "none: cameras assumed upright",
                 "up_sigma_deg": None}
    result = reconstruct(bundle_rig.in_world(world["world_from_rig"]), session, opt)
    s = result["summary"]
    s.update(vertical.vertical_check(result["tracks"], world)[0])
    obs = [o for _, _, frame in result["observations"] for o in frame
           if not o.monocular and not o.overlap and o.epipolar_px is not None]
    if len(obs) < MIN_MATCHED:
        raise ReconstructionError(
            f"{session.root}: the health check needs at least {MIN_MATCHED} matched stereo bubble observations "
            f"(a bubble seen by both cameras in one frame), the sequence gives {len(obs)}: record more frames or "
            "more bubbles")
    epi = np.array([o.epipolar_px for o in obs])
    gap = np.array([o.ray_gap_m for o in obs])
    rows = [r for r in result["rows"] if not r["monocular"]]
    speeds = np.array([r["rise_speed_m_s"] for r in rows], float)
    diam = np.array([r["equivalent_diameter_m"] for r in rows], float)
    sigma = s.get("up_deviation_sigma_deg") or 0.0
    values = {
        "epipolar_rms_px": _robust_rms(epi),
        "epipolar_rms_px_all": float(np.sqrt(np.mean(epi ** 2))),
        "epipolar_p95_px": float(np.percentile(epi, 95)),
        "epipolar_rms_mm": _robust_rms(gap) * 1e3,
        "epipolar_rms_mm_all": float(np.sqrt(np.mean(gap ** 2)) * 1e3),
        "matched_fraction": s["stereo_match_rate"],
        "matched_observations": len(obs),
        "up_deviation_deg": s["up_deviation_deg"] if up == "bundle" else None,
        "up_deviation_sigma_deg": s.get("up_deviation_sigma_deg"),
        "up_source": s["up_source"],
        "n_bubbles": len(rows),
        "median_rise_speed_m_s": float(np.nanmedian(speeds)) if np.isfinite(speeds).any() else None,
        "median_diameter_m": float(np.nanmedian(diam)) if np.isfinite(diam).any() else None,
        "predicted": _predicted(bundle_rig),
        "bundle_verdict": bundle_rig.verdict,
    }
    checks = []
    for name in ("epipolar_rms_px", "matched_fraction", "median_rise_speed_m_s", "median_diameter_m"):
        checks.append({"name": name, "value": values[name], "status": _status(name, values[name])})
    checks.append({"name": "epipolar_rms_mm", "value": values["epipolar_rms_mm"],
                   "status": _status("epipolar_rms_mm", values["epipolar_rms_mm"])})
    checks.append({"name": "up_deviation_deg", "value": values["up_deviation_deg"],
                   "status": _status("up_deviation_deg", values["up_deviation_deg"], 3.0 * sigma)})
    order = ("PASS", "NOT_RUN", "WARN", "FAIL")
    verdict = max((c["status"] for c in checks), key=order.index)
    verdict = "PASS" if verdict == "NOT_RUN" else verdict
    return HealthReport(verdict, values, checks)


def _robust_rms(d) -> float:
    """RMS of distances (>= 0) from their median (median |x| = 0.674 sigma for a normal residual): the few
    wrong pairs among overlapping bubbles do not count, a moved camera's shift of every pair does."""
    return float(np.median(np.abs(d)) / 0.6745)


def _predicted(bundle_rig) -> dict:
    """What the bundle's own validation predicts for a good rig: its board-based epipolar RMS (m) and
    reprojection RMS (px), where its validation recorded them."""
    out = {}
    for c in (bundle_rig.info.validation or {}).get("checks", []):
        if c.get("name") == "epipolar_rms_m" and c.get("value") is not None:
            out["board_epipolar_rms_mm"] = float(c["value"]) * 1e3
        if c.get("name") == "reprojection_rms_px" and c.get("value") is not None:
            out.setdefault("board_reprojection_rms_px", {})[c.get("camera", "?")] = float(c["value"])
    return out
