"""ROI heat map and deblurring: cost per 1024 x 1024 frame on one core, and blind-PSF accuracy on simulator
images blurred by known kernels.

    .venv/bin/python benchmarks/bench_roi_deblur.py [--frames 20] [--no-accuracy]

Timings are process CPU time with OpenCV and scipy.fft on one thread; the blur itself (cv2.filter2D with the
same kernel, OpenCV's own convolution) is printed alongside as the reference for the ratio."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from bubblebox_cal.reconstruction import deblur, roi
from bubblebox_cal.simulation import bubbles as simulator
from bubblebox_cal.simulation.rig_file import load_rig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from psf_truth import truth_disc, truth_line  # noqa: E402


def cpu_ms(fn, n):
    t = time.process_time()
    for _ in range(n):
        fn()
    return 1000 * (time.process_time() - t) / n


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--no-accuracy", action="store_true")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    rig = load_rig("bubblebox-flatport").rig("water")
    bs = simulator.random_bubbles(5, seed=4, frames=a.frames)
    rng = np.random.default_rng(0)
    frames = [simulator.render(rig, "cam0", [simulator.bubble_state(b, f / 60) for b in bs], noise=1.5, rng=rng)
              for f in range(a.frames)]
    k = truth_line(9, np.pi / 2)
    blurred = [cv2.filter2D(f, -1, k) for f in frames]
    print(f"## speed (one core, ms per 1024x1024 frame, {a.frames} frames of 5 bubbles)")
    n = len(frames)
    print(f"| heat map, background model (scale 0.5) | {cpu_ms(lambda: roi.motion_heat_map(frames, method='background'), 1) / n:.1f} |")
    print(f"| heat map, Farneback flow (scale 0.5) | {cpu_ms(lambda: roi.motion_heat_map(frames, method='flow'), 1) / (n - 1):.1f} |")
    heat = roi.motion_heat_map(frames)
    r = roi.roi_from_heat_map(heat)
    print(f"| roi_from_heat_map (once) | {cpu_ms(lambda: roi.roi_from_heat_map(heat), 5):.1f} |  ROI {r}")
    t = time.process_time()
    d = deblur.Deblurrer.fit(blurred[:3])
    print(f"| blind PSF fit (once, 3 frames, 8 bubbles max) | {1000 * (time.process_time() - t):.0f} |  {d.psf_fit.summary()}")
    img = blurred[5]
    print(f"| reference: cv2.filter2D with the 15x15 kernel | {cpu_ms(lambda: cv2.filter2D(img, -1, k), 10):.1f} |")
    d.apply(img)
    print(f"| Wiener, whole frame (cached filter) | {cpu_ms(lambda: d.apply(img), 10):.1f} |")
    x, y, w, h = r
    sub = img[y:y + h, x:x + w]
    d.apply(sub)
    print(f"| Wiener, ROI only ({w}x{h}) | {cpu_ms(lambda: d.apply(sub), 10):.1f} |")
    rl = deblur.Deblurrer(d.psf_fit, method="richardson-lucy", iterations=30)
    print(f"| Richardson-Lucy 30 iterations, whole frame | {cpu_ms(lambda: rl.apply(img), 1):.0f} |")
    print(f"| Richardson-Lucy 30 iterations, ROI only | {cpu_ms(lambda: rl.apply(sub), 2):.0f} |")
    if a.no_accuracy:
        return
    print("\n## blind PSF accuracy (8 bubbles of 7-14 px radius, 1.5 DN noise, auto kind)")
    print("| truth | estimate | residual disc / Gaussian / motion (DN rms) |")
    sharp = simulator.render(rig, "cam0", [simulator.bubble_state(b, 0.0) for b in simulator.random_bubbles(8, seed=2)])
    sharp = sharp[250:1000, 300:800].astype(float)
    cases = [(f"disc R={r_}", truth_disc(r_), 15) for r_ in (2, 3, 4, 5, 6)]
    cases += [(f"line L={L} at {ang} deg", truth_line(L, np.radians(ang)), 15) for L in (5, 9, 13)
              for ang in (0, 45, 90, 135)]
    cases += [("disc R=8 (size 31)", truth_disc(8, 31), 31), ("line L=17 at 90 deg (size 31)",
                                                              truth_line(17, np.pi / 2, 31), 31)]
    cases += [(f"Gaussian sigma={sg} (cv2.GaussianBlur)", sg, 15) for sg in (1.0, 2.0, 3.0)]
    for name, kk, size in cases:
        bl = cv2.GaussianBlur(sharp, (0, 0), kk) if np.isscalar(kk) else cv2.filter2D(sharp, -1, kk)
        b = np.clip(np.rint(bl + rng.normal(0, 1.5, sharp.shape)), 0, 255).astype(np.uint8)
        f = deblur.fit_psf(b, size=size)
        est = (f"{f.kind} R={f.radius_px:.2f}" if f.kind == "defocus" else
               f"{f.kind} L={f.length_px:.2f} at {np.degrees(f.angle_rad):.1f} deg" if f.kind == "motion" else
               f"{f.kind} sigma={f.sigma_px:.2f}" if f.kind == "gaussian" else f.kind)
        res = " / ".join(f"{v:.2f}" for v in f.residuals.values())
        print(f"| {name} | {est} | {res} |")


if __name__ == "__main__":
    main()
