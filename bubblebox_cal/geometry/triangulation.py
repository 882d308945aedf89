"""Two-view triangulation in the rig frame (metres): the midpoint of the common perpendicular of two rays.

Shared by the validation gates, the calibration workflows and the reconstruction pipeline.
"""
from __future__ import annotations

import numpy as np

from bubblebox_core.errors import InputError


def triangulate_midpoint(o0, d0, o1, d1):
    """Midpoints of the common perpendiculars of rays (o0 + s d0), (o1 + t d1) (N,3 each, unit d).

    Returns (points (N,3), ray distance (N,), valid (N,)): invalid where the rays are parallel or the
    closest points lie behind either ray origin.
    """
    w = o0 - o1
    b = np.einsum("ij,ij->i", d0, d1)
    d = np.einsum("ij,ij->i", d0, w)
    e = np.einsum("ij,ij->i", d1, w)
    den = 1.0 - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * e - d) / den
        t = (e - b * d) / den
    p0 = o0 + s[:, None] * d0
    p1 = o1 + t[:, None] * d1
    valid = np.isfinite(s) & np.isfinite(t) & (den > 1e-12) & (s > 0) & (t > 0)
    X = 0.5 * (p0 + p1)
    dist = np.linalg.norm(p0 - p1, axis=1)
    X[~valid] = np.nan
    dist[~valid] = np.nan
    return X, dist, valid


def triangulate_pixels(rig, cam_a: str, px_a, cam_b: str, px_b):
    """Pixels of one point in two cameras (N,2 each) -> (points rig frame (N,3), ray distance (N,), valid)."""
    oa, da = rig.backproject(cam_a, np.asarray(px_a, float).reshape(-1, 2))
    ob, db = rig.backproject(cam_b, np.asarray(px_b, float).reshape(-1, 2))
    return triangulate_midpoint(oa, da, ob, db)


def corridor_centre(rig, cam_a: str, cam_b: str) -> np.ndarray:
    """The rig-frame point nearest to both principal rays (rays through the principal points)."""
    pp = {c: rig.cameras[c].lens.intrinsics()[2:4][None, :] for c in (cam_a, cam_b)}
    X, _, ok = triangulate_pixels(rig, cam_a, pp[cam_a], cam_b, pp[cam_b])
    if not ok[0]:
        raise InputError(f"the principal rays of {cam_a} and {cam_b} do not meet in front of both cameras; "
                         "give corridor_centre_rig_m in the profile")
    return X[0]
