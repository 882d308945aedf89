"""Vector Snell's law, shared by the flat and dome ports.

`refract` works on (N,3) arrays. `refract_components` is the same law written on lists of components, so it
also runs on forward-mode dual numbers (`bubblebox_cal.geometry.dual.Dual`) for exact derivatives.
"""
from __future__ import annotations

import numpy as np


def refract(d: np.ndarray, normal: np.ndarray, n1, n2) -> tuple[np.ndarray, np.ndarray]:
    """Refract unit directions `d` (N,3) at a surface with unit `normal` ((3,) or (N,3)), from index n1 to n2.

    The normal may point either way; it is oriented along the direction of travel internally. Returns
    (unit refracted directions (N,3), valid (N,)); invalid (NaN, False) on total internal reflection or
    non-finite input.
    """
    d = np.asarray(d, float).reshape(-1, 3)
    normal = np.asarray(normal, float)
    if normal.shape == (3,) and np.ndim(n1) == 0 and np.ndim(n2) == 0:
        return _refract_plane(d, normal, float(n1) / float(n2))
    m = np.broadcast_to(normal, d.shape)
    cos_i = np.einsum("ij,ij->i", d, m)
    m = np.where(cos_i[:, None] < 0, -m, m)
    cos_i = np.abs(cos_i)
    mu = np.asarray(n1, float) / np.asarray(n2, float)
    k = 1.0 - mu * mu * (1.0 - cos_i * cos_i)
    valid = k >= 0
    mu_col = mu[:, None] if mu.ndim else mu
    with np.errstate(invalid="ignore"):
        t = mu_col * d + (np.sqrt(k) - mu * cos_i)[:, None] * m
    valid &= np.all(np.isfinite(t), axis=1)
    t[~valid] = np.nan
    return t, valid


def _refract_plane(d, n, mu):
    """`refract` at one plane (normal (3,), scalar index ratio): t = mu d + (sqrt(k) - mu |cos|) sign(cos) n,
    in whole-column operations (a flat port's hot path)."""
    with np.errstate(invalid="ignore"):
        cos_i = d @ n
        a = np.abs(cos_i)
        k = 1.0 - mu * mu * (1.0 - a * a)
        coef = np.sqrt(k) - mu * a
        coef = np.where(cos_i < 0, -coef, coef)
        t = mu * d
        t += coef[:, None] * n
        # all three components finite <=> their sum is (no overflow: |t| <= 1 + 2 mu); NaN k fails k >= 0
        valid = (k >= 0) & np.isfinite(t[:, 0] + t[:, 1] + t[:, 2])
    if not valid.all():
        t[~valid] = np.nan
    return t, valid


def refract_components(d: list, m: list, mu, sqrt=np.sqrt):
    """Snell's law on component lists: unit direction `d`, unit normal `m` along travel (d·m > 0), mu = n1/n2.

    Returns (t components, k) where k = 1 - mu²(1 - cos²) must be >= 0 (k < 0: total internal reflection; the
    caller masks those, t is then NaN). Works in any dimension and on dual numbers (pass their sqrt).
    """
    cos_i = sum(a * b for a, b in zip(d, m))
    k = 1.0 - mu * mu * (1.0 - cos_i * cos_i)
    with np.errstate(invalid="ignore"):
        s = sqrt(k) - mu * cos_i
    return [mu * a + s * b for a, b in zip(d, m)], k
