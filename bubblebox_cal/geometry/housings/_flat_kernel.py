"""Compiled (numba) forward projection through a flat port: `FlatPort.solve_in` point by point.

The same arithmetic as the numpy path `FlatPort._solve` / `_solve_w` (same upper bounds, start, Newton step on
G(w) = w·Σ h_k / sqrt(n_k² - w² r²) - 1, same stopping test), but each point stops on its own instead of
iterating with its block: the numpy path runs ~25 whole-array operations per Newton step over 3-4 steps, which
left the projection at ~17x a bare numpy pinhole (issue 19: ≤ 8x). Results agree with the numpy path to a few
ulp (tests/cal/geometry/test_flat_port.py). `cache=True`: compiled once per machine into __pycache__.
Imported lazily by `FlatPort.solve_in` (importing numba costs ~0.3 s).
"""
from __future__ import annotations

import math

import numba
import numpy as np

_BLOCK = 256   # points per block: the block's work arrays stay in L1, its loops vectorize (SIMD sqrt / div)


@numba.njit(cache=True, error_model="numpy")
def solve_in(P, normal, total_depth, hs, ns, n_out, n_min, n_low, n0, max_iter, tol, dirs, valid):
    """P (N,3) camera-frame points in the outer medium -> dirs (N,3) unit directions from the projection centre
    (NaN where invalid), valid (N,), written in place. hs, ns: heights and indices of the media of fixed
    positive height (inner medium, then the layers: `FlatPort._media`). Newton runs on blocks of points, every
    step over the whole block (branch-free, so it vectorizes), until every point of the block has passed the
    stopping test (a converged point's further steps change it by an ulp at most)."""
    nx, ny, nz = normal[0], normal[1], normal[2]
    m = hs.shape[0]
    n2_out = n_out * n_out
    n2_min = n_min * n_min
    c_num = 1.5 * n2_min
    inv_sum = 0.0
    h_eq = 0.0
    for k in range(m):
        inv_sum += hs[k] / ns[k]
        h_eq += hs[k] * n_out / ns[k]
    n2s = ns * ns
    hn2 = hs * n2s
    low = ns == n_low
    out_low = n_out == n_low
    zero_low = n_min < n_low   # a zero-thickness layer of lower index still refracts (TIR)
    inf = math.inf
    B = _BLOCK
    rho = np.empty(B)
    hout = np.empty(B)
    w = np.empty(B)
    wu = np.empty(B)
    step = np.empty(B)
    u2s = np.empty(B)
    sa = np.empty(B)
    dsa = np.empty(B)
    conv = np.empty(B, np.bool_)
    N = P.shape[0]
    for b0 in range(0, N, B):
        nb = min(B, N - b0)
        for j in range(nb):
            px, py, pz = P[b0 + j, 0], P[b0 + j, 1], P[b0 + j, 2]
            z = px * nx + py * ny + pz * nz
            qx, qy, qz = px - z * nx, py - z * ny, pz - z * nz
            r = qx * qx + qy * qy + qz * qz
            h = z - total_depth
            if not (h >= 0 and np.isfinite(h) and np.isfinite(r)):
                h = math.nan   # not beyond the last surface, or a non-finite point: NaN all the way (invalid)
            rho[j] = r
            hout[j] = h
            # upper bound of the root and start: as FlatPort._solve_w
            ub = 1.0 / (inv_sum + h / n_out)
            for k in range(m):
                if low[k]:
                    x = ns[k] / np.sqrt(r + hs[k] * hs[k])
                    ub = x if x < ub else ub
            if out_low:
                x = n_out / np.sqrt(r + h * h) if h > 0 else inf
                ub = x if x < ub else ub
            if zero_low:
                x = n_min / np.sqrt(r)
                ub = x if x < ub else ub
            he = h + h_eq
            x = n_out / np.sqrt(r + he * he)
            wu[j] = ub
            w[j] = x if x < ub else ub
        for it in range(max_iter):
            # one Newton step over the block, medium by medium: simple loops that vectorize
            for j in range(nb):
                wj = w[j]
                u2 = wj * wj * rho[j]
                ia = 1.0 / np.sqrt(n2_out - u2)
                ha = hout[j]
                sa[j] = ha * ia
                dsa[j] = ha * n2_out * ia * ia * ia
                u2s[j] = u2
            for k in range(m):
                n2k, hk, hn2k = n2s[k], hs[k], hn2[k]
                for j in range(nb):
                    ia = 1.0 / np.sqrt(n2k - u2s[j])
                    sa[j] += hk * ia
                    dsa[j] += hn2k * (ia * ia * ia)
            for j in range(nb):
                wj = w[j]
                st = (wj * sa[j] - 1.0) / dsa[j]
                step[j] = st
                w[j] = wj - st
            if it == 0:
                for j in range(nb):
                    w[j] = min(w[j], wu[j]) if w[j] == w[j] else w[j]
            if it < 2:
                continue   # from the paraxial-equivalent start nothing has converged before the third step
            # quadratic convergence from above: the error left is about C·(step/w)² (FlatPort._solve_w)
            n_done = 0
            for j in range(nb):
                r = step[j] / w[j]
                a = n2_min - u2s[j]
                d = not (r * r * (a + c_num) > tol * a)   # NaN counts as done (caught below)
                conv[j] = d
                n_done += d
            if n_done == nb:
                break
        for j in range(nb):
            i = b0 + j
            wj = w[j]
            c = np.sqrt(n0 * n0 - wj * wj * rho[j])
            ok = conv[j] and np.isfinite(wj) and c > 0
            valid[i] = ok
            if ok:
                px, py, pz = P[i, 0], P[i, 1], P[i, 2]
                z = px * nx + py * ny + pz * nz
                dx = c * nx + wj * (px - z * nx)
                dy = c * ny + wj * (py - z * ny)
                dz = c * nz + wj * (pz - z * nz)
                if n0 != 1.0:
                    dx /= n0
                    dy /= n0
                    dz /= n0
                dirs[i, 0], dirs[i, 1], dirs[i, 2] = dx, dy, dz
            else:
                dirs[i, 0] = dirs[i, 1] = dirs[i, 2] = math.nan
