"""The world frame from a reference board view: the board hung plumb (rows horizontal, top up) or laid level (face
up) at a known place in the corridor, seen by the calibrated cameras in one synchronized frame.

Its corners are triangulated through the rig's refractive model, the board's corner grid is fitted to them
(least-squares rigid transform), and the board's axes give up and the origin (its centre): `world.world_from_board`.
"""
from __future__ import annotations

import math

import numpy as np

from bubblebox_cal.bundle import world as _world
from bubblebox_cal.bundle.world import WorldFrameError
from bubblebox_cal.calibration.session_views import views_from_session
from bubblebox_cal.geometry.triangulation import triangulate_midpoint

MIN_CORNERS = 12


def fit_rigid(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """4x4 T minimising sum |T A_i - B_i|^2 (Kabsch), A, B (N,3)."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


def world_from_views(rig, views, frame: int, board, mount: str, *, source_name: str = "session") -> dict:
    """The bundle's `world` section from the views (calibration.adjustment.View, with ids) of `frame`.

    WorldFrameError when the frame is not in the views, fewer than two cameras or MIN_CORNERS common corners
    saw it. Uncertainty: from the RMS of the rigid fit (corner noise), not from how plumb the board hung."""
    if mount not in _world.MOUNTS:
        raise WorldFrameError(f"--world-board-mount {mount!r}: use plumb or level")
    frames = sorted({v.frame for v in views})
    mine = {v.camera: v for v in views if v.frame == frame and v.camera in rig.cameras}
    if frame not in frames:
        raise WorldFrameError(f"--world-board {frame}: {source_name} has no board view with that frame index "
                              f"(frames with a detected board: {_ranges(frames)}); give the frame of the "
                              "reference view")
    if len(mine) < 2:
        raise WorldFrameError(f"--world-board {frame}: the board is detected in {len(mine)} camera(s) of that frame "
                              f"of {source_name}; the reference view needs two")
    (a, va), (b, vb) = list(mine.items())[:2]
    common, ia, ib = np.intersect1d(va.ids, vb.ids, return_indices=True)
    if len(common) < MIN_CORNERS:
        raise WorldFrameError(f"--world-board {frame}: {a} and {b} share {len(common)} board corners in that frame, "
                              f"the reference view needs {MIN_CORNERS}")
    oa, da = rig.backproject(a, va.pixels[ia])
    ob, db = rig.backproject(b, vb.pixels[ib])
    X, _, ok = triangulate_midpoint(oa, da, ob, db)
    P = board.corner_points()[common][ok]
    X = X[ok]
    if len(X) < MIN_CORNERS:
        raise WorldFrameError(f"--world-board {frame}: only {len(X)} corners triangulate; the view is degenerate")
    rig_from_board = fit_rigid(P, X)
    res = X - (P @ rig_from_board[:3, :3].T + rig_from_board[:3, 3])
    rms = float(np.sqrt(np.mean(np.sum(res ** 2, 1)) / 3.0))
    W = _world.world_from_board(rig_from_board, board.size_m, mount)
    # tilt of the fitted plane/axes: corner noise over the lever arm of the corner spread
    lever = float(np.sqrt(np.mean(np.sum((P - P.mean(0)) ** 2, 1))))
    up_sigma = math.degrees(rms / max(lever, 1e-6) / math.sqrt(len(P)))
    return _world.section(W, "reference-board", up_sigma_deg=up_sigma, origin_sigma_m=rms / math.sqrt(len(P)),
                          description=f"board {mount} at the world origin (its centre), frame {frame} of "
                                      f"{source_name}; +z = " + ("-board y (top row up)" if mount == "plumb"
                                                                 else "-board z (face up)"),
                          details={"frame": int(frame), "mount": mount, "corners": int(len(P)),
                                   "fit_rms_m": rms, "cameras": [a, b],
                                   "rig_from_board": rig_from_board.tolist()})


def world_from_session(rig, session, frame: int, board, mount: str, *, progress: bool = False,
                       detection: dict | None = None) -> dict:
    """`world_from_views` on the board views detected in a session (cached detections are reused).
    `detection`: keyword arguments of `views_from_session` (out = the detections file, detector, ...)."""

    _, views = views_from_session(session, board, progress=progress, **(detection or {}))
    return world_from_views(rig, views, frame, board, mount, source_name=str(session))


def _ranges(frames) -> str:
    if not frames:
        return "none"
    out, start, prev = [], frames[0], frames[0]
    for f in frames[1:] + [None]:
        if f is not None and f == prev + 1:
            prev = f
            continue
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
        if f is not None:
            start = prev = f
    return ", ".join(out)
