"""Flat-port forward projection of 1e6 points (air | glass | water, tilted normal), timed in one run against
(a) our pinhole projection (LensModel PINHOLE) of the same points and (b) a 2-D Gauss-Newton on the in-air
image point with numeric central differences (the approach calibmar / colmap_underwater ship), written here
and vectorized the same way as ours (numpy, same blocks), so the ratio measures the algorithm.

    .venv/bin/python benchmarks/bench_flat_port.py [--n 1000000] [--repeat 5] [--json]

Targets: flat port <= 5x the pinhole cost, >= 20x faster than the numeric-Newton reference.
"""
from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.flat import FlatPort, tangent_basis
from bubblebox_cal.geometry.lenses.models import LensModel

BLOCK = 1 << 15  # the block size FlatPort.solve_in uses; the reference gets the same blocking


def numeric_gauss_newton_project(cam: Camera, P: np.ndarray, h: float = 1e-7, tol: float = 1e-12,
                                 max_iter: int = 20):
    """Reference: unknown in-air normalized image point m = (x, y); residual = where the traced outgoing ray
    crosses the plane through P parallel to the port, minus P (2 tangent components); 2x2 Jacobian by central
    differences (4 extra ray traces per iteration); Gauss-Newton until |dm| < tol."""
    port = cam.housing
    n = port.normal
    t1, t2 = tangent_basis(n)
    out = np.empty((P.shape[0], 2))
    for i in range(0, P.shape[0], BLOCK):
        Q = P[i:i + BLOCK]
        zq = Q @ n

        def residual(m):
            d = np.concatenate([m, np.ones((m.shape[0], 1))], axis=1)
            o, v, _ = port.trace_out(d)
            s = (zq - o @ n) / (v @ n)
            X = o + v * s[:, None] - Q
            return np.stack([X @ t1, X @ t2], axis=1)

        m = Q[:, :2] / Q[:, 2:3]
        for _ in range(max_iter):
            r = residual(m)
            J = np.empty((m.shape[0], 2, 2))
            for k in range(2):
                e = np.zeros(2)
                e[k] = h
                J[:, :, k] = (residual(m + e) - residual(m - e)) / (2 * h)
            dm = np.linalg.solve(J, -r[:, :, None])[:, :, 0]
            m = m + dm
            if np.nanmax(np.abs(dm)) < tol:
                break
        d = np.concatenate([m, np.ones((m.shape[0], 1))], axis=1)
        out[i:i + BLOCK] = cam.lens.project(d)[0]
    return out


def best_of(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        res = fn()
        times.append(time.perf_counter() - t)
    return min(times), res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)

    normal = np.array([0.05, -0.03, 1.0])
    port = FlatPort(normal / np.linalg.norm(normal), 0.0253, [(0.01, 1.49)], 1.333)  # tilted by 3.3 deg
    lens = LensModel("PINHOLE", [1400.0, 1400.0, 959.5, 599.5], 1920, 1200)
    cam = Camera(lens, port)
    rng = np.random.default_rng(0)
    px_true = rng.uniform([0, 0], [1919, 1199], (a.n, 2))
    o, v = cam.backproject(px_true)
    P = o + v * rng.uniform(0.1, 3.0, (a.n, 1))

    t_pin = t_flat = t_ref = np.inf
    for i in range(a.repeat):  # interleaved, so load changes on a shared machine hit all three alike
        t, _ = best_of(lambda: lens.project(P), 1)
        t_pin = min(t_pin, t)
        t, (px_flat, ok) = best_of(lambda: cam.project_valid(P), 1)
        t_flat = min(t_flat, t)
        if i < max(1, a.repeat // 2):
            t, px_ref = best_of(lambda: numeric_gauss_newton_project(cam, P), 1)
            t_ref = min(t_ref, t)
    res = {
        "n_points": a.n,
        "pinhole_s": t_pin,
        "flat_port_s": t_flat,
        "numeric_gauss_newton_s": t_ref,
        "flat_over_pinhole": t_flat / t_pin,
        "numeric_over_flat": t_ref / t_flat,
        "flat_valid_fraction": float(ok.mean()),
        "flat_max_error_px": float(np.nanmax(np.abs(px_flat - px_true))),
        "numeric_max_error_px": float(np.nanmax(np.abs(px_ref - px_true))),
        "targets_met": bool(t_flat / t_pin <= 5 and t_ref / t_flat >= 20),
        "machine": f"{platform.processor() or platform.machine()}, numpy {np.__version__}",
    }
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{a.n} points, air|glass|water flat port tilted 3.3 deg, best of {a.repeat}")
        print(f"  pinhole projection        {t_pin * 1e3:9.1f} ms")
        print(f"  flat-port projection      {t_flat * 1e3:9.1f} ms  = {t_flat / t_pin:.2f}x pinhole (target <= 5)"
              f"  max error {res['flat_max_error_px']:.1e} px")
        print(f"  numeric 2-D Gauss-Newton  {t_ref * 1e3:9.1f} ms  = {t_ref / t_flat:.1f}x flat port (target >= 20)"
              f"  max error {res['numeric_max_error_px']:.1e} px")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
