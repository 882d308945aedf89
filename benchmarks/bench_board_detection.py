"""Board detection benchmarks.

1. Share of the visible ChArUco corners the detector finds on rendered virtual-tank sessions, and their error
against the renderer's truth: how many corners a board really gives per view (docs/calibration.md, protocol).

    .venv/bin/python benchmarks/bench_board_detection.py bubblebox-flatport charuco:20x14:0.0098:0.0072:DICT_4X4_250

Renders `--poses` (default 8) `good` poses (supersample 2, seed 2) into a temporary folder, detects with
`detect_session` (one worker), prints visible / detected corners and the corner error RMS (px).

2. `--paper N` (issue 21): N real-looking views per medium (simulation/paper_board.py: a 9 x 7-square 30 mm
board on paper, margin 4-20 mm, dark backing, 0.9-1.3 m from a 1440 x 1080 camera, in air and behind the
dome in water; random glare, uneven light, defocus 0-2 px, texture, noise), and per detector: boards found,
wrong detections (a corner > 1 px from the renderer's truth), rejections, CPU and wall seconds per image.
"before" is the detector of before issue 21 (findChessboardCornersSB, then its exhaustive search, unchecked).

    .venv/bin/python benchmarks/bench_board_detection.py --paper 30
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


def _paper(n: int) -> None:
    import dataclasses
    from pathlib import Path

    import cv2

    from bubblebox_cal.calibration.board_detection import DetectorSettings, _Detector
    from bubblebox_cal.simulation.paper_board import PaperLook, held_board_poses, render_paper_view, tank_camera

    cv2.setNumThreads(1)
    board = parse_target("checkerboard:8x6:0.03")
    rng = np.random.default_rng(5)
    d = Path(tempfile.mkdtemp(prefix="bench_paper_"))
    try:
        sets = {}
        for med in ("air", "water"):
            cam = tank_camera(med)
            items = []
            for i, T in enumerate(held_board_poses(cam, board, n, seed=11 if med == "air" else 12)):
                look = PaperLook(margin_m=rng.uniform(0.004, 0.02), glare=float(rng.choice([0, 0.2, 0.5])),
                                 uneven=rng.uniform(0, 0.5), uneven_angle_rad=rng.uniform(0, 2 * np.pi),
                                 glare_at=tuple(rng.uniform(0.1, 0.9, 2)), defocus_px=float(rng.choice([0, 1, 2])),
                                 texture=rng.uniform(0.02, 0.08), surround=0.3 if med == "air" else 0.55,
                                 noise=rng.uniform(1, 3))
                img, corners, _ = render_paper_view(cam, T, board, look, supersample=2, seed=i)
                p = d / f"{med}{i:03d}.png"
                cv2.imwrite(str(p), img)
                items.append((p, corners))
            sets[med] = items

        def before(spec):
            b = parse_target(spec)
            size = (b.inner_x, b.inner_y)

            def run(path):
                g = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
                ok, c = cv2.findChessboardCornersSB(g, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
                if not ok:
                    ok, c = cv2.findChessboardCornersSB(g, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE |
                                                        cv2.CALIB_CB_EXHAUSTIVE)
                return c.reshape(-1, 2) if ok else None
            return run

        def ours(spec, mode):
            det = _Detector(parse_target(spec), dataclasses.replace(DetectorSettings(), detector=mode))

            def run(path):
                r = det.detect(path)
                return np.asarray(r["pixels"]) if r["status"] == "found" else ("rejected" if r["status"] ==
                                                                                "rejected" else None)
            return run

        cases = [("before (SB only, unchecked)", "checkerboard:8x6:0.03", before("checkerboard:8x6:0.03")),
                 ("auto", "checkerboard:8x6:0.03", ours("checkerboard:8x6:0.03", "auto")),
                 ("classic", "checkerboard:8x6:0.03", ours("checkerboard:8x6:0.03", "classic")),
                 ("sb (checked)", "checkerboard:8x6:0.03", ours("checkerboard:8x6:0.03", "sb")),
                 ("before, spec 9x7 (squares)", "checkerboard:9x7:0.03", before("checkerboard:9x7:0.03")),
                 ("auto, spec 9x7 (squares)", "checkerboard:9x7:0.03", ours("checkerboard:9x7:0.03", "auto"))]
        for label, spec, run in cases:
            for med, items in sets.items():
                found = wrong = rejected = 0
                cpu = wall = 0.0
                for p, truth in items:
                    c0, w0 = time.process_time(), time.perf_counter()
                    px = run(p)
                    cpu += time.process_time() - c0
                    wall += time.perf_counter() - w0
                    if isinstance(px, str):
                        rejected += 1
                    elif px is not None:
                        found += 1
                        if len(px) != len(truth):
                            wrong += 1
                        else:
                            e = min(np.linalg.norm(px - truth, axis=1).max(),
                                    np.linalg.norm(px - truth[::-1], axis=1).max())
                            wrong += e > 1.0
                print(f"{label:30s} {med:5s}: found {found}/{len(items)}, wrong {wrong}, rejected {rejected}, "
                      f"{cpu / len(items):.3f} s CPU, {wall / len(items):.3f} s wall per image", flush=True)
    finally:
        shutil.rmtree(d, ignore_errors=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("rig", nargs="?", help="virtual-tank rig preset, e.g. bubblebox-flatport, bubblebox-deepsea")
    ap.add_argument("target", nargs="?", help="board spec, e.g. charuco:20x14:0.0098:0.0072:DICT_4X4_250")
    ap.add_argument("--poses", type=int, default=8)
    ap.add_argument("--paper", type=int, metavar="N", help="the paper-board matrix with N views per medium")
    a = ap.parse_args()
    if a.paper:
        _paper(a.paper)
        return
    if not (a.rig and a.target):
        ap.error("give RIG TARGET, or --paper N")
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
