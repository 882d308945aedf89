"""Seed sweep of the refractive stereo calibration's rig error against ground truth, with the reported
covariance: is the rig rotation within the issue's 0.02° for every noise draw, and is the reported sigma honest?

    .venv/bin/python benchmarks/bench_stereo_rotation.py [--rig flat|dome] [--seeds 0-9]
        [--poses corridor|legacy] [--board stereo|legacy]

40 synchronized pairs, 0.3 px corner noise, the default Bubble Box cameras at 90° (flat ports: `bubblebox-flatport`;
domes: `bubblebox-deepsea`), housings refined jointly from perturbed starting values (tests/calib_scenes.py).
`--poses corridor --board stereo` is the recommended protocol (docs/calibration.md); `legacy` the scene of the
tests before it (boards up to the corridor walls and through them, the 117-corner 14x10 board).

Per seed: |rotation error| (deg), its components about the rig axes, the reported sigma per axis, the chi-square
e^T C^-1 e of the error under the reported 3x3 covariance (mean 3 if the covariance is right and the estimate
unbiased), translation error (mm), time. Then the summary: max, mean error over seeds in units of its standard
error (bias), mean chi-square, RMS |e| vs sqrt(trace C).
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import calib_scenes as S  # noqa: E402
from bubblebox_cal.calibration import workflows as W  # noqa: E402
from bubblebox_cal.geometry.camera import Camera  # noqa: E402
from bubblebox_cal.simulation.default_cameras import bubblebox_dome_camera, bubblebox_flatport_camera  # noqa: E402


def run(rig_kind, seed, poses_kind, board):
    rng = np.random.default_rng(seed)
    cam = bubblebox_flatport_camera() if rig_kind == "flat" else bubblebox_dome_camera()
    truth = {"cam0": cam, "cam1": cam}
    rig = S.rig_90()
    if poses_kind == "corridor":
        boards = S.corridor_board_poses(40, rng, board=board)
    else:
        boards = S.board_poses(40, rng, tilt_sigma=0.5, spread=0.06)  # uses S.BOARD's centre
    views, _ = S.observe(truth, rig, boards, rng, board=board)
    h = cam.housing
    d = np.zeros(len(h.param_names))
    d[:3] = [0.01, -0.01, 0.0015] if h.kind == "flat" else [0.001, -0.001, 0.001]
    start = {k: Camera(cam.lens, h.apply_update(d)) for k in truth}
    t0 = time.perf_counter()
    r = W.calibrate_stereo(start, views, refine_housings=True, compare_perspective=False, n_samples=0).result
    dt = time.perf_counter() - t0
    e = Rotation.from_matrix(r.rig_from_camera["cam1"][:3, :3] @ rig["cam1"][:3, :3].T).as_rotvec()  # rig axes
    i = r.parameter_names.index("camera_pose[cam1].rx")
    C = r.covariance[i:i + 3, i:i + 3]
    te = r.rig_from_camera["cam1"][:3, 3] - rig["cam1"][:3, 3]
    return e, C, te, dt, np.mean([len(v.pixels) for v in views])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rig", choices=("flat", "dome"), default="flat")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--poses", choices=("corridor", "legacy"), default="corridor")
    ap.add_argument("--board", choices=("stereo", "legacy"), default="stereo")
    a = ap.parse_args()
    s0, s1 = map(int, a.seeds.split("-"))
    board = S.STEREO_BOARD if a.board == "stereo" else S.BOARD
    print(f"rig {a.rig}, poses {a.poses}, board {board.spec}, 40 pairs, 0.3 px")
    E, Cs, T, ts = [], [], [], []
    for seed in range(s0, s1 + 1):
        e, C, te, dt, nc = run(a.rig, seed, a.poses, board)
        chi2 = float(e @ np.linalg.solve(C, e))
        print(f"seed {seed}: |e| {np.degrees(np.linalg.norm(e)):.4f} deg, e {np.degrees(e).round(4)}, "
              f"sigma {np.degrees(np.sqrt(np.diag(C))).round(4)}, chi2 {chi2:.2f}, |t| {np.linalg.norm(te) * 1e3:.4f} mm, "
              f"{nc:.0f} corners/view, {dt:.1f} s", flush=True)
        E.append(e), Cs.append(C), T.append(te), ts.append(dt)
    E, Cs, T = np.array(E), np.array(Cs), np.array(T)
    n = len(E)
    mags = np.degrees(np.linalg.norm(E, axis=1))
    sd = np.sqrt(np.mean([np.diag(c) for c in Cs], axis=0))
    chi = np.array([e @ np.linalg.solve(c, e) for e, c in zip(E, Cs)])
    print(f"\n|rotation error| deg: max {mags.max():.4f}, median {np.median(mags):.4f}, > 0.02°: {(mags > 0.02).sum()} of {n}")
    print(f"mean error / its standard error (bias test): {(E.mean(0) / (sd / np.sqrt(n))).round(2)}")
    print(f"mean chi2 {chi.mean():.2f} (3 +- {np.sqrt(6 / n):.2f}); RMS |e| {np.degrees(np.sqrt(np.mean(np.sum(E ** 2, 1)))):.4f}"
          f" deg vs reported sqrt(trace C) {np.degrees(np.sqrt(np.mean(np.trace(Cs, axis1=1, axis2=2)))):.4f} deg")
    print(f"|translation error| mm: max {np.linalg.norm(T, axis=1).max() * 1e3:.4f}; median time {np.median(ts):.1f} s")


if __name__ == "__main__":
    main()
