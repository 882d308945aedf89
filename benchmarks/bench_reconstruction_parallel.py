"""Reconstruction throughput with one process per core: frames are independent up to tracking, so the box's
computer can run `pipeline.reconstruct_frame` on N cores and track afterwards. Stereo pairs per second of the
per-frame work for N = 1 .. cores processes, for both size methods (flat-port Bubble Box, 1024 x 1024, ~5
bubbles per pair, images pre-decoded and shared with the workers by fork, every worker's ray cache warm).

    .venv/bin/python benchmarks/bench_reconstruction_parallel.py --bubbles 5 --frames 40
"""
import argparse
import multiprocessing as mp
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402

from bubblebox_cal.geometry.ray_cache import CachedRig  # noqa: E402
from bubblebox_cal.reconstruction import pipeline  # noqa: E402
from bubblebox_cal.simulation.bubbles import random_bubbles, simulate_sequence  # noqa: E402
from bubblebox_cal.simulation.rig_file import load_rig  # noqa: E402
from bubblebox_core.session import open_session  # noqa: E402

IMAGES = []     # filled before the pool forks: the workers share the decoded frames
_RIG = None


def _init(shape_method):
    global _RIG, _SHAPE
    cv2.setNumThreads(1)
    _RIG = CachedRig(load_rig("bubblebox-flatport").rig("water"), subpixel="bilinear")
    _SHAPE = shape_method
    for im in IMAGES:          # warm this worker's ray cache (on the box: once per dive)
        pipeline.reconstruct_frame(_RIG, im, shape_method=_SHAPE)


def _frame(k):
    return len(pipeline.reconstruct_frame(_RIG, IMAGES[k], shape_method=_SHAPE)["bubbles"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bubbles", type=int, default=5)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3, help="timed passes (fastest kept)")
    a = ap.parse_args()
    rig = load_rig("bubblebox-flatport").rig("water")
    with tempfile.TemporaryDirectory() as d:
        seq = Path(d) / "seq"
        simulate_sequence(rig, seq, random_bubbles(a.bubbles, seed=a.seed, frames=a.frames), frames=a.frames)
        s = open_session(seq)
        IMAGES.extend({c: s.read_image(c, f, 0) for c in ("cam0", "cam1")} for f in s.synchronized_frames(["cam0", "cam1"]))
    n = len(IMAGES)
    cores = len(os.sched_getaffinity(0))
    print(f"{n} stereo pairs 1024x1024, {a.bubbles} bubbles per pair, {cores} cores, load average "
          f"{os.getloadavg()[0]:.1f}")
    ctx = mp.get_context("fork")
    for shape_method in ("moments", "cone"):
        base = None
        for procs in range(1, cores + 1):
            with ctx.Pool(procs, initializer=_init, initargs=(shape_method,)) as pool:
                pool.map(_frame, range(n), chunksize=1)          # warm-up pass through the pool
                best = float("inf")
                for _ in range(a.repeat):
                    t0 = time.perf_counter()
                    pool.map(_frame, range(n), chunksize=2)
                    best = min(best, time.perf_counter() - t0)
            rate = n / best
            base = base or rate
            print(f"--shape {shape_method:7s} {procs} process(es): {rate:6.1f} pairs/s ({1e3 / rate:5.1f} ms/pair), "
                  f"{rate / base:.2f}x one process; 120 Hz {'kept' if rate >= 120 else f'{120 / rate:.1f}x short'}")


if __name__ == "__main__":
    main()
