"""Synthetic board views for the targets/detection/intrinsics tests (no renderer needed).

A pinhole camera looks at a board; the image is the board's pattern warped by the exact homography, so the
true corner pixels are known independently of any detector (cv2.warpPerspective, pixel-centre convention).
"""
from __future__ import annotations

import numpy as np

from bubblebox_cal.geometry.poses import matrix_from_rt


def homography_board_image_to_camera(board, K, camera_from_board, k, margin_px):
    """3x3 H mapping board-image pixels (Board.image(k, margin)) to camera pixels."""
    s = board.square_size
    # board-image pixel (u, v) -> board metres: X = (u + 0.5 - margin_px) * s / k
    A = np.array([[s / k, 0, (0.5 - margin_px) * s / k], [0, s / k, (0.5 - margin_px) * s / k], [0, 0, 1]])
    R, t = camera_from_board[:3, :3], camera_from_board[:3, 3]
    P = K @ np.column_stack([R[:, 0], R[:, 1], t])
    return P @ A


def render_view(board, K, camera_from_board, size, k=40, margin_squares=1.0, noise=0.0, blur=0.0, rng=None):
    """uint8 image of the board seen by pinhole K, and the true corner pixels (n_corners, 2)."""
    import cv2

    img = board.image(px_per_square=k, margin_squares=margin_squares)
    m = int(round(margin_squares * k))
    H = homography_board_image_to_camera(board, K, camera_from_board, k, m)
    w, h = size
    # supersample x2 to keep edges anti-aliased: render at 2x then area-downsample
    S = np.diag([2.0, 2.0, 1.0])
    T = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])  # pixel centres: 2x grid centre offset
    H2 = np.linalg.inv(T) @ S @ T @ H if False else S @ np.array([[1, 0, 0.25], [0, 1, 0.25], [0, 0, 1]]) @ H
    big = cv2.warpPerspective(img, H2, (2 * w, 2 * h), flags=cv2.INTER_LINEAR, borderValue=200)
    out = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
    if blur > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur)
    if noise > 0:
        rng = rng or np.random.default_rng(0)
        out = out + rng.normal(0, noise, out.shape)
    out = np.clip(np.round(out), 0, 255).astype(np.uint8)
    P = board.corner_points()
    pc = (camera_from_board[:3, :3] @ P.T).T + camera_from_board[:3, 3]
    uv = (K @ pc.T).T
    return out, uv[:, :2] / uv[:, 2:]


def random_poses(board, n, rng, distance=(0.5, 0.9), tilt_deg=(10, 45), spread=0.12):
    """camera_from_board poses with the board centre near the optical axis, tilted, at the given range."""
    w, h = board.size_m
    poses = []
    for _ in range(n):
        tilt = np.deg2rad(rng.uniform(*tilt_deg))
        axis_angle = rng.uniform(0, 2 * np.pi)
        rvec = tilt * np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
        rvec += np.array([0, 0, rng.uniform(-0.5, 0.5)])
        T = matrix_from_rt(rvec, [0, 0, 0])
        centre = np.array([w / 2, h / 2, 0])
        d = rng.uniform(*distance)
        off = rng.uniform(-spread, spread, 2) * d
        T[:3, 3] = np.array([off[0], off[1], d]) - T[:3, :3] @ centre
        poses.append(T)
    return poses
