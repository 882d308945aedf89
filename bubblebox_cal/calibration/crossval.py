"""k-fold cross-validation of a stereo calibration: recalibrate without each fold's frames, then measure the
held-out views' reprojection error (target poses fitted, cameras and rig held at the fold's calibration)."""
from __future__ import annotations

import numpy as np

from bubblebox_cal.calibration.adjustment import Adjustment, Estimate, View
from bubblebox_cal.calibration.initialization import initial_poses
from bubblebox_cal.calibration.targets import Board
from bubblebox_cal.calibration.workflows import calibrate_stereo
from bubblebox_core.errors import InputError


def kfold_holdout(rig, observations: dict, board: Board, *, folds: int = 4, refine_housings: bool = True,
                  cameras: tuple[str, str] | None = None) -> dict:
    """Mean held-out RMS (px) over `folds` folds of the synchronized frames, the training RMS beside it.

    `rig`: a Rig whose cameras (lens + housing) are the starting values; `observations`: {camera: {frame:
    (ids, pixels)}} of `board`."""
    names = list(cameras or rig.names[:2])
    X = board.corner_points()
    views = [View(c, int(f), X[np.asarray(ids, int)], np.asarray(px, float), np.asarray(ids, int))
             for c in names for f, (ids, px) in observations[c].items() if len(ids) >= 6]
    frames = sorted({v.frame for v in views})
    if len(frames) < 2 * folds:
        raise InputError(f"k-fold with {folds} folds needs at least {2 * folds} frames, got {len(frames)}")
    order = np.random.default_rng(0).permutation(frames)
    per_fold = []
    for k in range(folds):
        held = set(int(f) for f in order[k::folds])
        train = [v for v in views if v.frame not in held]
        test = [v for v in views if v.frame in held]
        rep = calibrate_stereo({c: rig.cameras[c] for c in names}, train, refine_housings=refine_housings,
                               compare_perspective=False, n_samples=0)
        r = rep.result
        st = initial_poses(r.cameras, test, reference=names[0], known_rig_from_camera=r.rig_from_camera)
        hold = Adjustment(r.cameras, st.views, r.rig_from_camera, st.rig_from_target, Estimate()).solve()
        per_fold.append({"held_out_frames": sorted(held), "train_rms_px": r.rms_px, "held_out_rms_px": hold.rms_px})
    return {"folds": folds, "held_out_rms_px": float(np.mean([p["held_out_rms_px"] for p in per_fold])),
            "train_rms_px": float(np.mean([p["train_rms_px"] for p in per_fold])), "per_fold": per_fold}
