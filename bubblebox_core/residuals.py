"""The one reprojection-RMS definition shared by every command (intrinsics, housing, stereo, solve, validate).

`rms_px` is the root mean square of the residual *length* over the points used, in pixels:
sqrt(mean_i |r_i|^2) with r_i = observed - projected (the figure OpenCV's calibrateCamera returns).
mrcal and some papers quote the per-axis figure sqrt(mean of every coordinate squared) = rms_px / sqrt(2);
where that is shown it is named `rms_px_per_axis`. Non-finite residuals (failed projections) are left out
and counted separately by the caller.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RMS_DEFINITION", "rms_px", "rms_px_per_axis"]

RMS_DEFINITION = "rms_px = sqrt(mean |observed - projected|^2) over points (residual length, OpenCV's figure)"


def rms_px(residuals) -> float:
    """RMS residual length, px, of an (N, 2) array; NaN when no finite row is left."""
    r = np.asarray(residuals, dtype=np.float64).reshape(-1, 2)
    ok = np.all(np.isfinite(r), axis=1)
    return float(np.sqrt(np.mean(np.sum(r[ok] ** 2, axis=1)))) if ok.any() else float("nan")


def rms_px_per_axis(residuals) -> float:
    """RMS per coordinate, px (mrcal's figure) = rms_px / sqrt(2)."""
    v = rms_px(residuals)
    return v / np.sqrt(2.0) if np.isfinite(v) else v
