"""Sustained two-camera capture from the Aravis fake cameras to disk: sets/s, frames dropped, disk write rate.

    .venv/bin/python benchmarks/bench_capture.py [--seconds 5] [--sizes 1024,512] [--rates 120,60,30]
                                                 [--formats pgm,png] [--out DIR]

Starts two arv-fake-gv-camera-0.8 (127.0.0.2, 127.0.0.3), free-runs them at each rate (they share the host
clock, so pairing is by timestamp) and captures through bubblebox_ctrl.capture.StereoCapture into a session on
disk, durable writes (group commit). Also measures what one fake camera delivers alone (no disk), the ceiling
the pair cannot beat. Prints one JSON line per run and a markdown table.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bubblebox_ctrl.cameras.aravis import CameraSettings, open_camera  # noqa: E402
from bubblebox_ctrl.cameras.fake import ADDRESSES, FakeCamera, ensure_loopback_addresses  # noqa: E402
from bubblebox_ctrl.capture import CaptureOptions, StereoCapture  # noqa: E402


def single_camera_ceiling(size, rate, seconds):
    cam = open_camera("127.0.0.2")
    cam.configure(CameraSettings(roi=(0, 0, size, size), pixel_format="Mono8", trigger=None, frame_rate_hz=rate))
    cam.start(rate)
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < seconds:
        f = cam.pop(0.2)
        n += f is not None and f.ok
    el = time.monotonic() - t0
    cam.close()
    return n / el


def disk_only(out, size, n, fmt):
    """Durable group-commit writes of n synthetic size x size Mono8 frames per camera, no cameras: MB/s, fps."""
    import numpy as np

    from bubblebox_core.session import CameraInfo, SessionWriter

    y, x = np.mgrid[:size, :size]
    imgs = [((x + y + k) % 255).astype(np.uint8) for k in range(8)]
    t0 = time.monotonic()
    with SessionWriter(out, [CameraInfo("cam0", size, size), CameraInfo("cam1", size, size)], source="bench") as w:
        for start in range(0, n, 16):
            for cam in ("cam0", "cam1"):
                w.write_frames(cam, [(k, imgs[k % 8], {}) for k in range(start, min(n, start + 16))], ext="." + fmt)
    el = time.monotonic() - t0
    nbytes = sum(f.stat().st_size for f in Path(out).rglob("*") if f.is_file())
    return {"disk_only": True, "size": size, "format": fmt, "frames": 2 * n,
            "frames_per_s": round(2 * n / el, 1), "disk_mb_per_s": round(nbytes / el / 1e6, 1)}


def run_one(out, size, rate, seconds, fmt):
    frames = int(rate * seconds)
    opts = CaptureOptions(cameras=["A", "B"], out=out, frames=frames, trigger="free-run", rate_hz=rate,
                          roi=(0, 0, size, size), pixel_format="Mono8", image_format=fmt, png_compression=1)
    import resource

    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.monotonic()
    rep = StereoCapture(opts).run()
    wall = time.monotonic() - t0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    nbytes = sum(f.stat().st_size for f in Path(out).rglob("*") if f.is_file())
    dropped = {k: len(c["missing_frames"]) + len(c["failed_frames"]) for k, c in rep["cameras"].items()}
    return {"size": size, "rate_hz": rate, "format": fmt, "frames_per_camera": frames,
            "complete_sets": rep["complete_sets"], "dropped": dropped,
            "sets_per_s": rep["achieved_rate_hz"], "received_mb_per_s": rep["received_mb_per_s"],
            "disk_mb_per_s": round(nbytes / rep["elapsed_s"] / 1e6, 2), "elapsed_s": rep["elapsed_s"],
            "wall_s": round(wall, 2), "error": rep["error"],
            "capture_cpu_ms_per_frame": round(1e3 * cpu / max(1, sum(c["received"] for c in rep["cameras"].values())), 2),
            "writer_dropped": {k: len(c["writer_dropped_frames"]) for k, c in rep["cameras"].items()}}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--sizes", default="1024", help="square ROI sizes, comma-separated")
    ap.add_argument("--rates", default="120,60,30")
    ap.add_argument("--formats", default="pgm,png")
    ap.add_argument("--disk-frames", type=int, default=240, help="frames per camera for the disk-only run")
    ap.add_argument("--out", help="folder for the sessions (default: a temp dir, removed afterwards)")
    a = ap.parse_args(argv)
    ensure_loopback_addresses()
    base = Path(a.out or tempfile.mkdtemp(prefix="bench_capture_"))
    rows = []
    cams = [FakeCamera(s, ip) for s, ip in ADDRESSES.items()]
    try:
        load = os.getloadavg()[0]
        for fmt in a.formats.split(","):
            d = disk_only(base / f"disk_{fmt}", max(int(v) for v in a.sizes.split(",")), a.disk_frames, fmt)
            print(json.dumps(d), flush=True)
            shutil.rmtree(base / f"disk_{fmt}", ignore_errors=True)
        top = max(float(r) for r in a.rates.split(","))
        for size in (int(v) for v in a.sizes.split(",")):
            ceiling = single_camera_ceiling(size, top, min(3.0, a.seconds))
            print(json.dumps({"size": size, "single_fake_camera_fps_alone_at_%g_hz" % top: round(ceiling, 1),
                              "load_avg_1min": round(load, 2)}), flush=True)
        for size, fmt, rate in ((int(z), f, float(r)) for z in a.sizes.split(",") for f in a.formats.split(",")
                                for r in a.rates.split(",")):
            if True:
                out = base / f"s_{size}_{fmt}_{int(rate)}"
                shutil.rmtree(out, ignore_errors=True)
                row = run_one(out, size, rate, a.seconds, fmt)
                row["load_avg_1min"] = round(os.getloadavg()[0], 2)
                rows.append(row)
                print(json.dumps(row), flush=True)
                if not a.out:
                    shutil.rmtree(out, ignore_errors=True)
    finally:
        for c in cams:
            c.stop()
        if not a.out:
            shutil.rmtree(base, ignore_errors=True)
    print("\n| size | format | rate Hz | sets/s | complete/requested | dropped (cam0, cam1) | received MB/s | "
          "disk MB/s | capture CPU ms/frame | load |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['size']}² Mono8 | {r['format']} | {r['rate_hz']:g} | {r['sets_per_s']} | "
              f"{r['complete_sets']}/{r['frames_per_camera']} | {r['dropped']['cam0']}, {r['dropped']['cam1']} | "
              f"{r['received_mb_per_s']} | {r['disk_mb_per_s']} | {r['capture_cpu_ms_per_frame']} | "
              f"{r['load_avg_1min']} |")


if __name__ == "__main__":
    main()
