"""Share of the visible ChArUco corners the detector finds on rendered virtual-tank sessions, and their error
against the renderer's truth: how many corners a board really gives per view (docs/calibration.md, protocol).

    .venv/bin/python benchmarks/bench_board_detection.py bubblebox-flatport charuco:20x14:0.0098:0.0072:DICT_4X4_250

Renders `--poses` (default 8) `good` poses (supersample 2, seed 2) into a temporary folder, detects with
`detect_session` (one worker), prints visible / detected corners and the corner error RMS (px).
"""
import argparse
import shutil
import tempfile
import time

import numpy as np

from bubblebox_cal.calibration.board_detection import detect_session
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.simulation.board_sessions import load_ground_truth, simulate_session
from bubblebox_cal.simulation.rig_file import load_rig


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("rig", help="virtual-tank rig preset, e.g. bubblebox-flatport, bubblebox-deepsea")
    ap.add_argument("target", help="board spec, e.g. charuco:20x14:0.0098:0.0072:DICT_4X4_250")
    ap.add_argument("--poses", type=int, default=8)
    a = ap.parse_args()
    board = parse_target(a.target)
    d = tempfile.mkdtemp(prefix="bench_board_detection_")
    try:
        t0 = time.time()
        simulate_session(d, load_rig(a.rig), board, a.poses, seed=2, supersample=2, progress=False, durable=False)
        gt = load_ground_truth(d)
        det = detect_session(d, board, workers=1, progress=False)
        visible = found = 0
        errs = []
        for c in det.camera_names:
            obs = det.observations(c)
            for k, fr in enumerate(gt["frames"]):
                g = fr["cameras"].get(c)
                if g is None:
                    continue
                visible += int(g["visible"].sum())
                if k in obs:
                    ids, px = obs[k]
                    found += len(ids)
                    errs.append(px - g["corners_px"][ids])
        e = np.concatenate(errs) if errs else np.zeros((0, 2))
        print(f"{a.rig} {a.target}: visible {visible}, detected {found} ({found / max(visible, 1):.0%}), corner "
              f"error RMS {np.sqrt(np.nanmean(np.sum(e ** 2, 1))):.3f} px, {time.time() - t0:.0f} s")
    finally:
        shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    main()
