"""Is a sequence inside what the pipeline was validated on? The test matrix (docs/reconstruction.md: bubble
appearance x density x frame rate, benchmarks/reconstruction_matrix.py) spans a range of bubble contrast, edge
blur, plume density and back-light unevenness; a sequence outside it gets a flag naming the figure that
tripped it (docs/reconstruction-outputs.md, `validity` in summary.json). Outside does not mean wrong: it means
no test says the figures meet their targets there.
"""
from __future__ import annotations

import numpy as np

# the range the matrix covers (figures of the matrix cells, benchmarks/reconstruction_matrix.py)
VALIDATED = {
    "contrast_min": 0.30,          # median of 1 - darkest level / back-light (matrix: 0.31-1.0)
    "edge_width_max_px": 1.25,     # median edge ramp width (px): the matrix cells 0.48-1.16 (no blur cell)
    "detections_per_frame_max": 40.0,   # mean kept detections per frame per camera (matrix: up to 39.9)
    "split_fraction_max": 0.18,    # split from touching bubbles / kept detections (matrix: up to 0.172)
    "light_spread_max": 0.15,      # back-light (p98 - p2) / median (matrix: 0 and 0.139)
    "frame_rate_hz": (20.0, 120.0),
}


def check(stats, rows, options) -> dict:
    """The sequence's figures, the validated range and one flag per figure outside it."""
    c = np.asarray(stats.contrasts, float)
    e = np.asarray(stats.edge_widths_px, float)
    n_det = [sum(n) / max(len(n), 1) for n in stats.detections_per_frame]
    t = np.asarray(stats.times_s, float)
    fps = float(1.0 / np.median(np.diff(t))) if len(t) > 1 and np.all(np.diff(t) > 0) else None
    kept = max(sum(stats.detections.values()), 1)
    fig = {"contrast_median": float(np.median(c)) if c.size else None,
           "edge_width_median_px": float(np.median(e)) if e.size else None,
           "detections_per_frame_mean": float(np.mean(n_det)) if n_det else 0.0,
           "split_fraction": stats.split_detections / kept,
           "light_spread": max((stats.light_spread or {}).values(), default=None),
           "frame_rate_hz": fps}
    V = VALIDATED
    flags = []
    if fig["contrast_median"] is not None and fig["contrast_median"] < V["contrast_min"]:
        flags.append(f"outside the validated range: bubble contrast {fig['contrast_median']:.2f} (median of 1 - "
                     f"darkest level / back-light) is below the lowest tested, {V['contrast_min']:.2f}")
    if fig["edge_width_median_px"] is not None and fig["edge_width_median_px"] > V["edge_width_max_px"]:
        flags.append(f"outside the validated range: silhouette edges {fig['edge_width_median_px']:.2f} px wide "
                     f"(median 25-75 % width) are blurrier than the tested {V['edge_width_max_px']:.2f} px "
                     "(defocus or motion blur: sizes may be biased; consider --deblur)")
    if fig["detections_per_frame_mean"] > V["detections_per_frame_max"]:
        flags.append(f"outside the validated range: {fig['detections_per_frame_mean']:.1f} bubbles per frame and "
                     f"camera, more than the densest tested plume ({V['detections_per_frame_max']:.0f})")
    if fig["split_fraction"] > V["split_fraction_max"]:
        flags.append(f"outside the validated range: {fig['split_fraction']:.0%} of the silhouettes were split "
                     f"from touching bubbles (tested up to {V['split_fraction_max']:.0%}): a plume this dense "
                     "hides bubbles behind each other")
    if fig["light_spread"] is not None and fig["light_spread"] > V["light_spread_max"]:
        flags.append(f"outside the validated range: the back-light varies by {fig['light_spread']:.0%} across the "
                     f"image (tested up to {V['light_spread_max']:.0%})")
    lo, hi = V["frame_rate_hz"]
    if fps is not None and not (0.9 * lo <= fps <= 1.1 * hi):
        flags.append(f"outside the validated range: {fps:.1f} frames/s (tested {lo:g} to {hi:g} Hz)")
    return {"figures": fig, "validated": {k: (list(v) if isinstance(v, tuple) else v) for k, v in V.items()},
            "inside": not flags, "flags": flags}
