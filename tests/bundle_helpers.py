"""Shared fixtures for the bundle tests: a known two-camera rig ~90 degrees apart (pinhole, in air)."""
import numpy as np

from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.geometry.rig import Rig


def rot_y(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def pose(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def stereo_rig(lens_name="PINHOLE"):
    """cam0 at the rig origin looking +z; cam1 at (0.3, 0, 0.3) looking -x (90 degrees), both at the
    corridor centre (0, 0, 0.3)."""
    if lens_name == "PINHOLE":
        lens = LensModel("PINHOLE", [1200.0, 1200.0, 640.0, 512.0], 1280, 1024)
    else:
        lens = LensModel("OPENCV", [1200.0, 1190.0, 641.0, 511.0, -0.05, 0.01, 1e-4, -2e-4], 1280, 1024)
    T1 = pose(rot_y(-90), [0.3, 0.0, 0.3])
    return Rig({"cam0": Camera(lens), "cam1": Camera(lens)}, {"cam0": np.eye(4), "cam1": T1})


def rot(axis, deg):
    """Rotation matrix about a unit axis (Rodrigues), degrees."""
    k = np.asarray(axis, float)
    k = k / np.linalg.norm(k)
    a = np.radians(deg)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def board_poses(board, n=20, seed=1, centre=(0.0, 0.0, 0.3)):
    """rig_from_board poses facing both cameras of `stereo_rig` (board z = (-1, 0, 1)/sqrt 2), jittered."""
    rng = np.random.default_rng(seed)
    z = np.array([-1.0, 0, 1]) / np.sqrt(2)
    x = np.array([1.0, 0, 1]) / np.sqrt(2)
    R0 = np.stack([x, np.cross(z, x), z], axis=1)
    mid = np.array([(board.inner_x + 1) / 2, (board.inner_y + 1) / 2, 0]) * board.square_size
    out = []
    for _ in range(n):
        R = rot(rng.normal(size=3), rng.uniform(-15, 15)) @ R0
        c = np.asarray(centre) + rng.uniform(-0.04, 0.04, 3)
        out.append(pose(R, c - R @ mid))
    return out


def synthetic_observations(rig, board, poses, sigma_px=0.2, seed=2):
    """{camera: {frame: (ids, pixels)}} of the board corners projected through `rig` plus Gaussian noise."""
    rng = np.random.default_rng(seed)
    P = board.corner_points()
    obs = {name: {} for name in rig.names}
    for f, T in enumerate(poses):
        X = P @ T[:3, :3].T + T[:3, 3]
        for name in rig.names:
            px, ok = rig.project_valid(name, X)
            ids = np.flatnonzero(ok)
            if ids.size:
                obs[name][f] = (ids, px[ok] + rng.normal(scale=sigma_px, size=(ids.size, 2)))
    return obs
