"""An independent refractive camera for the stand-in scenes: a pinhole + OpenCV distortion (cv2.projectPoints)
behind a stack of parallel layers, forward projection by bisection on the ray invariant u = sin(theta_air)
(monotone: the radial offset sum_k h_k u / sqrt(n_k^2 - u^2) grows with u). Written from Snell's law alone,
sharing no code with bubblebox's housings; used to render the scenes and to run the independent solves."""
from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation


def unit_normal(a: float, b: float) -> np.ndarray:
    """The normal tilted by (a, b) rad towards +x, +y (rotation vector (−b, a, 0)... applied to +z)."""
    return Rotation.from_rotvec([-b, a, 0.0]).apply([0.0, 0.0, 1.0])


def project(K, dist, normal, distance, layers, n_out, P):
    """Pixels (N,2) of points P (N,3, camera frame) behind the stack: air (n=1) up to `distance` along
    `normal`, then `layers` [(thickness, index)], then the outer medium `n_out`."""
    P = np.asarray(P, float)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    z = P @ n
    radial = P - z[:, None] * n
    r = np.linalg.norm(radial, axis=1)
    e = radial / np.maximum(r, 1e-300)[:, None]
    hs = [np.full_like(z, distance)] + [np.full_like(z, t) for t, _ in layers] + \
         [z - distance - sum(t for t, _ in layers)]
    ns = [1.0] + [i for _, i in layers] + [n_out]
    lo, hi = np.zeros_like(z), np.full_like(z, min(ns) * (1 - 1e-15))
    for _ in range(60):
        u = 0.5 * (lo + hi)
        off = sum(h * u / np.sqrt(k * k - u * u) for h, k in zip(hs, ns))
        big = off > r
        hi, lo = np.where(big, u, hi), np.where(big, lo, u)
    u = 0.5 * (lo + hi)
    d = np.sqrt(1 - u * u)[:, None] * n + u[:, None] * e
    px, _ = cv2.projectPoints(d.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    return px.reshape(-1, 2)


def rt(p):
    return Rotation.from_rotvec(p[:3]).as_matrix(), np.asarray(p[3:6])


def solve(residual, x0):
    """Plain scipy least_squares (linear loss, 2-point finite differences)."""
    return least_squares(residual, x0, method="trf", x_scale="jac", ftol=1e-11, xtol=1e-11, gtol=1e-11)
