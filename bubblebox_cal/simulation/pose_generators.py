"""Board poses for virtual sessions: a good session and the bad ones validation must catch.

All poses are `rig_from_board` (4x4, metres; board frame of targets.py, printed side towards -z). A session plan
is a list of `FramePlan`s: the pose, the cameras that captured the frame (a camera that missed the trigger has
no image) and the blur of that frame.

Kinds (`SESSION_KINDS`):
- `good`: covers the whole image of every camera, varied tilt (up to ~45°) and distance, and at least half of
  the frames show the board to two cameras at once (stereo); the rest face one camera.
- `poor-coverage`: every pose at one spot off to the side of the scene, nearly fronto-parallel: corners in
  the same part of every image.
- `blurred`: the good poses, most frames defocused (Gaussian sigma 2.5-5 px) and motion-blurred (8-20 px).
- `half-out`: the board 20-60 % outside the image in every camera that sees it.
- `missing-frames`: the good poses, the last camera missed 30 % of the triggers.
- `no-stereo`: the board never seen by two cameras at once.
- `fronto-parallel`: good coverage but the board always square to a camera (focal length poorly observable).
In air (`medium="air"`) the scene is the space in front of each camera (0.25-0.8 m) instead of the water
volume between the cameras, and frames alternate between the cameras.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from bubblebox_cal.calibration.targets import Board
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.rig import Rig
from bubblebox_core.errors import InputError

SESSION_KINDS = ("good", "poor-coverage", "blurred", "half-out", "missing-frames", "no-stereo", "fronto-parallel")
BAD_KINDS = SESSION_KINDS[1:]
COVERAGE_GRID = 6
MIN_CORNERS = 6


@dataclasses.dataclass
class FramePlan:
    """One trigger: `rig_from_board`, the cameras that captured it, and its blur (pixels)."""
    rig_from_board: np.ndarray
    cameras: list[str]
    blur_sigma_px: float = 0.0
    motion_blur_px: float = 0.0
    motion_blur_angle_rad: float = 0.0
    mode: str = "stereo"  # how the pose was aimed: stereo, single:<camera>, ...


@dataclasses.dataclass(frozen=True)
class SceneVolume:
    """Where board centres go (rig frame): a box `centre` +- `half_size` (m)."""
    centre: np.ndarray
    half_size: np.ndarray


def scene_volume(rig: Rig, corridor=None) -> SceneVolume:
    """The corridor (2 cm from its walls, +-8 cm in height) or, without one, the point nearest to all optical
    axes +- 10 cm."""
    if corridor is not None:
        h = corridor.width / 2 - 0.02
        return SceneVolume(np.zeros(3), np.array([h, h, min(0.08, corridor.height / 2)]))
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for name in rig.names:
        T = rig.rig_from_camera[name]
        c, z = T[:3, 3], T[:3, 2]
        M = np.eye(3) - np.outer(z, z)
        A += M
        b += M @ c
    centre = np.linalg.lstsq(A, b, rcond=None)[0] if len(rig.names) > 1 else (
        rig.rig_from_camera[rig.names[0]][:3, 3] + 0.3 * rig.rig_from_camera[rig.names[0]][:3, 2])
    return SceneVolume(centre, np.array([0.1, 0.1, 0.08]))


def board_pose(board: Board, centre, facing, up=(0.0, 0.0, 1.0), spin_rad: float = 0.0) -> np.ndarray:
    """`rig_from_board` with the board's centre at `centre`, its printed side facing direction `facing`, its
    rows running down along -`up` (as far as possible), spun by `spin_rad` about the facing direction."""
    f = np.asarray(facing, float)
    f = f / np.linalg.norm(f)
    zb = -f
    down = -np.asarray(up, float)
    yb = down - (down @ zb) * zb
    if np.linalg.norm(yb) < 1e-6:
        yb = np.array([1.0, 0.0, 0.0]) - zb[0] * zb
    yb /= np.linalg.norm(yb)
    xb = np.cross(yb, zb)
    c, s = math.cos(spin_rad), math.sin(spin_rad)
    xb, yb = c * xb + s * yb, -s * xb + c * yb
    R = np.stack([xb, yb, zb], axis=1)
    w, h = board.size_m
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(centre, float) - R @ np.array([w / 2, h / 2, 0.0])
    return T


def reference_board_pose(rig: Rig, board: Board, mount: str) -> np.ndarray:
    """`rig_from_board` of a reference view at the rig origin (the corridor centre; rig +z up): "plumb" =
    vertical, facing the mean horizontal viewing direction of the cameras, rows horizontal, top row up;
    "level" = face up, rows along the cameras' mean horizontal viewing direction."""
    look = sum(T[:3, 2] for T in rig.rig_from_camera.values())
    look = np.array([look[0], look[1], 0.0])
    look /= np.linalg.norm(look)
    if mount == "plumb":
        return board_pose(board, (0.0, 0.0, 0.0), -look, up=(0.0, 0.0, 1.0))
    if mount == "level":
        return board_pose(board, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), up=look)
    raise ValueError(f"reference board mount {mount!r}: use plumb or level")


def _tilt(f: np.ndarray, angle: float, azimuth: float) -> np.ndarray:
    """`f` tilted by `angle` towards the direction `azimuth` around it."""
    a = np.array([1.0, 0.0, 0.0]) if abs(f[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = a - (a @ f) * f
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(f, t1)
    d = math.cos(azimuth) * t1 + math.sin(azimuth) * t2
    return math.cos(angle) * f + math.sin(angle) * d


def _visibility(rig: Rig, board: Board, candidates: list[np.ndarray]):
    """Per camera: corner pixels (K, n, 2) and visible (K, n) of K candidate poses (forward projection)."""
    pts = board.corner_points()
    n = len(pts)
    out = {}
    for name in rig.names:
        cam = rig.cameras[name]
        T = rig.camera_from_rig(name)
        P = np.concatenate([poses.transform(T @ rb, pts) for rb in candidates])
        px, ok = cam.project_valid(P)
        ok = ok.reshape(len(candidates), n)
        # printed side towards the camera: projection centre on the -z side of the board
        centres = np.array([poses.invert(T @ rb)[2, 3] for rb in candidates])
        ok &= (centres < 0)[:, None]
        out[name] = (px.reshape(len(candidates), n, 2), ok)
    return out


def _cells(rig: Rig, name: str, px: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(K, G*G) bool: which coverage cells of camera `name` contain a visible corner of each candidate."""
    cam = rig.cameras[name]
    g = COVERAGE_GRID
    K, n = ok.shape
    cu = np.clip(np.nan_to_num((px[..., 0] + 0.5) / cam.width * g), 0, g - 1e-9)
    cv = np.clip(np.nan_to_num((px[..., 1] + 0.5) / cam.height * g), 0, g - 1e-9)
    idx = np.where(ok, cv.astype(int) * g + cu.astype(int), g * g)
    cells = np.zeros((K, g * g + 1), bool)
    np.put_along_axis(cells, idx, True, axis=1)
    return cells[:, :-1]


def _candidates_water(rig: Rig, board: Board, vol: SceneVolume, rng, count: int, kind: str):
    names = rig.names
    centres = {n: rig.rig_from_camera[n][:3, 3] for n in names}
    out, modes = [], []
    anchor = vol.centre + 0.8 * vol.half_size * rng.choice([-1.0, 1.0], 3)  # one spot off to the side
    for _ in range(count):
        if kind == "poor-coverage":
            P = anchor + rng.uniform(-0.01, 0.01, 3)
        else:
            P = vol.centre + rng.uniform(-1, 1, 3) * vol.half_size
        to = {n: (centres[n] - P) / np.linalg.norm(centres[n] - P) for n in names}
        single = kind == "no-stereo" or len(names) == 1 or rng.random() < 0.4
        if single:
            target = names[rng.integers(len(names))]
            f = to[target]
            mode = f"single:{target}"
        else:
            f = sum(to.values())
            f = f / np.linalg.norm(f)
            mode = "stereo"
        if kind == "poor-coverage":
            tilt = rng.uniform(0, math.radians(5))
        elif kind == "fronto-parallel":
            tilt = 0.0
        else:
            tilt = rng.uniform(0, math.radians(30 if mode == "stereo" else 45))
        f = _tilt(f, tilt, rng.uniform(0, 2 * math.pi))
        spin = 0.0 if kind == "fronto-parallel" else rng.uniform(-math.radians(40), math.radians(40))
        out.append(board_pose(board, P, f, spin_rad=spin))
        modes.append(mode)
    return out, modes


def _candidates_air(rig: Rig, board: Board, rng, count: int, kind: str):
    names = rig.names
    out, modes = [], []
    diag = float(np.hypot(*board.size_m))
    for i in range(count):
        name = names[i % len(names)]
        cam = rig.cameras[name]
        T = rig.rig_from_camera[name]
        if kind == "poor-coverage":
            px = np.array([[cam.width / 2, cam.height / 2]]) + rng.uniform(-0.03, 0.03, (1, 2)) * cam.width
        else:
            px = rng.uniform([0, 0], [cam.width, cam.height], (1, 2))
        o, d = cam.backproject(px)
        fx = cam.lens.intrinsics()[0]
        # the board spans 30-90 % of the image width
        depth = diag * fx / (cam.width * rng.uniform(0.45, 1.2))
        if not np.all(np.isfinite(d)):
            continue
        P_cam = o[0] + d[0] * depth
        f_cam = -d[0]
        tilt = 0.0 if kind == "fronto-parallel" else rng.uniform(0, math.radians(45 if kind != "poor-coverage" else 5))
        f_cam = _tilt(f_cam, tilt, rng.uniform(0, 2 * math.pi))
        if kind == "fronto-parallel":
            f_cam = np.array([0.0, 0.0, -1.0])
        up_cam = np.array([0.0, -1.0, 0.0])
        rb_cam = board_pose(board, P_cam, f_cam, up=up_cam,
                            spin_rad=0.0 if kind == "fronto-parallel" else rng.uniform(-0.7, 0.7))
        out.append(T @ rb_cam)
        modes.append(f"single:{name}")
    return out, modes


def plan_session(rig: Rig, board: Board, n_poses: int, *, kind: str = "good", medium: str = "water",
                 corridor=None, rng: np.random.Generator | None = None, candidates: int = 40) -> list[FramePlan]:
    """`n_poses` frames of the given `kind` (see the module docstring) for `rig` and `board`."""
    if kind not in SESSION_KINDS:
        raise InputError(f"session kind {kind!r}: use one of {', '.join(SESSION_KINDS)}")
    if n_poses < 1:
        raise InputError(f"number of poses must be >= 1, got {n_poses}")
    rng = rng or np.random.default_rng()
    names = rig.names
    K = max(candidates * n_poses, 200)
    if medium == "air":
        cand, modes = _candidates_air(rig, board, rng, K, kind)
    else:
        cand, modes = _candidates_water(rig, board, scene_volume(rig, corridor), rng, K, kind)
    vis = _visibility(rig, board, cand)
    n_vis = np.stack([vis[n][1].sum(axis=1) for n in names], axis=1)  # (K, cams)
    frac = np.stack([vis[n][1].mean(axis=1) for n in names], axis=1)
    seen = n_vis >= MIN_CORNERS
    usable = seen.any(axis=1)
    if kind == "half-out":
        # every camera that sees the board sees only 40-80 % of its corners (projections exist, off-image)
        usable &= np.all(~seen | ((frac > 0.2) & (frac < 0.8)), axis=1)
    if kind == "no-stereo":
        usable &= (n_vis >= 1).sum(axis=1) <= 1
    chosen = _select(rig, vis, np.flatnonzero(usable), seen, n_poses, kind, rng)
    if len(chosen) < n_poses:
        raise InputError(f"only {len(chosen)} of {n_poses} poses of kind {kind!r} found where the board is seen; "
                         "use a smaller board or another rig")
    plans = [FramePlan(cand[k], list(names), mode=modes[k]) for k in chosen]
    if kind == "blurred":
        for p in plans:
            if rng.random() < 0.75:
                p.blur_sigma_px = float(rng.uniform(2.5, 5.0))
                p.motion_blur_px = float(rng.uniform(8.0, 20.0))
                p.motion_blur_angle_rad = float(rng.uniform(0, math.pi))
    if kind == "missing-frames" and len(names) > 1:
        lost = rng.choice(np.arange(1, len(plans)), size=max(1, int(round(0.3 * len(plans)))), replace=False) \
            if len(plans) > 1 else []
        for k in lost:
            plans[k].cameras = names[:-1]
    return plans


def _select(rig: Rig, vis, usable: np.ndarray, seen: np.ndarray, n: int, kind: str, rng) -> list[int]:
    """Greedy: each pick adds the most new image coverage (diminishing returns per cell), keeping at least half
    of the frames stereo where the kind allows it. Kinds that are bad on purpose pick at random."""
    if kind in ("poor-coverage", "half-out", "no-stereo"):
        k = min(n, len(usable))
        return [int(i) for i in rng.choice(usable, size=k, replace=False)]
    names = rig.names
    cells = {name: _cells(rig, name, *vis[name]) for name in names}
    counts = {name: np.zeros(COVERAGE_GRID ** 2) for name in names}
    stereo = seen.sum(axis=1) >= 2
    chosen: list[int] = []
    avail = set(int(i) for i in usable)
    want_stereo = len(names) > 1 and stereo[usable].any()
    while len(chosen) < n and avail:
        idx = np.array(sorted(avail))
        gain = np.zeros(len(idx))
        for name in names:
            gain += (cells[name][idx] * (1.0 / (1.0 + counts[name]))).sum(axis=1)
        gain += 0.05 * rng.random(len(idx))  # break ties differently per seed
        if want_stereo and sum(stereo[c] for c in chosen) < 0.5 * (len(chosen) + 1):
            gain = np.where(stereo[idx], gain, -np.inf)
        if not np.isfinite(gain).any():
            gain = np.where(np.isfinite(gain), gain, 0.0)
        best = int(idx[int(np.argmax(gain))])
        chosen.append(best)
        avail.discard(best)
        for name in names:
            counts[name] += cells[name][best]
    return chosen


def coverage_fraction(rig: Rig, name: str, corners_px: np.ndarray, visible: np.ndarray) -> float:
    """Fraction of the COVERAGE_GRID x COVERAGE_GRID image cells of camera `name` with a visible corner."""
    px = np.asarray(corners_px, float).reshape(-1, 2)
    ok = np.asarray(visible, bool).reshape(-1)
    cells = _cells(rig, name, px[None], ok[None])
    return float(cells.any(axis=0).mean())
