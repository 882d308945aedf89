"""Detection throughput (1024 x 1024 ChArUco, images/s) and calibration time, ours vs OpenCV called directly.

    .venv/bin/python benchmarks/bench_detection.py [--images 24] [--workers N]

Figures are ratios measured in one run on the same images / observations (the machine is shared):
- detection: `detect_session` (our checks, quality metrics, sub-pixel refinement, JSON file, N processes) vs
  a bare loop of `cv2.aruco.CharucoDetector.detectBoard` in one process;
- calibration: `calibrate_intrinsics` (opencv backend, FULL_OPENCV, residuals, outlier pass, coverage,
  advice, no uncertainty) vs `cv2.calibrateCamera(..., CALIB_RATIONAL_MODEL)`; and the mrcal backend (OPENCV8).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from bubblebox_cal.calibration.board_detection import detect_session  # noqa: E402
from bubblebox_cal.calibration.intrinsics import calibrate_intrinsics, opencv_inputs  # noqa: E402
from bubblebox_cal.calibration.targets import parse_target  # noqa: E402
from bubblebox_core.session import CameraInfo, SessionWriter  # noqa: E402
from ti_synth import random_poses, render_view  # noqa: E402

SPEC = "charuco:10x7:0.03:0.022:DICT_5X5_100"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=24)
    ap.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)))
    a = ap.parse_args()
    b = parse_target(SPEC)
    K = np.array([[900.0, 0, 511.5], [0, 900.0, 511.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "s"
        imgs = []
        with SessionWriter(root, [CameraInfo("cam0", 1024, 1024)], source="virtual-tank", durable=False) as w:
            for i, T in enumerate(random_poses(b, a.images, rng, distance=(0.35, 0.7), tilt_deg=(15, 50),
                                               spread=0.25)):
                img, _ = render_view(b, K, T, (1024, 1024), noise=2.0, rng=rng)
                imgs.append(img)
                w.write_frame("cam0", i, img)
        det = cv2.aruco.CharucoDetector(b.cv2_board())
        t = time.perf_counter()
        for p in sorted((root / "cam0").glob("*.png")):
            det.detectBoard(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
        t_cv = time.perf_counter() - t
        t = time.perf_counter()
        d1 = detect_session(root, SPEC, out=Path(tmp) / "d1.json", workers=1, progress=False)
        t_1 = time.perf_counter() - t
        t = time.perf_counter()
        detect_session(root, SPEC, out=Path(tmp) / "dn.json", workers=a.workers, progress=False)
        t_n = time.perf_counter() - t
        t = time.perf_counter()
        detect_session(root, SPEC, out=Path(tmp) / "dn.json", workers=a.workers, progress=False)
        t_resume = time.perf_counter() - t
    n = a.images
    print(f"detection, {n} ChArUco images 1024x1024 ({SPEC}):")
    print(f"  cv2 detectBoard loop (read + detect, 1 process): {n / t_cv:6.2f} images/s")
    print(f"  detect_session workers=1:                        {n / t_1:6.2f} images/s  "
          f"({t_1 / t_cv:.2f}x the cv2 loop's time)")
    print(f"  detect_session workers={a.workers}:                        {n / t_n:6.2f} images/s  "
          f"(speed-up {t_1 / t_n:.2f}x over 1 worker)")
    print(f"  resume of a finished session:                    {t_resume:6.3f} s")
    obs = d1.observations("cam0")
    frames, objp, imgp = opencv_inputs(obs, b)
    reps = 3
    t = time.perf_counter()
    for _ in range(reps):
        cv2.calibrateCamera(objp, imgp, (1024, 1024), None, None, flags=cv2.CALIB_RATIONAL_MODEL)
    t_cal_cv = (time.perf_counter() - t) / reps
    t = time.perf_counter()
    for _ in range(reps):
        calibrate_intrinsics(obs, b, (1024, 1024), backend="opencv", model="FULL_OPENCV",
                             uncertainty_distance_m=None)
    t_cal = (time.perf_counter() - t) / reps
    t = time.perf_counter()
    calibrate_intrinsics(obs, b, (1024, 1024), backend="mrcal", model="FULL_OPENCV", uncertainty_distance_m=None)
    t_mr = time.perf_counter() - t
    t = time.perf_counter()
    calibrate_intrinsics(obs, b, (1024, 1024), backend="mrcal", model="FULL_OPENCV", uncertainty_distance_m=1.0)
    t_mru = time.perf_counter() - t
    print(f"calibration, {len(obs)} views, {sum(len(v[0]) for v in obs.values())} corners, FULL_OPENCV:")
    print(f"  cv2.calibrateCamera direct:       {t_cal_cv * 1000:8.1f} ms")
    print(f"  ours, opencv backend:             {t_cal * 1000:8.1f} ms  ({t_cal / t_cal_cv:.2f}x)")
    print(f"  ours, mrcal backend (OPENCV8):    {t_mr * 1000:8.1f} ms  ({t_mr / t_cal_cv:.2f}x)")
    print(f"  ours, mrcal + uncertainty map:    {t_mru * 1000:8.1f} ms")


if __name__ == "__main__":
    main()
