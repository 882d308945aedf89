"""Synthetic calibration scenes with exact ground truth: true cameras and rig, board poses, projected corners.

Corners are projected through the true models (forward projection is verified independently against Snell's
law and Fermat's principle in the housing tests) and 0.3 px Gaussian noise is added.
"""
import numpy as np

from bubblebox_cal.calibration.adjustment import View
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.housings.dome import DomePort
from bubblebox_cal.geometry.housings.flat import FlatPort
from bubblebox_cal.geometry.lenses.models import LensModel

LENS = LensModel("OPENCV", [720, 720, 512, 512, -0.05, 0.01, 0.0, 0.0], 1024, 1024)
BOARD = parse_target("charuco:14x10:0.014:0.010:DICT_5X5_250")  # 19.6 x 14 cm: the largest that fits the corridor
# The same 19.6 x 13.7 cm outline with 9.8 mm squares: 247 inner corners instead of 117. The stereo accuracy
# fixtures use it (docs/calibration.md, "Recommended stereo protocol": the rig rotation is limited by the corners
# per view, not by the pose design).
STEREO_BOARD = parse_target("charuco:20x14:0.0098:0.0072:DICT_4X4_250")
CENTRE = np.array([0.0, 0.0, 0.2])  # corridor centre in the rig (= cam0) frame, m
# The corridor water around CENTRE (rig_90): cam0 looks along +z and cam1 along -x through the corridor walls,
# whose inner faces are 0.106 m from each camera (default_cameras: 10 cm stand-off + 6 mm wall); vertical is y.
CORRIDOR_HALF_WIDTH = 0.094


def flat(normal, distance):
    n = np.asarray(normal, float)
    return FlatPort(n / np.linalg.norm(n), distance, [(0.012, 1.49), (0.05, 1.333), (0.008, 1.49)], 1.333)


def dome(centre):
    return DomePort(centre, 0.05, 0.008, 1.49, 1.333)


def rig_90(angle_deg=90.0):
    """cam0 at the origin looking +z at the corridor centre; cam1 at the same distance, `angle_deg` around y."""
    a = np.radians(angle_deg)
    R1 = poses.matrix_from_rt([0, -a, 0], [0, 0, 0])[:3, :3]
    T1 = np.eye(4)
    T1[:3, :3] = R1
    T1[:3, 3] = CENTRE - R1 @ CENTRE
    return {"cam0": np.eye(4), "cam1": T1}


def corridor_board_poses(n, rng, board=None, yaw_deg=45.0, pitch_deg=45.0, spin_deg=20.0, height=0.08,
                         margin=0.005):
    """`n` rig_from_board poses of a hand-held board in the corridor of `rig_90`: portrait (its short side
    horizontal), facing the bisector of the cameras turned by up to +-`yaw_deg` about the vertical and tilted by
    up to +-`pitch_deg` about the horizontal, spun by +-`spin_deg`, centred anywhere in the corridor up to
    +-`height` (m) vertically, the whole board at least `margin` (m) from the walls (it cannot pass through
    them: corners in or at a wall are also numerically treacherous, their projection through the port being
    valid on one side of the wall only)."""
    board = board or BOARD
    w, h = board.size_m
    outline = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0.0]])
    c = board.corner_points().mean(axis=0)
    lim = CORRIDOR_HALF_WIDTH - margin
    out = []
    for _ in range(1000 * n):
        if len(out) == n:
            return out
        yaw, pitch, spin = np.radians(rng.uniform(-1, 1, 3) * [yaw_deg, pitch_deg, spin_deg])
        R = (poses.matrix_from_rt([0, yaw + np.radians(135), 0], [0, 0, 0])[:3, :3]
             @ poses.matrix_from_rt([pitch, 0, 0], [0, 0, 0])[:3, :3]
             @ poses.matrix_from_rt([0, 0, np.radians(90) + spin], [0, 0, 0])[:3, :3])
        P = CENTRE + rng.uniform(-1, 1, 3) * [CORRIDOR_HALF_WIDTH, height, CORRIDOR_HALF_WIDTH]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, P - R @ c
        d = poses.transform(T, outline) - CENTRE
        if np.all(np.abs(d[:, [0, 2]]) < lim):
            out.append(T)
    raise ValueError("the board does not fit the corridor in these poses")


def board_poses(n, rng, bisector_deg=45.0, tilt_sigma=0.25, spread=0.04, fronto=False):
    """rig_from_board poses around the corridor centre, facing the bisector of the cameras (not checked against
    the corridor walls: for single-camera scenes and degenerate inputs)."""
    out = []
    for _ in range(n):
        if fronto:
            rv = np.r_[0, np.radians(180 + 0.0), 0] + rng.normal(0, 0.01, 3)
        else:
            rv = np.r_[0, np.radians(180 - bisector_deg), 0] + rng.normal(0, tilt_sigma, 3)
        T = poses.matrix_from_rt(rv, np.zeros(3))
        # centre the board on the corridor centre (+ spread)
        c = BOARD.corner_points().mean(axis=0)
        T[:3, 3] = CENTRE + rng.uniform(-spread, spread, 3) - T[:3, :3] @ c
        out.append(T)
    return out


def observe(cameras, rig, board_T, rng, noise_px=0.3, min_corners=10, frames=None, board=None):
    """Views of every camera for every board pose (frame index = pose index); exact pixels kept too."""
    views, exact = [], {}
    X = (board or BOARD).corner_points()
    for f, T in enumerate(board_T):
        if frames is not None and f not in frames:
            continue
        for k, cam in cameras.items():
            Pc = poses.transform(poses.invert(rig[k]), poses.transform(T, X))
            px, ok = cam.project_valid(Pc)
            if ok.sum() < min_corners:
                continue
            noisy = px[ok] + rng.normal(0, noise_px, (int(ok.sum()), 2))
            views.append(View(k, f, X[ok], noisy, np.flatnonzero(ok)))
            exact[(k, f)] = (np.flatnonzero(ok), px[ok])
    return views, exact
