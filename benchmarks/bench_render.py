"""Virtual-tank rendering of one 1024 x 1024 image with 4 x 4 super-sampling (16.8 M rays), through the Bubble Box
flat-port stack (air | 10 mm glass | 78 mm water | 6 mm acrylic | water, OPENCV lens) next to the same image
through a pinhole camera (PINHOLE, same fx, fy, cx, cy), timed in one run.

Two costs per camera: the ray field (every sub-pixel back-projected through lens + housing once per camera and
session, `camera_rays`) and the per-image render with that ray field (intersect the board, sample the texture,
backdrop, sensor effects; `render_board_view(..., rays=...)`), the median of --repeat images.

    .venv/bin/python benchmarks/bench_render.py [--supersample 4] [--repeat 3] [--json]

Target: <= 1 s per image through the flat-port stack.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.simulation.default_cameras import bubblebox_flatport_camera
from bubblebox_cal.simulation.render import camera_rays, render_board_view


def bench(camera: Camera, s: int, repeat: int) -> dict:
    board = parse_target("charuco:10x7:0.030:0.022:DICT_5X5_100")
    T = poses.matrix_from_rt([0.3, -0.35, 0.1], [-0.15, -0.1, 0.30])
    t, c = time.perf_counter(), time.process_time()
    rays = camera_rays(camera, s)
    t_rays, c_rays = time.perf_counter() - t, time.process_time() - c
    times, cpu = [], []
    rng = np.random.default_rng(0)
    render_board_view(camera, T, board, supersample=1, rng=rng)  # builds the board's texture pyramid once
    for i in range(repeat):
        Ti = T.copy()
        Ti[:3, 3] += 0.005 * i
        t, c = time.perf_counter(), time.process_time()
        img, corners, vis = render_board_view(camera, Ti, board, supersample=s, rays=rays, noise_sigma=1.0,
                                              blur_sigma_px=0.6, rng=rng)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return {"rays": rays.count, "ray_field_s": round(t_rays, 3), "ray_field_cpu_s": round(c_rays, 3),
            "ray_field_mb": round(rays.nbytes / 1e6, 1), "per_image_s": round(float(np.median(times)), 3),
            "per_image_all_s": [round(x, 3) for x in times],
            "per_image_cpu_s": round(float(np.median(cpu)), 3), "visible_corners": int(vis.sum())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--supersample", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    flat = bubblebox_flatport_camera()
    fx, fy, cx, cy = flat.lens.intrinsics()
    pinhole = Camera(LensModel("PINHOLE", [fx, fy, cx, cy], flat.width, flat.height))
    res = {"machine": platform.processor() or platform.machine(), "load_average": list(os.getloadavg()),
           "supersample": a.supersample,
           "image": [flat.width, flat.height],
           "flat_port": bench(flat, a.supersample, a.repeat), "pinhole": bench(pinhole, a.supersample, a.repeat)}
    res["per_image_ratio_flat_vs_pinhole"] = round(res["flat_port"]["per_image_cpu_s"]
                                                   / res["pinhole"]["per_image_cpu_s"], 2)
    res["ray_field_ratio_flat_vs_pinhole"] = round(res["flat_port"]["ray_field_cpu_s"]
                                                   / res["pinhole"]["ray_field_cpu_s"], 2)
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        for k in ("flat_port", "pinhole"):
            r = res[k]
            print(f"{k:10s} {r['rays'] / 1e6:.1f} M rays: ray field {r['ray_field_s']:.2f} s wall, {r['ray_field_cpu_s']:.2f} s CPU ({r['ray_field_mb']:.0f} MB), "
                  f"per image {r['per_image_s']:.3f} s wall, {r['per_image_cpu_s']:.3f} s CPU (all: {r['per_image_all_s']})")
        print(f"load average at start {res['load_average']}")
        print(f"CPU per image flat/pinhole = {res['per_image_ratio_flat_vs_pinhole']}, "
              f"CPU ray field flat/pinhole = {res['ray_field_ratio_flat_vs_pinhole']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
