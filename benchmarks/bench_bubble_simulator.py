"""Bubble simulator render speed: the paper's Table 1 scene (300 bubbles, 100 frames at 20 Hz, 3 plumes) through
the 3-camera flat-port rig, supersample 2, with the exact ray cache and without it (every ray back-projected every
frame), end to end (rendering + PNG + ground truth), in one run; checks that the two sessions' images are equal.

    .venv/bin/python benchmarks/bench_bubble_simulator.py [--frames 100] [--rig bubblebox-flatport-3cam] [--only cached]

Prints a markdown row per mode: frames, camera-frames/s, wall time, ray-cache tiles and memory.
"""
import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from bubblebox_cal.simulation import bubbles as S
from bubblebox_cal.simulation.rig_file import load_rig


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--rig", default="bubblebox-flatport-3cam")
    ap.add_argument("--supersample", type=int, default=2)
    ap.add_argument("--only", choices=("cached", "uncached"), default=None)
    a = ap.parse_args()
    vr = load_rig(a.rig)
    rig = vr.rig("water")
    cams = tuple(vr.names)
    bubbles = S.paper_table1_bubbles(0, frames=max(a.frames, 10))
    modes = [m for m in ("cached", "uncached") if a.only in (None, m)]
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for m in modes:
            t0 = time.perf_counter()
            cpu0 = time.process_time()
            truth = S.simulate_sequence(rig, Path(tmp) / m, bubbles, frames=a.frames, fps=S.PAPER_TABLE1_FPS,
                                        cameras=cams, supersample=a.supersample, ray_cache=(m == "cached"),
                                        rig_name=vr.name, scene="paper-table1")
            wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
            rc = truth["ray_cache"]
            tiles = sum(v["tiles"] for v in rc.values()) if rc else 0
            mb = sum(v["bytes"] for v in rc.values()) / 2 ** 20 if rc else 0
            rows.append((m, wall, cpu, tiles, mb, truth["summary"]))
        if len(modes) == 2:
            same = all(np.array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED),
                                      cv2.imread(str(Path(tmp) / "uncached" / p.relative_to(Path(tmp) / "cached")),
                                                 cv2.IMREAD_UNCHANGED))
                       for p in sorted((Path(tmp) / "cached").glob("cam*/*.png")))
            print(f"images identical (cached vs uncached): {same}")
    n = a.frames * len(cams)
    print("| mode | frames x cameras | wall s | CPU s | camera-frames/s (CPU) | cache tiles | cache MiB |")
    print("|---|---|---|---|---|---|---|")
    for m, wall, cpu, tiles, mb, sm in rows:
        print(f"| {m} | {a.frames} x {len(cams)} | {wall:.1f} | {cpu:.1f} | {n / cpu:.2f} | {tiles} | {mb:.0f} |")
    sm = rows[0][5]
    print(f"min frames fully visible in all {len(cams)} cameras: {sm['min_frames_visible_all']}; overlaps "
          + ", ".join(f"{c}: {v['overlap_fraction']:.3f}" for c, v in sm["overlaps"].items()))


if __name__ == "__main__":
    main()
