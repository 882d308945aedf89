"""Lens-model speed against OpenCV on the same points, in one run (ratios, not absolute times).

    .venv/bin/python benchmarks/bench_lens_models.py [--n 1000000]
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from bubblebox_cal.geometry.lenses.models import LensModel

MODELS = {
    "OPENCV": [1400.0, 1401.0, 968.0, 608.0, -0.11, 0.03, 1e-3, -2e-4],
    "FULL_OPENCV": [1400.0, 1401.0, 968.0, 608.0, 0.2, -0.05, 1e-3, -2e-4, 0.01, 0.3, -0.02, 0.03],
    "OPENCV_FISHEYE": [900.0, 901.0, 968.0, 608.0, 0.05, -0.01, 0.002, -5e-4],
}
TIGHT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)


def best(f, repeat=3):
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return min(t)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    n = ap.parse_args(argv).n
    rng = np.random.default_rng(0)
    print(f"{n} points; times are the best of 3; ratio = ours / OpenCV")
    for name, p in MODELS.items():
        m = LensModel(name, p, 1936, 1216)
        K, D = m.camera_matrix(), m.opencv_distortion()
        z = rng.uniform(0.2, 2.0, n)
        P = np.c_[rng.uniform(-0.5, 0.5, (n, 2)) * z[:, None], z]
        if m.is_fisheye:
            cv_proj = lambda: cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
        else:
            cv_proj = lambda: cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, D)
        t_ours = best(lambda: m.project(P))
        t_cv = best(cv_proj)
        t_jac = best(lambda: m.project_with_jacobian(P, wrt_params=True))
        px = m.project(P, check_image=False)[0].reshape(-1, 1, 2)
        if m.is_fisheye:
            cv_un = lambda: cv2.fisheye.undistortPoints(px, K, D, criteria=TIGHT)
        else:
            cv_un = lambda: cv2.undistortPointsIter(px, K, D, None, None, TIGHT)
        t_un = best(lambda: m.unproject(px.reshape(-1, 2)), 1)
        t_cvun = best(cv_un, 1)
        print(f"{name:15s} project {t_ours:6.3f} s vs cv2 {t_cv:6.3f} s (x{t_ours / t_cv:4.2f}); "
              f"project + d/dpoint + d/dparams {t_jac:6.3f} s (x{t_jac / t_cv:4.2f} of cv2 projection); "
              f"unproject {t_un:6.3f} s vs cv2 tight undistort {t_cvun:6.3f} s (x{t_un / t_cvun:4.2f})")


if __name__ == "__main__":
    main()
