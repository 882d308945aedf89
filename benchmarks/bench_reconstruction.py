"""Reconstruction throughput: stereo pairs per second of the pipeline on simulator images (flat-port Bubble
Box, 1024 x 1024, 120 fps) on ONE core, at the density of the paper's scenes (~20 bubbles in view) and at 5,
CPU clock (time.process_time) beside wall clock, and the share of each stage.

    .venv/bin/python benchmarks/bench_reconstruction.py --bubbles 5,20 --frames 20 [--profile 25]

One core: OMP / OpenBLAS / MKL threads 1 (environment and threadpoolctl), cv2.setNumThreads(1). Images are
decoded before timing (on the box they arrive as arrays from the cameras). Per size method (cone = the
default, moments) and bubble count:
  * frame work: `pipeline.reconstruct_frame` per pair, warm `CachedRig` (the plume's ray tiles filled);
  * whole run, warm: `pipeline.reconstruct` over the pre-decoded sequence with that warm `CachedRig` (adds
    tracking, rows, summary): the steady state of a long sequence;
  * whole run, cold: `pipeline.reconstruct` given the plain bundle rig, as `reconstruct` runs on a fresh
    sequence (its `CachedRig` fills the ray tiles the bubbles touch during the run: a fixed cost per sequence
    that a 20-frame sequence cannot amortise);
  fastest of `--repeat` passes; CPU-clock pairs/s first, wall clock in brackets.
Stage shares come from a separate instrumented run: light timing wrappers around the pipeline's stage
functions (module attributes, the pipeline's API is untouched), exclusive time per stage:
      detection      detection.detect
      matching       matching.* (refractive epipolar curves and assignment)
      triangulation  triangulate_midpoint + back-projections of the centres made by the pipeline itself
      size           shape.* + back-projection of silhouette pixels/contour samples
      monocular      monocular_centre
      tracking       tracking.*
      other          the rest of reconstruct (glue, track post-processing, rows, summary)
and, across stages, the share spent in the camera model (rig.backproject / rig.project: lens + port).
`--profile N` prints cProfile's top N entries (internal time) of one warm whole run of the last case.
The script uses only the pipeline's public functions, so it also runs against an older tree
(PYTHONPATH=/other/tree) for a before / after on the same machine.
"""
import os

for _k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_k] = "1"

import argparse  # noqa: E402
import cProfile  # noqa: E402
import inspect  # noqa: E402
import pstats  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from bubblebox_cal.reconstruction import detection, pipeline  # noqa: E402
from bubblebox_cal.simulation.bubbles import random_bubbles, simulate_sequence  # noqa: E402
from bubblebox_cal.simulation.rig_file import load_rig  # noqa: E402
from bubblebox_core.session import open_session  # noqa: E402

CAMERA_MODEL = "camera model (rig.backproject / rig.project)"


class StageTimer:
    """Exclusive wall time per stage label; nested wrapped calls are charged to their own label."""

    def __init__(self):
        self.excl = defaultdict(float)
        self.calls = defaultdict(int)
        self.model = 0.0
        self.model_calls = 0
        self._stack = []   # [label, child time]
        self._undo = []

    def _run(self, label, fn, a, k):
        self._stack.append([label, 0.0])
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            dt = time.perf_counter() - t0
            _, child = self._stack.pop()
            self.excl[label] += dt - child
            self.calls[label] += 1
            if self._stack:
                self._stack[-1][1] += dt

    def wrap(self, owner, name, label):
        fn = getattr(owner, name, None)
        if fn is None or not callable(fn):
            return
        timer = self

        def wrapped(*a, **k):
            return timer._run(label, fn, a, k)

        self._set(owner, name, wrapped)

    def wrap_module(self, mod, label, skip=()):
        for name, obj in vars(mod).items():
            if (inspect.isfunction(obj) and obj.__module__ == mod.__name__ and not name.startswith("__")
                    and name not in skip):
                self.wrap(mod, name, label)

    def wrap_camera_model(self, rig):
        timer = self
        for name in ("backproject", "project"):
            fn = getattr(rig, name)

            def wrapped(*a, _fn=fn, **k):
                caller = sys._getframe(1).f_code.co_name
                if timer._stack:
                    label = timer._stack[-1][0]          # inside a stage: that stage's
                elif caller == "rays":
                    label = "size"                        # silhouette / contour rays (pipeline helper)
                elif caller in ("reconstruct_frame", "_match_candidates", "candidates"):
                    label = "triangulation"               # centre rays for triangulation / single views
                else:
                    label = "other"
                t0 = time.perf_counter()
                try:
                    return timer._run(label, _fn, a, k)
                finally:
                    timer.model += time.perf_counter() - t0
                    timer.model_calls += 1

            self._set(rig, name, wrapped)

    def _set(self, owner, name, value):
        old = owner.__dict__.get(name, _MISSING) if hasattr(owner, "__dict__") else _MISSING
        self._undo.append((owner, name, old))
        object.__setattr__(owner, name, value)

    def restore(self):
        for owner, name, old in reversed(self._undo):
            if old is _MISSING:
                object.__delattr__(owner, name)
            else:
                object.__setattr__(owner, name, old)
        self._undo.clear()


_MISSING = object()


def instrument(rig):
    from bubblebox_cal.reconstruction import detection, frame, matching, shape, tracking

    t = StageTimer()
    t.wrap(detection, "detect", "detection")
    t.wrap_module(matching, "matching")
    t.wrap(frame, "triangulate_midpoint", "triangulation")
    t.wrap_module(shape, "size", skip=("ellipsoid_volume", "equivalent_diameter"))
    t.wrap(frame, "monocular_centre", "monocular")
    t.wrap_module(tracking, "tracking")
    t.wrap_camera_model(rig)
    return t


def pin_one_core():
    try:
        cpu = sorted(os.sched_getaffinity(0))[0]
        os.sched_setaffinity(0, {cpu})
        return cpu
    except (AttributeError, OSError):
        return None


def _best(fn, repeat):
    """(best CPU s, best wall s) of `repeat` calls of fn()."""
    cpu = wall = np.inf
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu, wall = min(cpu, time.process_time() - c0), min(wall, time.perf_counter() - w0)
    return cpu, wall


def run_case(rig, n_bubbles, n_frames, seed, repeat, profile):
    from bubblebox_cal.geometry.ray_cache import CachedRig

    cams = ("cam0", "cam1")
    with tempfile.TemporaryDirectory() as d:
        seq = Path(d) / "seq"
        simulate_sequence(rig, seq, random_bubbles(n_bubbles, seed=seed, frames=n_frames, fps=120.0),
                          frames=n_frames, fps=120.0)
        session = open_session(seq)
        frames = session.synchronized_frames(cams)
        cache = {(c, f): session.read_image(c, f, 0) for f in frames for c in cams}
    session.read_image = lambda c, f, i=0: cache[(c, f)]   # pre-decoded: time the pipeline only
    images = [{c: cache[(c, f)] for c in cams} for f in frames]
    n = len(frames)
    n_det = np.mean([len(detection.detect(im[c])) for im in images for c in cams])
    out = {"n": n, "detections": n_det}
    for method in ("cone", "moments"):
        warm = CachedRig(rig, subpixel="bilinear")
        res = pipeline.reconstruct(warm, session, cams=cams, shape_method=method)   # fills the tiles
        cpu_f = np.full(n, np.inf)
        wall_f = np.full(n, np.inf)
        for _ in range(repeat):
            for k, im in enumerate(images):
                c0, w0 = time.process_time(), time.perf_counter()
                pipeline.reconstruct_frame(warm, im, cams, shape_method=method)
                cpu_f[k] = min(cpu_f[k], time.process_time() - c0)
                wall_f[k] = min(wall_f[k], time.perf_counter() - w0)
        full_warm = _best(lambda: pipeline.reconstruct(warm, session, cams=cams, shape_method=method), repeat)
        full_cold = _best(lambda: pipeline.reconstruct(rig, session, cams=cams, shape_method=method), repeat)
        timer = instrument(warm)
        try:
            t0 = time.perf_counter()
            pipeline.reconstruct(warm, session, cams=cams, shape_method=method)
            total = time.perf_counter() - t0
        finally:
            timer.restore()
        out[method] = {"frame": (n / cpu_f.sum(), n / wall_f.sum()), "warm": tuple(n / t for t in full_warm),
                       "cold": tuple(n / t for t in full_cold), "timer": timer, "total": total,
                       "bubbles": len(res["rows"])}
    if profile:
        warm = CachedRig(rig, subpixel="bilinear")
        pipeline.reconstruct(warm, session, cams=cams)
        pr = cProfile.Profile()
        pr.enable()
        pipeline.reconstruct(warm, session, cams=cams)
        pr.disable()
        out["profile"] = pr
    return out


def report(n_bubbles, m):
    n = m["n"]
    print(f"\n{n_bubbles} bubbles: {n} stereo pairs 1024x1024 at 120 fps, {m['detections']:.1f} detections per "
          f"image")
    for method in ("cone", "moments"):
        r = m[method]
        f, w, c = r["frame"], r["warm"], r["cold"]
        print(f"  --shape {method}{' (default)' if method == 'cone' else ''}: {r['bubbles']} bubbles found")
        print(f"    pairs/s CPU (wall): frame work {f[0]:6.1f} ({f[1]:6.1f}); whole run warm {w[0]:6.1f} ({w[1]:6.1f});"
              f" whole run cold {c[0]:6.1f} ({c[1]:6.1f})")
        print(f"    frame work {1e3 / f[0]:.1f} ms CPU/pair: " + ("keeps up with 120 Hz" if f[0] >= 120 else
                                                                  f"{120 / f[0]:.2f}x short of 120 Hz")
              + f"; whole run warm {1e3 / w[0]:.1f} ms/pair: " + ("keeps up" if w[0] >= 120 else
                                                                   f"{120 / w[0]:.2f}x short"))
        timer, total = r["timer"], r["total"]
        staged = 0.0
        parts = []
        for stage in ("detection", "matching", "triangulation", "size", "monocular", "tracking"):
            v = timer.excl.get(stage, 0.0)
            staged += v
            parts.append(f"{stage} {v / total:.1%}")
        parts.append(f"other {(total - staged) / total:.1%}")
        print(f"    stages (instrumented warm run, {1e3 * total / n:.1f} ms/pair wall): " + ", ".join(parts))
        print(f"    across stages, {CAMERA_MODEL}: {timer.model / total:.1%} ({timer.model_calls / n:.0f} calls/pair)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bubbles", default="5,20", help="comma-separated bubble counts (default 5,20)")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3, help="timed passes (fastest kept)")
    ap.add_argument("--profile", type=int, default=0, help="print cProfile's top N entries of the last case")
    ap.add_argument("--pin", action="store_true",
                    help="pin the process to one CPU (on a shared machine this can make it slower, not fairer)")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    cpu = pin_one_core() if a.pin else "not pinned"
    rig = load_rig("bubblebox-flatport").rig("water")
    counts = [int(x) for x in a.bubbles.split(",")]
    with threadpool_limits(1):
        pipeline.reconstruct_frame(rig, {c: np.full((1024, 1024), 230, np.uint8) for c in ("cam0", "cam1")},
                                   ("cam0", "cam1"))   # warm-up (imports)
        results = {nb: run_case(rig, nb, a.frames, a.seed, a.repeat, a.profile and nb == counts[-1])
                   for nb in counts}
    print(f"one thread (threadpoolctl + OMP/OpenBLAS/MKL=1, cv2 1 thread; CPU {cpu}); "
          f"load average {os.getloadavg()[0]:.1f}; pipeline from {Path(pipeline.__file__).parent.parent.parent}")
    for nb in counts:
        report(nb, results[nb])
    last = results[counts[-1]]
    if "profile" in last:
        print(f"\ncProfile, one warm whole run, {counts[-1]} bubbles, --shape cone (top {a.profile}, internal time):")
        pstats.Stats(last["profile"], stream=sys.stdout).sort_stats("tottime").print_stats(a.profile)


if __name__ == "__main__":
    main()
