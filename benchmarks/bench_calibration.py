"""Refractive stereo calibration: our adjustment (40 pairs x 2 cameras, housings refined) vs OpenCV's
perspective stereoCalibrate on the same corners, and the accuracy of both against ground truth.

    .venv/bin/python benchmarks/bench_calibration.py [--pairs 40] [--noise 0.3] [--seed 0] [--board stereo|legacy]

Boards: the recommended stereo protocol (docs/calibration.md): the 247-corner 20x14 ChArUco of 9.8 mm squares held
inside the corridor (`--board legacy`: the 117-corner 14x10 board, same poses).

Prints a markdown table: per housing, time (ours, OpenCV, ratio), RMS, rig error and the 3D distance error of
triangulated board corners at the corridor centre for the refractive and the perspective model.
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import calib_scenes as S  # noqa: E402
from bubblebox_cal.calibration import workflows as W  # noqa: E402
from bubblebox_cal.geometry import poses  # noqa: E402
from bubblebox_cal.geometry.camera import Camera  # noqa: E402
from bubblebox_cal.geometry.lenses.models import LensModel  # noqa: E402
from bubblebox_cal.geometry.triangulation import triangulate_midpoint  # noqa: E402
from bubblebox_cal.simulation.default_cameras import bubblebox_dome_camera, bubblebox_flatport_camera, gopro_flat_camera  # noqa: E402


def distance_rms(cameras, rig_from_camera, exact, n_frames, board):
    X = board.corner_points()
    errs = []
    for f in range(n_frames):
        if ("cam0", f) not in exact or ("cam1", f) not in exact:
            continue
        (ids0, px0), (ids1, px1) = exact[("cam0", f)], exact[("cam1", f)]
        common, i0, i1 = np.intersect1d(ids0, ids1, return_indices=True)
        if len(common) < 4:
            continue
        rays = []
        for k, px in (("cam0", px0[i0]), ("cam1", px1[i1])):
            o, d = cameras[k].backproject(px)
            T = np.asarray(rig_from_camera[k])
            rays.append((poses.transform(T, o), poses.rotate(T, d)))
        P = triangulate_midpoint(rays[0][0], rays[0][1], rays[1][0], rays[1][1])[0]
        D = np.linalg.norm(P[:, None] - P[None], axis=-1)
        Dt = np.linalg.norm(X[common][:, None] - X[common][None], axis=-1)
        errs.append((D - Dt)[np.triu_indices(len(common), 1)])
    e = np.concatenate(errs)
    return float(np.sqrt(np.nanmean(e ** 2)))


def perturbed(cam):
    h = cam.housing
    n = len(h.param_names)
    delta = np.zeros(n)
    delta[:3] = [0.01, -0.01, 0.0015] if h.kind == "flat" else [0.001, -0.001, 0.001]
    return Camera(cam.lens, h.apply_update(delta))


def run(name, cam, args):
    rng = np.random.default_rng(args.seed)
    truth = {"cam0": cam, "cam1": cam}
    rig = S.rig_90()
    board = S.STEREO_BOARD if args.board == "stereo" else S.BOARD
    boards = S.corridor_board_poses(args.pairs, rng, board=board)
    views, exact = S.observe(truth, rig, boards, rng, noise_px=args.noise, board=board)
    start = {k: perturbed(c) for k, c in truth.items()}
    t0 = time.perf_counter()
    rep = W.calibrate_stereo(start, views, refine_housings=True, compare_perspective=False, n_samples=50)
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    persp = W._perspective_fit(start, views, None, None, ["cam1"])
    t_cv = time.perf_counter() - t0
    r = rep.result
    err = poses.invert(rig["cam1"]) @ r.rig_from_camera["cam1"]
    pc = {k: Camera(LensModel.from_dict(d)) for k, d in persp["cameras"].items()}
    return {
        "name": name, "views": len(views), "t_ours": t_ours, "t_cv": t_cv,
        "rms": r.rms_px, "rms_p": persp["rms_px"],
        "rig_t_mm": np.linalg.norm(err[:3, 3]) * 1e3,
        "rig_r_deg": np.degrees(np.linalg.norm(poses.rt_from_matrix(err)[0])),
        "d3": distance_rms(r.cameras, r.rig_from_camera, exact, args.pairs, board) * 1e3,
        "d3_p": distance_rms(pc, persp["rig_from_camera"], exact, args.pairs, board) * 1e3,
        "tri": rep.triangulation_std_m * 1e3,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--noise", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--board", choices=("stereo", "legacy"), default="stereo")
    args = ap.parse_args()
    rows = [run("bubblebox flat port (air|glass|water|acrylic|water)", bubblebox_flatport_camera(), args),
            run("bubblebox dome (10 cm, decentred)", bubblebox_dome_camera(), args),
            run("GoPro-class flat housing", gopro_flat_camera(), args)]
    print(f"{args.pairs} synchronized pairs, {args.noise} px corner noise, seed {args.seed}, board {args.board}\n")
    print("| housing | views | ours s | OpenCV s | ratio | RMS px refractive / perspective | rig error mm / deg "
          "| 3D distance RMS mm refractive / perspective | calib. triangulation std mm |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['name']} | {r['views']} | {r['t_ours']:.2f} | {r['t_cv']:.2f} | {r['t_ours'] / r['t_cv']:.1f} "
              f"| {r['rms']:.3f} / {r['rms_p']:.3f} | {r['rig_t_mm']:.3f} / {r['rig_r_deg']:.4f} "
              f"| {r['d3']:.4f} / {r['d3_p']:.4f} | {r['tri']:.4f} |")


if __name__ == "__main__":
    main()
