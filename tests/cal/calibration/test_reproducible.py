"""Calibrations repeat bit for bit on the same data (OpenCV's parallel solvers otherwise differ ~1e-9 per run)."""
from __future__ import annotations

import cv2
import numpy as np

from bubblebox_cal.calibration.intrinsics import calibrate_intrinsics
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.geometry.lenses import LensModel
from ti_synth import random_poses


def _observations(board, lens, n=25, seed=3):
    rng = np.random.default_rng(seed)
    obs = {}
    for f, T in enumerate(random_poses(board, n, rng)):
        P = board.corner_points() @ T[:3, :3].T + T[:3, 3]
        px, ok = lens.project(P)
        ids = np.flatnonzero(ok)
        obs[f] = (ids, px[ok] + rng.normal(0, 0.3, (ok.sum(), 2)))
    return obs


def test_intrinsics_repeat_bit_for_bit_and_leave_opencv_threads_as_they_were():
    board = parse_target("checkerboard:9x6:0.03")
    lens = LensModel("OPENCV", [900, 905, 640, 480, -0.1, 0.02, 1e-4, -2e-4], 1280, 960)
    obs = _observations(board, lens)
    threads = cv2.getNumThreads()
    runs = [calibrate_intrinsics(obs, board, (1280, 960), backend="opencv", model="FULL_OPENCV", source="synthetic",
                                 uncertainty_distance_m=None, keep_model=True) for _ in range(6)]
    assert cv2.getNumThreads() == threads
    for r in runs[1:]:
        assert np.array_equal(r.lens.params, runs[0].lens.params)
        assert r.rms_px == runs[0].rms_px
    # and the fit is a calibration, not a constant: the truth within the noise
    assert abs(runs[0].lens.params[0] / 900 - 1) < 2e-3
