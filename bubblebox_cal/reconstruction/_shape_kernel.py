"""Compiled (numba) Levenberg–Marquardt of the vertical-spheroid tangency fit, bubble by bubble.

The same algorithm as the numpy batch `shape._solve_spheroids_numpy` (residuals and analytic Jacobian of
`shape._spheroid_rj`, Marquardt's diagonal scaling, lambda / 3 on an accepted step, x 4 on a rejected one, the
same stopping test), but each bubble iterates on its own in compiled code instead of the whole frame's
bubbles stepping through ~40 small array operations per iteration (issue 19: the largest cost left in a
reconstructed frame after batching). Same minimum to rounding (tests/cal/reconstruction/test_bubble_shape.py).
"""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy")
def _rj(o, d, m, x, c0, r0, r, J):
    """Residuals r (N,) and Jacobian J (N,5) of one bubble at x (5,), written in place; returns sum r²."""
    cx, cy, cz = c0[0] + r0 * x[0], c0[1] + r0 * x[1], c0[2] + r0 * x[2]
    gh = math.exp(-2.0 * x[3])
    gv = math.exp(-2.0 * x[4])
    cost = 0.0
    for i in range(o.shape[0]):
        if m[i] == 0.0:   # padding (an invalid ray): no residual, no Jacobian
            r[i] = 0.0
            for p in range(5):
                J[i, p] = 0.0
            continue
        v0, v1, v2 = (o[i, 0] - cx) / r0, (o[i, 1] - cy) / r0, (o[i, 2] - cz) / r0
        d0, d1, d2 = d[i, 0], d[i, 1], d[i, 2]
        e0, e1, e2 = d0 * gh, d1 * gh, d2 * gv
        k = (e0 * v0 + e1 * v1 + e2 * v2) / (e0 * d0 + e1 * d1 + e2 * d2)
        w0, w1, w2 = v0 - k * d0, v1 - k * d1, v2 - k * d2
        D0, D1, D2 = w0 * gh, w1 * gh, w2 * gv
        delta = max(math.sqrt(D0 * w0 + D1 * w1 + D2 * w2), 1e-12)
        g = m[i] / delta
        J[i, 0] = -D0 * g
        J[i, 1] = -D1 * g
        J[i, 2] = -D2 * g
        J[i, 3] = -(D0 * w0 + D1 * w1) * g
        J[i, 4] = -D2 * w2 * g
        ri = (delta - 1.0) * m[i]
        r[i] = ri
        cost += ri * ri
    return cost


@numba.njit(cache=True, error_model="numpy")
def _solve(A, b):
    """A x = b (small, dense) by Gaussian elimination with partial pivoting -> (x, False if a pivot is 0)."""
    n = b.shape[0]
    M = A.copy()
    y = b.copy()
    for col in range(n):
        piv = col
        best = abs(M[col, col])
        for r in range(col + 1, n):
            if abs(M[r, col]) > best:
                best = abs(M[r, col])
                piv = r
        if best == 0.0:
            return y, False
        if piv != col:
            for c in range(n):
                M[col, c], M[piv, c] = M[piv, c], M[col, c]
            y[col], y[piv] = y[piv], y[col]
        for r in range(col + 1, n):
            f = M[r, col] / M[col, col]
            for c in range(col, n):
                M[r, c] -= f * M[col, c]
            y[r] -= f * y[col]
    for r in range(n - 1, -1, -1):
        s = y[r]
        for c in range(r + 1, n):
            s -= M[r, c] * y[c]
        y[r] = s / M[r, r]
    return y, True


@numba.njit(cache=True, error_model="numpy")
def solve_spheroids(o, d, m, c0, r0, tol, max_iter, lam0, x_out, conv_out):
    """o, d (B,N,3) rays, m (B,N) weights (0: padding), c0 (B,3), r0 (B,) -> x_out (B,5), conv_out (B,)."""
    B, N = m.shape
    r = np.empty(N)
    J = np.empty((N, 5))
    rn = np.empty(N)
    Jn = np.empty((N, 5))
    A = np.empty((5, 5))
    g = np.empty(5)
    for b in range(B):
        x = np.zeros(5)
        lam = lam0
        done = False
        cost = _rj(o[b], d[b], m[b], x, c0[b], r0[b], r, J)
        for _ in range(max_iter):
            for p in range(5):
                s = 0.0
                for i in range(N):
                    s += J[i, p] * r[i]
                g[p] = s
                for q in range(p, 5):
                    s = 0.0
                    for i in range(N):
                        s += J[i, p] * J[i, q]
                    A[p, q] = s
                    A[q, p] = s
            Ad = A.copy()
            for p in range(5):
                Ad[p, p] += lam * max(A[p, p], 1e-30)
            step, ok = _solve(Ad, g)
            if not ok:   # exactly singular (numpy path: LinAlgError -> lstsq); NaN input stays NaN (rejected)
                step = -np.linalg.lstsq(Ad, g)[0] if np.all(np.isfinite(Ad)) and np.all(np.isfinite(g)) else step
            else:
                step = -step
            xn = x + step
            cn = _rj(o[b], d[b], m[b], xn, c0[b], r0[b], rn, Jn)
            if np.isfinite(cn) and cn <= cost:
                x = xn
                r, rn = rn, r
                J, Jn = Jn, J
                cost = cn
                lam = max(lam / 3.0, 1e-12)
            else:
                lam *= 4.0
            if np.sqrt(np.sum(step * step)) <= tol * (tol + np.sqrt(np.sum(xn * xn))) or lam > 1e16:
                done = True
                break
        x_out[b] = x
        conv_out[b] = done and np.all(np.isfinite(x))
