"""The bundle's world frame: `world_from_rig` (4x4, metres) with +z up against gravity and the origin at the
corridor centre (or where the operator puts it), how it was obtained and how well it is known.

Ways to set it (`source`): "reference-board" (a board hung plumb or laid level in the corridor, seen in the
calibration session), "given" (an up vector or a 4x4 from the operator), "estimated-from-bubbles" (the mean
rise direction of bubble tracks), "nominal-rig-file" (a virtual-tank / design rig file, whose frame is the
world by definition: docs/rig-format.md). "unknown": bundles made before the world frame existed.
Dependencies: numpy only (imported by `load_bundle` on the box).
"""
from __future__ import annotations

import math

import numpy as np

from bubblebox_cal.bundle.errors import BundleError

SOURCES = ("reference-board", "given", "estimated-from-bubbles", "nominal-rig-file")
HOW_TO_SET = ("set it with `bubblebox-cal bundle import ... --up X,Y,Z` (the up direction in the rig frame), "
              "`--world-from-rig FILE` (a 4x4 world_from_rig), or from a reference board view "
              "(`bubblebox-cal stereo ... --world-board VIEW --world-board-mount plumb|level`, or the same on "
              "`bundle import` with `--session`)")
UNKNOWN = {"world_from_rig": None, "source": "unknown", "description": "no world frame recorded: " + HOW_TO_SET}
MOUNTS = ("plumb", "level")


class WorldFrameError(BundleError):
    """A world frame that is not a rigid transform, an up vector that is not a direction, a bad board view."""


def check_world_from_rig(T, where: str = "world_from_rig") -> np.ndarray:
    """`T` as a 4x4 float64 rigid transform, or WorldFrameError naming `where`."""
    try:
        T = np.asarray(T, dtype=float)
    except (TypeError, ValueError):
        raise WorldFrameError(f"{where}: not a 4x4 matrix of numbers; give a rigid transform (rotation + "
                              "translation, last row 0 0 0 1)") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise WorldFrameError(f"{where}: expected a finite 4x4 matrix, got shape {T.shape}; give a rigid transform "
                              "(rotation + translation, last row 0 0 0 1)")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) \
            or np.linalg.det(R) < 0:
        raise WorldFrameError(f"{where}: not a rigid transform (the upper-left 3x3 must be a rotation: "
                              "orthonormal, det +1; the last row 0 0 0 1); fix the matrix or give --up X,Y,Z")
    return T


def parse_up(text_or_vec, where: str = "--up") -> np.ndarray:
    """A unit up vector (rig frame) from "X,Y,Z" or a 3-sequence; WorldFrameError for zero length or NaN."""
    try:
        v = np.array([float(x) for x in text_or_vec.split(",")] if isinstance(text_or_vec, str)
                     else text_or_vec, float).ravel()
    except (TypeError, ValueError):
        v = np.zeros(0)
    if v.shape != (3,):
        raise WorldFrameError(f"{where} {text_or_vec!r}: give the up direction in the rig frame as X,Y,Z "
                              "(three numbers, e.g. 0,-1,0 for a camera-0 frame with the image y axis down)")
    n = float(np.linalg.norm(v))
    if not np.all(np.isfinite(v)) or n < 1e-9:
        raise WorldFrameError(f"{where} {text_or_vec!r}: the up vector must be finite and of non-zero length "
                              "(X,Y,Z in the rig frame)")
    return v / n


def world_from_up(up_rig, origin_rig) -> np.ndarray:
    """world_from_rig with world +z = `up_rig` (unit, rig frame) and the world origin at `origin_rig` (m); the
    world x axis is the rig x axis made horizontal (rig y where rig x is nearly vertical)."""
    z = np.asarray(up_rig, float) / np.linalg.norm(up_rig)
    ref = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])       # rows: world axes in the rig frame = world_from_rig rotation
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(origin_rig, float)
    return T


def optical_axes_meeting_point(rig) -> np.ndarray:
    """The point (rig frame, m) nearest, in least squares, to the cameras' in-water principal rays."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for name, cam in rig.cameras.items():
        pp = np.array([[0.5 * (cam.width - 1), 0.5 * (cam.height - 1)]])
        o, d = rig.backproject(name, pp)
        P = np.eye(3) - np.outer(d[0], d[0])
        A += P
        b += P @ o[0]
    if len(rig.cameras) < 2 or np.linalg.cond(A) > 1e8:
        raise WorldFrameError("the cameras' optical axes do not meet (one camera, or parallel axes): give the "
                              "origin with --world-from-rig FILE instead of --up")
    return np.linalg.solve(A, b)


def world_from_board(rig_from_board, board_size_m, mount: str) -> np.ndarray:
    """world_from_rig from a reference board pose (rig_from_board, 4x4): "plumb" = hung vertically, its rows
    horizontal, its top row up (up = -board y); "level" = lying face up (up = -board z, OpenCV board frame:
    z into the board). Origin at the board centre (`board_size_m` = (width, height) of its corner grid)."""
    if mount not in MOUNTS:
        raise WorldFrameError(f"--world-board-mount {mount!r}: use plumb or level")
    T = np.asarray(rig_from_board, float)
    R = T[:3, :3]
    up = -R[:, 1] if mount == "plumb" else -R[:, 2]
    centre = T[:3, :3] @ np.array([0.5 * board_size_m[0], 0.5 * board_size_m[1], 0.0]) + T[:3, 3]
    x = R[:, 0] - (R[:, 0] @ up) * up      # the board's rows give the world x axis
    x /= np.linalg.norm(x)
    Rw = np.stack([x, np.cross(up, x), up])
    W = np.eye(4)
    W[:3, :3] = Rw
    W[:3, 3] = -Rw @ centre
    return W


def section(world_from_rig, source: str, *, up_sigma_deg: float | None = None,
            origin_sigma_m: float | None = None, description: str | None = None, details: dict | None = None,
            where: str = "world_from_rig") -> dict:
    """The bundle's `world` section (checked)."""
    if source not in SOURCES:
        raise WorldFrameError(f"world frame source {source!r}: use one of {', '.join(SOURCES)}")
    T = check_world_from_rig(world_from_rig, where)
    d = {"world_from_rig": T.tolist(), "source": source,
         "up_sigma_deg": None if up_sigma_deg is None else float(up_sigma_deg),
         "origin_sigma_m": None if origin_sigma_m is None else float(origin_sigma_m)}
    if description:
        d["description"] = description
    if details:
        d["details"] = details
    return d


def up_in_rig(world: dict) -> np.ndarray | None:
    """World +z in the rig frame (unit 3-vector), or None when the world frame is unknown."""
    T = world.get("world_from_rig") if world else None
    return None if T is None else np.asarray(T, float)[2, :3].copy()


def angle_deg(a, b) -> float:
    """Angle (deg) between two 3-vectors."""
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
