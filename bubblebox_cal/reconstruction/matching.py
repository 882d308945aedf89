"""Stereo matching by the refractive epipolar constraint: a pixel's ray in water, sampled across the corridor
and projected exactly into the other camera, gives a polyline; distances to it weigh a gated assignment."""
from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

INFEASIBLE = 1e6


def epipolar_polylines(rig, cam_a: str, px_a: np.ndarray, cam_b: str, depths_m: np.ndarray) -> np.ndarray:
    """(N,2) pixels of `cam_a` -> (N, D, 2) pixels in `cam_b` of the points at `depths_m` (m, from the ray
    origin on the housing) along their rays in water; NaN where `cam_b` does not see the point."""
    o, d = rig.backproject(cam_a, np.asarray(px_a, float).reshape(-1, 2))
    P = o[:, None, :] + depths_m[None, :, None] * d[:, None, :]
    return rig.project(cam_b, P.reshape(-1, 3)).reshape(len(o), len(depths_m), 2)


def polyline_distance(poly: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Distance (px) from points q (M,2) to polyline poly (D,2) (NaN vertices split it) -> (M,)."""
    a, b = poly[:-1], poly[1:]
    ok = np.all(np.isfinite(a), 1) & np.all(np.isfinite(b), 1)
    a, b = a[ok], b[ok]
    if len(a) == 0:
        return np.full(len(q), np.inf)
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(np.einsum("mij,ij->mi", q[:, None, :] - a[None], ab) / L2, 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(q[:, None, :] - closest, axis=2).min(1)


def polyline_distances(polys: np.ndarray, q: np.ndarray) -> np.ndarray:
    """`polyline_distance` of points q (M,2) to each of the polylines polys (N, D, 2) at once -> (N, M)."""
    polys = np.asarray(polys, float).reshape(len(polys), -1, 2)
    q = np.asarray(q, float).reshape(-1, 2)
    if polys.shape[1] < 2 or len(q) == 0:
        return np.full((len(polys), len(q)), np.inf)
    a, b = polys[:, :-1], polys[:, 1:]                                   # (N, S, 2)
    ok = np.all(np.isfinite(a), 2) & np.all(np.isfinite(b), 2)
    ab = b - a
    L2 = np.maximum(ab[..., 0] * ab[..., 0] + ab[..., 1] * ab[..., 1], 1e-12)
    with np.errstate(invalid="ignore"):
        wx = q[None, :, None, 0] - a[:, None, :, 0]                       # (N, M, S)
        wy = q[None, :, None, 1] - a[:, None, :, 1]
        t = np.clip((wx * ab[:, None, :, 0] + wy * ab[:, None, :, 1]) / L2[:, None, :], 0, 1)
        dx = wx - t * ab[:, None, :, 0]
        dy = wy - t * ab[:, None, :, 1]
        dist = np.sqrt(dx * dx + dy * dy)
    dist = np.where(ok[:, None, :], dist, np.inf)
    return dist.min(2)


def epipolar_costs(rig, cam_a, centres_a, cam_b, centres_b, depths_m) -> np.ndarray:
    """(Na, Nb) distances (px) of `cam_b` centres to the epipolar polylines of `cam_a` centres."""
    if len(centres_a) == 0 or len(centres_b) == 0:
        return np.zeros((len(centres_a), len(centres_b)))
    polys = epipolar_polylines(rig, cam_a, centres_a, cam_b, depths_m)
    return polyline_distances(polys, centres_b)


def assign(cost: np.ndarray, gate: np.ndarray) -> list[tuple[int, int]]:
    """Minimum-cost one-to-one pairs among the gated entries (`gate` True = allowed)."""
    if cost.size == 0 or not gate.any():
        return []
    c = np.where(gate, cost, INFEASIBLE)
    r, k = linear_sum_assignment(c)
    return [(int(i), int(j)) for i, j in zip(r, k) if gate[i, j]]
