"""Sensitivity of `bubblebox-cal health` (bubble footage only) to a moved camera.

Scenes: simulated bubble sequences through the flat-port Bubble Box (`simulate-bubbles`, 40 frames at 60 Hz).
Bundles: the true rig in camera 0's frame (what a calibration produces), its true world frame; then one camera
turned by ANGLE about one of its own axes or moved by SHIFT along one, everything else unchanged. Prints one
markdown row per (scene, bundle): the verdict and the values the verdict is made of.

    .venv/bin/python benchmarks/health_sensitivity.py [--angle-deg 0.1] [--shift-mm 0.5] [--work DIR]
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bubblebox_cal.bundle import world  # noqa: E402
from bubblebox_cal.bundle.format import make_bundle, with_validation, write_bundle  # noqa: E402
from bubblebox_cal.bundle.loader import load_bundle  # noqa: E402
from bubblebox_cal.cli import main as cli  # noqa: E402
from bubblebox_cal.geometry.poses import invert  # noqa: E402
from bubblebox_cal.geometry.rig import Rig  # noqa: E402
from bubblebox_cal.reconstruction import health  # noqa: E402
from bubblebox_cal.simulation.rig_file import load_rig  # noqa: E402
from bubblebox_core.session import open_session  # noqa: E402

SCENES = [(15, 4), (30, 4), (20, 7)]   # (bubbles, seed), 40 frames each


def rotation(axis: int, deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(4)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def cam0_frame_bundle(path, move=None):
    """The true flat-port rig in cam0's frame with its true world frame; `move` = (camera, 4x4 camera_from_moved)."""
    vr = load_rig("bubblebox-flatport")
    true = vr.rig("water")
    c0 = invert(true.rig_from_camera["cam0"])
    T = {k: c0 @ v for k, v in true.rig_from_camera.items()}
    if move is not None:
        T[move[0]] = T[move[0]] @ move[1]
    doc = make_bundle(Rig(dict(true.cameras), T), water=vr.water_index, method="benchmark", operator="bench",
                      world=world.section(true.rig_from_camera["cam0"], "given"))
    doc = with_validation(doc, {"verdict": "PASS", "reason": "benchmark", "checks": [],
                                "validated_utc": "2026-01-01T00:00:00Z", "profile": {"name": "bench"}})
    return load_bundle(write_bundle(doc, path))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--angle-deg", type=float, default=0.1)
    ap.add_argument("--shift-mm", type=float, default=0.5)
    ap.add_argument("--work", default="/tmp/bubblebox-health-bench")
    a = ap.parse_args()
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    moves = [("true", None)]
    for cam in ("cam0", "cam1"):
        for ax, name in enumerate("xyz"):
            moves.append((f"{cam} turned {a.angle_deg:g} deg about {name}", (cam, rotation(ax, a.angle_deg))))
        for ax, name in enumerate("xyz"):
            T = np.eye(4)
            T[ax, 3] = a.shift_mm * 1e-3
            moves.append((f"{cam} moved {a.shift_mm:g} mm along {name}", (cam, T)))
    print("| scene | bundle | verdict | epipolar px | epipolar mm | matched | up dev deg | matched obs |")
    print("|---|---|---|---|---|---|---|---|")
    t0 = time.process_time()
    for n, seed in SCENES:
        seq = work / f"seq{n}_{seed}"
        if not (seq / "ground_truth").exists():
            cli(["simulate-bubbles", "--rig", "bubblebox-flatport", "--bubbles", str(n), "--frames", "40",
                 "--seed", str(seed), "--out", str(seq), "--no-progress", "--overwrite"])
        session = open_session([str(seq)])
        for k, (label, move) in enumerate(moves):
            rig = cam0_frame_bundle(work / f"b{k}.json", move)
            r = health.check(rig, session).to_dict()
            dev = r["up_deviation_deg"]
            print(f"| {n} bubbles seed {seed} | {label} | {r['verdict']} | {r['epipolar_rms_px']:.3f} | "
                  f"{r['epipolar_rms_mm']:.4f} | {r['matched_fraction']:.2f} | "
                  f"{'n/a' if dev is None else f'{dev:.2f}'} | {r['matched_observations']} |", flush=True)
    print(f"\nCPU {time.process_time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
