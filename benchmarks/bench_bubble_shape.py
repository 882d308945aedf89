"""Per-bubble cost of the 3D shape: the cone-intersection ellipsoid (2 views x 48 contour samples) against the
first slice's `silhouette_axes` (back-projects every filled-silhouette pixel), on the same simulator bubbles
(flat-port Bubble Box, 90 deg), in one run. Median of interleaved repeats over the bubbles.

    .venv/bin/python benchmarks/bench_bubble_shape.py --bubbles 8 --repeat 20
"""
import argparse
import time

import cv2
import numpy as np

from bubblebox_cal.geometry.triangulation import triangulate_pixels
from bubblebox_cal.reconstruction import shape
from bubblebox_cal.simulation import bubbles as simulator
from bubblebox_cal.simulation.rig_file import load_rig


def _bubble(rig, rng):
    b = simulator.BubbleSpec(0, 0, float(rng.uniform(0.002, 0.006)), np.r_[rng.uniform(-0.04, 0.04, 2), 0.0],
                             0.2, 0.0, 4.0, 0.0, 0.0, float(rng.uniform(1.0, 1.5)), 0.0)
    st = simulator.bubble_state(b, 0.0)
    views, pix, cen = [], [], []
    for cam in ("cam0", "cam1"):
        img = simulator.render(rig, cam, [st], noise=1.0, rng=rng)
        thr = 0.5 * (float(np.median(img[::4, ::4])) + 26.0)
        m = (img < thr).astype(np.uint8)
        cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        c = max(cs, key=cv2.contourArea).reshape(-1, 2)
        f = np.zeros_like(m)
        cv2.drawContours(f, [c], -1, 1, thickness=cv2.FILLED)
        vv, uu = np.nonzero(f)
        views.append((cam, c, img, thr))
        pix.append(np.c_[uu, vv].astype(float))
        cen.append(c.mean(0))
    X, _, _ = triangulate_pixels(rig, "cam0", cen[0][None], "cam1", cen[1][None])
    return st, views, pix, X[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bubbles", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=20)
    a = ap.parse_args()
    rig = load_rig("bubblebox-flatport").rig("water")
    rng = np.random.default_rng(1)
    data = [_bubble(rig, rng) for _ in range(a.bubbles)]
    # the rays of the samples, for the fit-only timings
    rays = []
    for st, views, pix, X in data:
        O, D, V = [], [], []
        for k, (cam, c, img, thr) in enumerate(views):
            E, _ = shape.contour_samples(c, 48, image=img, threshold=thr)
            o, d = rig.backproject(cam, E)
            O.append(o), D.append(d), V.append(np.full(len(o), k))
        rays.append((np.vstack(O), np.vstack(D), np.concatenate(V)))
    pix_rays = [[rig.backproject(c, p) for c, p in zip(("cam0", "cam1"), pix)] for _, _, pix, _ in data]

    jobs = {
        "silhouette_axes, 2 views (back-projects every silhouette pixel)": lambda i: [
            shape.silhouette_axes(rig, c, p, data[i][3]) for c, p in zip(("cam0", "cam1"), data[i][2])],
        "silhouette_axes, 2 views, rays given (moments only)": lambda i: [
            shape.silhouette_axes(rig, c, p, data[i][3], r) for c, p, r in
            zip(("cam0", "cam1"), data[i][2], pix_rays[i])],
        "contour_samples 2 x 48 (sub-pixel edge)": lambda i: [
            shape.contour_samples(c, 48, image=img, threshold=thr) for _, c, img, thr in data[i][1]],
        "back-project 2 x 48 samples (Rig.backproject)": lambda i: [
            rig.backproject(cam, shape.contour_samples(c, 48)[0]) for cam, c, _, _ in data[i][1]],
        "ellipsoid_from_rays vertical-axis, no ambiguity": lambda i: shape.ellipsoid_from_rays(
            *rays[i], data[i][3], ambiguity=False),
        "ellipsoid_from_rays vertical-axis + ambiguity": lambda i: shape.ellipsoid_from_rays(*rays[i], data[i][3]),
        "ellipsoid_from_rays none + ambiguity": lambda i: shape.ellipsoid_from_rays(*rays[i], data[i][3],
                                                                                    prior="none"),
        "ellipsoid_from_silhouettes vertical-axis (all of it)": lambda i: shape.ellipsoid_from_silhouettes(
            rig, data[i][1], data[i][3]),
        "ellipsoids_from_silhouettes, all bubbles in one call (/ bubble)": lambda i: shape.ellipsoids_from_silhouettes(
            rig, [(x[1], x[3]) for x in data]) if i == 0 else None,
        "  same, ambiguity=False (/ bubble)": lambda i: shape.ellipsoids_from_silhouettes(
            rig, [(x[1], x[3]) for x in data], ambiguity=False) if i == 0 else None,
    }
    t = {k: [] for k in jobs}
    cpu = {k: [] for k in jobs}
    for _ in range(a.repeat):
        for k, fn in jobs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            for i in range(len(data)):
                fn(i)
            t[k].append((time.perf_counter() - t0) / len(data))
            cpu[k].append((time.process_time() - c0) / len(data))
    ref = np.median(t[next(iter(jobs))])
    print(f"{a.bubbles} bubbles (2-6 mm), {a.repeat} interleaved repeats, median per bubble "
          "(wall ms, CPU ms of this process, wall ratio):")
    for k, v in t.items():
        m = float(np.median(v))
        print(f"  {k:68s} {m * 1e3:7.3f} ms  cpu {np.median(cpu[k]) * 1e3:7.3f} ms  "
              f"({m / ref:.2f} x silhouette_axes)")
    errs = [shape.ellipsoid_from_silhouettes(rig, v, X).volume_m3 / st["volume_m3"] - 1 for st, v, _, X in data]
    mom = []
    for st, v, pix, X in data:
        (h0, v0, _), (h1, v1, _) = [shape.silhouette_axes(rig, c, p, X) for c, p in zip(("cam0", "cam1"), pix)]
        mom.append(shape.ellipsoid_volume(h0, h1, 0.5 * (v0 + v1)) / st["volume_m3"] - 1)
    print(f"volume error: cone fit max |{np.max(np.abs(errs)) * 100:.2f}| %, "
          f"silhouette_axes max |{np.max(np.abs(mom)) * 100:.2f}| %")


if __name__ == "__main__":
    main()
