"""Best-perspective fit of the caustic check, timed in one run against OpenCV's calibrateCamera on the same
pixel <-> point pairs (one non-planar view, intrinsic guess = the in-air lens, k3 fixed = OPENCV model).

    .venv/bin/python benchmarks/bench_caustic_fit.py [--grid 31] [--depths 7] [--repeat 3] [--json]

Data: the default Bubble Box flat-port camera, corridor range 0.110-0.306 m. Reports the time of each solver
(best of --repeat), the ratio, and the RMS each reaches (ours must not be worse).
"""
from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np

from bubblebox_cal.analysis import caustic as C
from bubblebox_cal.simulation.default_cameras import bubblebox_flatport_camera


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=int, default=31)
    ap.add_argument("--depths", type=int, default=7)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    cam = bubblebox_flatport_camera()
    px, X, _, ok = C.points_at_depths(cam, C.pixel_grid(cam.width, cam.height, a.grid),
                                      np.linspace(0.110, 0.306, a.depths))
    px, X = px[ok], X[ok]

    def ours():
        return C.fit_perspective(cam, (0.110, 0.306), samples=(px, X))

    def opencv():
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 500, 1e-14)
        return cv2.calibrateCamera([X.astype(np.float32)], [px.astype(np.float32)], (cam.width, cam.height),
                                   cam.lens.camera_matrix(), np.zeros(5),
                                   flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3, criteria=crit)

    def best(fn):
        ts = []
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            out = fn()
            ts.append(time.perf_counter() - t0)
        return min(ts), out

    t_ours, fit = best(ours)
    t_cv, (_, K, dist, rv, tv) = best(opencv)
    rms_ours = float(np.sqrt(np.mean(np.sum((fit.project(X) - px) ** 2, axis=1))))
    proj, _ = cv2.projectPoints(X, rv[0], tv[0], K, dist)
    rms_cv = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - px) ** 2, axis=1))))
    doc = {"samples": int(len(px)), "ours_s": t_ours, "opencv_s": t_cv, "ratio_ours_over_opencv": t_ours / t_cv,
           "rms_ours_px": rms_ours, "rms_opencv_px": rms_cv, "nfev": fit.nfev}
    if a.json:
        print(json.dumps(doc, indent=2))
    else:
        print(f"{doc['samples']} samples: ours {t_ours * 1e3:.0f} ms (RMS {rms_ours:.6f} px, {fit.nfev} evaluations), "
              f"cv2.calibrateCamera {t_cv * 1e3:.0f} ms (RMS {rms_cv:.6f} px); ours/OpenCV = {t_ours / t_cv:.2f}")


if __name__ == "__main__":
    main()
