"""Rigid poses as 4x4 float64 matrices named `a_from_b` (maps points in frame b to frame a), metres.

Rotation vectors (Rodrigues, radians) are the parametrization inside optimizers.
"""
from __future__ import annotations

import numpy as np

from bubblebox_core.errors import InputError


def matrix_from_rt(rvec, tvec) -> np.ndarray:
    """4x4 `a_from_b` from a rotation vector (rad) and translation (m)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(rvec, float).reshape(3)).as_matrix()
    T[:3, 3] = np.asarray(tvec, float).reshape(3)
    return T


def rt_from_matrix(T) -> tuple[np.ndarray, np.ndarray]:
    """(rvec, tvec) of a 4x4 pose."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(T, float)
    return Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3].copy()


def invert(T) -> np.ndarray:
    """`b_from_a` from `a_from_b`."""
    T = np.asarray(T, float)
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform(T, points) -> np.ndarray:
    """Apply `a_from_b` to (N,3) points in frame b; returns (N,3) in frame a."""
    T = np.asarray(T, float)
    p = np.asarray(points, float)
    return p @ T[:3, :3].T + T[:3, 3]


def rotate(T, vectors) -> np.ndarray:
    """Apply only the rotation of `a_from_b` to (N,3) direction vectors."""
    return np.asarray(vectors, float) @ np.asarray(T, float)[:3, :3].T


def check_pose(T, name: str = "pose") -> np.ndarray:
    """Return T as a 4x4 float64 rigid transform or raise ValueError naming `name`."""
    try:
        T = np.asarray(T, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{name}: expected a 4x4 matrix of numbers") from None
    if T.shape != (4, 4):
        raise InputError(f"{name}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name}: has non-finite values (NaN or infinity); every entry must be a number")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError(f"{name}: last row must be [0, 0, 0, 1]")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise InputError(f"{name}: upper-left 3x3 is not a rotation (orthonormal, det +1)")
    return T
