"""Accuracy table of the cone-intersection ellipsoid (docs/bubble-shape.md): simulator bubbles (1-10 mm,
spheres / oblate vertical spheroids / 20 deg tilted spheroids, three corridor positions) seen by the
bubblebox-flatport-3cam cameras: cam0/cam1 at 90 deg and cam0/cam2 at 20 deg (the same bubbles), sub-pixel
edges, both priors. Prints a markdown table.

    .venv/bin/python benchmarks/bubble_shape_accuracy.py
"""
import cv2
import numpy as np

from bubblebox_cal.geometry.triangulation import triangulate_pixels
from bubblebox_cal.reconstruction import shape
from bubblebox_cal.simulation import bubbles as simulator
from bubblebox_cal.simulation.rig_file import load_rig

PAIRS = {90: ("cam0", "cam1"), 20: ("cam0", "cam2")}


def rigs():
    rig = load_rig("bubblebox-flatport-3cam").rig("water")
    return {deg: (rig, cams) for deg, cams in PAIRS.items()}


def views(pair, st):
    rig, cams = pair
    out, cen = [], []
    for cam in cams:
        img = simulator.render(rig, cam, [st])
        thr = 0.5 * (float(np.median(img[::4, ::4])) + 26.0)
        cs, _ = cv2.findContours((img < thr).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        c = max(cs, key=cv2.contourArea).reshape(-1, 2)
        out.append((cam, c, img, thr))
        cen.append(c.mean(0))
    X, _, _ = triangulate_pixels(rig, cams[0], cen[0][None], cams[1], cen[1][None])
    return out, X[0]


def main():
    R = rigs()
    classes = {"sphere": (1.0, 0.0), "oblate 1.5": (1.5, 0.0), "oblate 1.5, tilt 20°": (1.5, 20.0)}
    print("| baseline | bubbles | d (mm) | prior | median abs dV | max abs dV | median axis err (°) | "
          "median ambiguity | failed |")
    print("|---|---|---|---|---|---|---|---|---|")
    for deg in (90, 20):
        for cname, (asp, tilt) in classes.items():
            for dset in ((0.001,), (0.002, 0.004), (0.007, 0.010)):
                res = {p: [] for p in shape.PRIORS}
                for d in dset:
                    for pos in ((0, 0, 0), (0.03, -0.04, 0.05), (-0.04, 0.05, -0.06)):
                        b = simulator.BubbleSpec(0, 0, d, np.asarray(pos, float), 0.2, 0.0, 4.0, 0.0, 0.0,
                                                 asp, np.radians(tilt))
                        st = simulator.bubble_state(b, 0.0)
                        v, X = views(R[deg], st)
                        for p in shape.PRIORS:
                            f = shape.ellipsoid_from_silhouettes(R[deg][0], v, X, prior=p)
                            ax = np.degrees(np.arccos(min(1, abs(st["rig_from_bubble"][:, 2]
                                                                 @ f.rig_from_ellipsoid[:, 2])))) \
                                if f.success else np.nan
                            res[p].append((f.volume_m3 / st["volume_m3"] - 1, ax, f.ambiguity, f.success))
                for p, r in res.items():
                    r = np.array(r, float)
                    ok = r[:, 3] > 0
                    dv = np.abs(r[ok, 0])
                    axs = f"{np.median(r[ok, 1]):.1f}" if cname != "sphere" else "–"
                    print(f"| {deg}° | {cname} | {'/'.join(f'{x * 1e3:g}' for x in dset)} | {p} | "
                          f"{np.median(dv) * 100:.2f} % | {dv.max() * 100:.2f} % | {axs} | "
                          f"{np.median(r[ok, 2]):.2g} | {int((~ok).sum())} |")


if __name__ == "__main__":
    main()
