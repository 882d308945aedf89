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
    m = np.broadcast_to(np.asarray(normal, float), d.shape)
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
