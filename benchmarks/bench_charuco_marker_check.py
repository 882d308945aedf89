"""Issue 21d: the per-corner ChArUco marker check, measured on rendered sessions against the renderer's truth.

For each (preset, medium, seed) cell: views found / views with >= 30 % of the corners visible, corners used,
corners > 1 px off truth and corners dropped by the marker check, for 21c's detector (check off), this one, and
this one with OpenCV's `CharucoParameters.checkMarkers` off. Figures in docs/benchmarks.md.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_charuco_marker_check.py [OUT_DIR]   (~1 min on 1 core)
"""
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

from bubblebox_cal.calibration import board_detection as bd
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.simulation.board_sessions import load_ground_truth, simulate_session
from bubblebox_cal.simulation.rig_file import load_rig

SPEC = "charuco:10x7:0.020:0.015:DICT_5X5_100"
CELLS = [("bubblebox-deepsea", "water", 3), ("bubblebox-deepsea", "air", 3), ("bubblebox-deepsea", "water", 5),
         ("bubblebox-flatport", "water", 3), ("bubblebox-flatport", "water", 5), ("gopro-tank", "air", 3),
         ("gopro-tank", "water", 5)]
CHECK_MARKERS = {"on": True}
_init = bd._Detector.__init__


def _init_with_check_markers(self, board, settings):
    _init(self, board, settings)
    if board.kind == "charuco":
        cp = cv2.aruco.CharucoParameters()
        cp.tryRefineMarkers = True
        cp.checkMarkers = CHECK_MARKERS["on"]
        dp = cv2.aruco.DetectorParameters()
        dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.detector = cv2.aruco.CharucoDetector(self.cv_board, cp, dp)


def main(root: Path) -> None:
    bd._Detector.__init__ = _init_with_check_markers  # workers=1: detection runs in this process
    for rig, medium, seed in CELLS:
        out = root / f"{rig}_{medium}_{seed}"
        if not (out / "session.json").exists():
            shutil.rmtree(out, ignore_errors=True)
            simulate_session(out, load_rig(rig), parse_target(SPEC), 6, seed=seed, supersample=1, medium=medium,
                             progress=False, durable=False)
        gt = load_ground_truth(out)
        for label, limit, cm in [("21c (no marker check)", 1e9, True), ("marker check", 0.8, True),
                                 ("marker check, checkMarkers off", 0.8, False)]:
            CHECK_MARKERS["on"] = cm
            det = bd.detect_session(out, SPEC, out=out.with_name(out.name + f".{limit:g}.{cm}.json"),
                                    progress=False, workers=1, resume=False,
                                    settings=bd.DetectorSettings(max_marker_offset_px=limit))
            found = visible = wrong = used = dropped = 0
            for fr in gt["frames"]:
                for c, cc in fr["cameras"].items():
                    r = det.results(c).get(fr["frame"])
                    if not cc["captured"] or r is None:
                        continue
                    visible += bool(cc["visible"].sum() >= 0.3 * len(cc["visible"]))
                    dropped += (r.get("checks") or {}).get("marker_dropped", 0)
                    if r["status"] == "found":
                        ids = np.asarray(r["ids"])
                        err = np.linalg.norm(np.asarray(r["pixels"]) - cc["corners_px"][ids], axis=1)
                        found, used, wrong = found + 1, used + len(ids), wrong + int((err > 1).sum())
            print(f"| {rig}, {medium}, seed {seed} | {label} | {found}/{visible} | {used} | {wrong} | {dropped} |",
                  flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/charuco_marker_check"))
