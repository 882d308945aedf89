"""Reconstruction throughput: stereo pairs per second of the pipeline on simulator images (flat-port Bubble
Box, 1024 x 1024, ~5 bubbles per pair) on ONE core, and the share of each stage.

    .venv/bin/python benchmarks/bench_reconstruction.py --bubbles 5 --frames 20

One core: OMP / OpenBLAS / MKL threads 1, cv2.setNumThreads(1) and the process pinned to one CPU. Images are
decoded before timing (on the box they arrive as arrays from the cameras); the PNG decode cost is printed
apart. Figures:
  * pairs/s of `pipeline.reconstruct_frame` (per-pair work) and of the whole `pipeline.reconstruct` over the
    pre-decoded sequence (adds tracking and the per-bubble rows), no instrumentation;
  * stage shares from a second, instrumented run: light timing wrappers around the pipeline's stage
    functions (module attributes, so the pipeline's API is untouched), exclusive time per stage:
      detection      detection.detect
      matching       matching.* (refractive epipolar curves and assignment)
      triangulation  triangulate_midpoint + back-projections of the centres made by the pipeline itself
      size           shape.* + back-projection of silhouette pixels/contour samples (the `rays` helper)
      monocular      monocular_centre
      tracking       tracking.*
      other          the rest of reconstruct (glue, rows, summary)
    and, across stages, the share spent in the camera model (rig.backproject / rig.project: lens + port).
Stage functions the pipeline does not have (it is being reworked) are simply not wrapped.
"""
import os

for _k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_k] = "1"

import argparse  # noqa: E402
import inspect  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from bubblebox_ctrl.session import open_session  # noqa: E402

from bubblebox_cal.reconstruction import pipeline  # noqa: E402
from bubblebox_cal.reconstruction.simulator import random_bubbles, simulate_sequence  # noqa: E402
from bubblebox_cal.virtual_tank.rig_file import load_rig  # noqa: E402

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
    from bubblebox_cal.reconstruction import detection, matching, shape, tracking

    t = StageTimer()
    t.wrap(detection, "detect", "detection")
    t.wrap_module(matching, "matching")
    t.wrap(pipeline, "triangulate_midpoint", "triangulation")
    t.wrap_module(shape, "size", skip=("ellipsoid_volume", "equivalent_diameter"))
    t.wrap(pipeline, "monocular_centre", "monocular")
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


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bubbles", type=int, default=5)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3, help="timed passes over the frames (best is reported)")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    cpu = pin_one_core()
    rig = load_rig("bubblebox-flatport").rig("water")
    cams = ("cam0", "cam1")
    with tempfile.TemporaryDirectory() as d:
        seq = Path(d) / "seq"
        simulate_sequence(rig, seq, random_bubbles(a.bubbles, seed=a.seed, frames=a.frames), frames=a.frames)
        session = open_session(seq)
        frames = session.synchronized_frames(cams)
        t0 = time.perf_counter()
        cache = {(c, f): session.read_image(c, f, 0) for f in frames for c in cams}
        t_decode = (time.perf_counter() - t0) / len(frames)
        session.read_image = lambda c, f, i=0: cache[(c, f)]   # pre-decoded: time the pipeline only
        images = [{c: cache[(c, f)] for c in cams} for f in frames]
        n_det = np.mean([sum(len(v) for v in [pipeline.detection.detect(im[c]) for c in cams]) / 2
                         for im in images])
        pipeline.reconstruct_frame(rig, images[0], cams)   # warm-up (imports, caches)
        best_frame = best_full = np.inf
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            for im in images:
                pipeline.reconstruct_frame(rig, im, cams)
            best_frame = min(best_frame, time.perf_counter() - t0)
            t0 = time.perf_counter()
            res = pipeline.reconstruct(rig, session, cams=cams)
            best_full = min(best_full, time.perf_counter() - t0)
        timer = instrument(rig)
        try:
            t0 = time.perf_counter()
            pipeline.reconstruct(rig, session, cams=cams)
            total = time.perf_counter() - t0
        finally:
            timer.restore()
    n = len(frames)
    print(f"{n} stereo pairs 1024x1024, {a.bubbles} bubbles ({n_det:.1f} detections per image), one core "
          f"(CPU {cpu}), {len(res['rows'])} tracks")
    print(f"  reconstruct_frame: {n / best_frame:6.1f} pairs/s  ({1e3 * best_frame / n:.1f} ms per pair)")
    print(f"  reconstruct (all): {n / best_full:6.1f} pairs/s  ({1e3 * best_full / n:.1f} ms per pair)")
    print(f"  PNG decode (not included): {1e3 * t_decode:.1f} ms per pair")
    print(f"  120 Hz needs 8.3 ms per pair: {best_full / n * 120:.1f}x short" if best_full / n > 1 / 120
          else "  keeps up with 120 Hz")
    print(f"stage shares (instrumented run, {1e3 * total / n:.1f} ms per pair):")
    staged = 0.0
    for label in ("detection", "matching", "triangulation", "size", "monocular", "tracking"):
        v = timer.excl.get(label, 0.0)
        staged += v
        print(f"  {label:14s} {v / total:6.1%}   {1e3 * v / n:6.2f} ms/pair")
    other = total - staged
    print(f"  {'other':14s} {other / total:6.1%}   {1e3 * other / n:6.2f} ms/pair")
    print(f"  across stages, {CAMERA_MODEL}: {timer.model / total:.1%} "
          f"({timer.model_calls / n:.0f} calls per pair)")


if __name__ == "__main__":
    main()
