"""The one RMS definition: residual length (OpenCV's calibrateCamera figure), per-axis = /sqrt(2)."""

import cv2
import numpy as np

from bubblebox_core.residuals import rms_px, rms_px_per_axis


def test_rms_is_opencv_residual_length_figure():
    rng = np.random.default_rng(3)
    obj = np.array([[x, y, 0.0] for y in range(6) for x in range(8)], np.float64) * 0.03
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    rvec, tvec = np.array([0.1, -0.2, 0.05]), np.array([-0.1, -0.08, 0.9])
    px, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    noisy = px.reshape(-1, 2) + rng.normal(0, 0.5, (len(obj), 2))
    # OpenCV's own reprojection RMS (norm over all points, divided by sqrt(N))
    ref = cv2.norm(noisy.astype(np.float64), px.reshape(-1, 2), cv2.NORM_L2) / np.sqrt(len(obj))
    assert abs(rms_px(noisy - px.reshape(-1, 2)) - ref) < 1e-12
    assert abs(rms_px_per_axis(noisy - px.reshape(-1, 2)) - ref / np.sqrt(2)) < 1e-12


def test_rms_ignores_failed_projections_and_is_nan_when_none_left():
    assert rms_px(np.array([[3.0, 4.0], [np.nan, 0.0]])) == 5.0
    assert np.isnan(rms_px(np.full((2, 2), np.nan)))
