"""Flat-port projection and back-projection, timed in one run (CPU clock beside wall clock, one thread):

* forward projection of N points (air | glass | water, tilted normal) against (a) a bare numpy pinhole
  projection of the same points (fx x / z + cx: the floor), (b) our pinhole `LensModel` (its own overhead),
  (c) a 2-D Gauss-Newton on the in-air image point with numeric central differences (the approach calibmar /
  colmap_underwater ship), written here and vectorized the same way as ours;
* against OpenPTV (`optv`, the `bench` extra; liboptv's C code) on the same camera with an untilted port
  (OpenPTV's glass model: one plane, camera looking down -Z; world = (x, -y, L - z) of our camera frame,
  millimetres): its multimedia projection (`image_coordinates` + `convert_arr_metric_to_pixel`) and its exact
  C ray tracing (`single_cam_point_positions`: pixel -> metric -> ray through the glass -> the point on the
  plane Z = 0) against ours (`Camera.backproject` + the same plane), with the error of each against the
  exact pixel / point.

    .venv/bin/python benchmarks/bench_flat_port.py [--n 1000000] [--repeat 5] [--json]

Targets (issue 19): our pinhole <= 2x bare numpy, flat port <= 8x bare numpy, back-projection no slower
than OpenPTV's C ray tracing, round trip <= 1e-9 px; >= 20x faster than the numeric-Newton reference.
"""
from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
from threadpoolctl import threadpool_limits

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
    """(best CPU s, best wall s, result) of `repeat` calls."""
    cpu = wall = np.inf
    res = None
    for _ in range(repeat):
        c, t = time.process_time(), time.perf_counter()
        res = fn()
        cpu, wall = min(cpu, time.process_time() - c), min(wall, time.perf_counter() - t)
    return cpu, wall, res


def bare_pinhole(P, f, c):
    z = P[:, 2]
    return np.stack([f[0] * P[:, 0] / z + c[0], f[1] * P[:, 1] / z + c[1]], axis=1)


def openptv_side_by_side(n, repeat, rng, k=(0.0, 0.0)):
    """Our untilted flat-port camera and the same camera in OpenPTV (see the module doc); `k`: radial
    distortion k1, k2 (normalised, OpenCV's; OpenPTV's Brown model holds k1 / c^2, k2 / c^4 in mm), undone by
    OpenPTV's `distorted_to_flat` before its ray tracing and by our `LensModel.unproject` in ours."""
    try:
        from optv.calibration import Calibration
        from optv.imgcoord import image_coordinates
        from optv.orientation import single_cam_point_positions
        from optv.parameters import ControlParams, VolumeParams
        from optv.transforms import convert_arr_metric_to_pixel, convert_arr_pixel_to_metric, distorted_to_flat
    except ImportError:
        print("OpenPTV side by side skipped: pip install optv (the `bench` extra)")
        return None
    W, H, F, D, T = 1920, 1200, 1400.0, 0.0253, 0.010
    lens = (LensModel("PINHOLE", [F, F, W / 2, H / 2], W, H) if not any(k) else
            LensModel("OPENCV", [F, F, W / 2, H / 2, k[0], k[1], 0.0, 0.0], W, H))
    cam = Camera(lens, FlatPort([0, 0, 1.0], D, [(T, 1.49)], 1.333))
    pix, L = 0.01, 1000.0                      # OpenPTV in mm: 10 um pixels, camera 1 m above the origin
    cc = F * pix
    cal = Calibration(pos=np.array([0, 0, L]), angs=np.zeros(3), prim_point=np.array([0, 0, cc]),
                      rad_dist=np.array([k[0] / cc ** 2, k[1] / cc ** 4, 0.0]),
                      glass=np.array([0, 0, L - (D + T) * 1e3]))
    cpar = ControlParams(1, image_size=(W, H), pixel_size=(pix, pix), cam_side_n=1.0, wall_ns=[1.49],
                         wall_thicks=[T * 1e3], object_side_n=1.333)
    vpar = VolumeParams(x_span=np.array([-500.0, 500.0]), z_spans=[np.array([-100.0, 100.0])] * 2)
    mm = cpar.get_multimedia_params()
    px = np.c_[rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)]
    o, d = cam.backproject(px)
    s = (L / 1e3 - o[:, 2]) / d[:, 2]          # the exact points on the plane z_cam = L (OpenPTV's Z = 0)
    Q = o + s[:, None] * d
    Qw = np.c_[Q[:, 0], -Q[:, 1], L / 1e3 - Q[:, 2]] * 1e3

    def ours_back():
        o, d = cam.backproject(px)
        s = (L / 1e3 - o[:, 2]) / d[:, 2]
        return o + s[:, None] * d

    def optv_back():
        met = convert_arr_pixel_to_metric(px, cpar)
        if any(k):
            met = distorted_to_flat(met, cal)
        return single_cam_point_positions(met[:, None, :].copy(), cpar, [cal], vpar)[0]

    def optv_proj():
        return convert_arr_metric_to_pixel(image_coordinates(Qw, cal, mm), cpar)

    r = {}
    for _ in range(repeat):     # interleaved
        for key, fn in (("ours_back", ours_back), ("optv_back", optv_back), ("ours_proj", lambda: cam.project(Q)),
                        ("optv_proj", optv_proj)):
            c, w, out = best_of(fn, 1)
            old = r.get(key, (np.inf, np.inf, None))
            r[key] = (min(old[0], c), min(old[1], w), out)
    Xo = r["ours_back"][2]
    Xo_w = np.c_[Xo[:, 0], -Xo[:, 1], L / 1e3 - Xo[:, 2]] * 1e3
    return {
        "n_points": n, "radial_k1_k2": list(k),
        "ours_backproject_cpu_s": r["ours_back"][0], "ours_backproject_wall_s": r["ours_back"][1],
        "optv_ray_tracing_cpu_s": r["optv_back"][0], "optv_ray_tracing_wall_s": r["optv_back"][1],
        "ours_project_cpu_s": r["ours_proj"][0], "optv_project_cpu_s": r["optv_proj"][0],
        "backproject_optv_over_ours": r["optv_back"][0] / r["ours_back"][0],
        "project_optv_over_ours": r["optv_proj"][0] / r["ours_proj"][0],
        "ours_vs_optv_point_max_mm": float(np.nanmax(np.abs(Xo_w - r["optv_back"][2]))),
        "ours_project_max_error_px": float(np.nanmax(np.abs(r["ours_proj"][2] - px))),
        "optv_project_max_error_px": float(np.nanmax(np.abs(r["optv_proj"][2] - px))),
        "ours_back_vs_exact_mm": float(np.nanmax(np.abs(Xo_w - Qw))),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    threadpool_limits(1)

    normal = np.array([0.05, -0.03, 1.0])
    port = FlatPort(normal / np.linalg.norm(normal), 0.0253, [(0.01, 1.49)], 1.333)  # tilted by 3.3 deg
    f, c = (1400.0, 1400.0), (959.5, 599.5)
    lens = LensModel("PINHOLE", [*f, *c], 1920, 1200)
    cam = Camera(lens, port)
    rng = np.random.default_rng(0)
    px_true = rng.uniform([0, 0], [1919, 1199], (a.n, 2))
    o, v = cam.backproject(px_true)
    P = o + v * rng.uniform(0.1, 3.0, (a.n, 1))

    t = {k: (np.inf, np.inf) for k in ("bare", "pinhole", "flat", "back", "ref")}
    for i in range(a.repeat):  # interleaved, so load changes on a shared machine hit all alike
        for key, fn in (("bare", lambda: bare_pinhole(P, f, c)), ("pinhole", lambda: lens.project(P)),
                        ("flat", lambda: cam.project_valid(P)), ("back", lambda: cam.backproject(px_true))):
            cpu, wall, out = best_of(fn, 1)
            t[key] = (min(t[key][0], cpu), min(t[key][1], wall))
            if key == "flat":
                px_flat, ok = out
        if i < max(1, a.repeat // 2):
            cpu, wall, px_ref = best_of(lambda: numeric_gauss_newton_project(cam, P), 1)
            t["ref"] = (min(t["ref"][0], cpu), min(t["ref"][1], wall))
    bare = t["bare"][0]
    res = {
        "n_points": a.n,
        **{f"{k}_cpu_s": v[0] for k, v in t.items()}, **{f"{k}_wall_s": v[1] for k, v in t.items()},
        "pinhole_over_bare": t["pinhole"][0] / bare,
        "flat_over_bare": t["flat"][0] / bare,
        "numeric_over_flat": t["ref"][0] / t["flat"][0],
        "flat_valid_fraction": float(ok.mean()),
        "flat_max_error_px": float(np.nanmax(np.abs(px_flat - px_true))),
        "numeric_max_error_px": float(np.nanmax(np.abs(px_ref - px_true))),
        "machine": f"{platform.processor() or platform.machine()}, numpy {np.__version__}",
    }
    ptvs = [openptv_side_by_side(min(a.n, 200_000), a.repeat, np.random.default_rng(1), k)
            for k in ((0.0, 0.0), (-0.1, 0.02))]
    ptvs = [p for p in ptvs if p]
    if ptvs:
        res["openptv"] = ptvs
    res["targets_met"] = bool(res["pinhole_over_bare"] <= 2 and res["flat_over_bare"] <= 8
                              and res["numeric_over_flat"] >= 20 and res["flat_max_error_px"] <= 1e-9
                              and all(p["backproject_optv_over_ours"] >= 1 for p in ptvs))
    if a.json:
        print(json.dumps(res, indent=2))
        return 0
    ms = lambda k: f"{t[k][0] * 1e3:9.1f} ms CPU ({t[k][1] * 1e3:8.1f} wall)"  # noqa: E731
    print(f"{a.n} points, air|glass|water flat port tilted 3.3 deg, best of {a.repeat}, one thread")
    print(f"  bare numpy pinhole        {ms('bare')}")
    print(f"  LensModel pinhole         {ms('pinhole')}  = {res['pinhole_over_bare']:.2f}x bare (target <= 2)")
    print(f"  flat-port projection      {ms('flat')}  = {res['flat_over_bare']:.2f}x bare (target <= 8)"
          f"  max error {res['flat_max_error_px']:.1e} px")
    print(f"  flat-port back-projection {ms('back')}")
    print(f"  numeric 2-D Gauss-Newton  {ms('ref')}  = {res['numeric_over_flat']:.1f}x flat port (target >= 20)"
          f"  max error {res['numeric_max_error_px']:.1e} px")
    for ptv in ptvs:
        lens_txt = ("pinhole" if not any(ptv["radial_k1_k2"]) else
                    "radial distortion k1 %g, k2 %g (ours: OPENCV; OpenPTV: Brown + distorted_to_flat)"
                    % tuple(ptv["radial_k1_k2"]))
        print(f"OpenPTV side by side ({ptv['n_points']} pixels, untilted port, {lens_txt}, CPU clock):")
        print(f"  back-projection: ours {ptv['ours_backproject_cpu_s'] * 1e3:.1f} ms, OpenPTV C ray tracing "
              f"{ptv['optv_ray_tracing_cpu_s'] * 1e3:.1f} ms = {ptv['backproject_optv_over_ours']:.2f}x ours "
              f"(target >= 1); points differ by {ptv['ours_vs_optv_point_max_mm']:.1e} mm")
        print(f"  projection: ours {ptv['ours_project_cpu_s'] * 1e3:.1f} ms (max error "
              f"{ptv['ours_project_max_error_px']:.1e} px), OpenPTV {ptv['optv_project_cpu_s'] * 1e3:.1f} ms "
              f"= {ptv['project_optv_over_ours']:.2f}x ours (max error {ptv['optv_project_max_error_px']:.1e} px)")
    print("targets met" if res["targets_met"] else "targets NOT all met")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
