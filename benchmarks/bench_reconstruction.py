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

from bubblebox_cal.reconstruction import pipeline  # noqa: E402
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


def reference_detect(img, *, min_area_px=12, threshold=None, dark_level=26.0):
    """detection.detect as it was before this benchmark (git 9a5fca8): np.median, numpy threshold, a zeroed
    full-size mask allocated per contour. Same output (tests/cal/reconstruction/test_reconstruction_speed.py)."""
    Detection = pipeline.detection.Detection
    bg = float(np.median(img[::4, ::4]))
    thr = threshold if threshold is not None else 0.5 * (bg + dark_level)
    mask = (img < thr).astype(np.uint8)
    H, W = img.shape
    out = []
    for c in cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]:
        if len(c) < 5:
            continue
        filled = np.zeros_like(mask)
        x, y, w, h = cv2.boundingRect(c)
        cv2.drawContours(filled[y:y + h, x:x + w], [c - [x, y]], -1, 1, thickness=cv2.FILLED)
        vv, uu = np.nonzero(filled[y:y + h, x:x + w])
        if vv.size < min_area_px:
            continue
        px = np.c_[uu + x, vv + y].astype(float)
        out.append(Detection(px.mean(0), float(vv.size), cv2.fitEllipse(c), c.reshape(-1, 2), px,
                             bool(x <= 0 or y <= 0 or x + w >= W or y + h >= H)))
    return out


class Variant:
    """A pipeline configuration: which rig object, which detect function and which pipeline keywords (e.g.
    the size method) for reconstruct_frame and reconstruct."""

    def __init__(self, label, rig, detect, **kw):
        self.label, self.rig, self.detect, self.kw = label, rig, detect, kw

    def __enter__(self):
        self._old = pipeline.detection.detect
        pipeline.detection.detect = self.detect
        return self

    def __exit__(self, *exc):
        pipeline.detection.detect = self._old


def measure(variants, session, images, cams, repeat):
    """Interleaved timing (variants alternate frame by frame, so load changes on a shared machine hit them
    alike); per frame the fastest of `repeat` passes. Returns {label: dict}."""
    n = len(images)
    per = {v.label: np.full((repeat, n), np.inf) for v in variants}
    full = {v.label: np.inf for v in variants}
    cold = {}
    for v in variants:   # first pass: CachedRig fills its tiles here
        with v:
            t0 = time.perf_counter()
            for im in images:
                pipeline.reconstruct_frame(v.rig, im, cams, **v.kw)
            cold[v.label] = n / (time.perf_counter() - t0)
    for r in range(repeat):
        for k, im in enumerate(images):
            for v in variants:
                with v:
                    t0 = time.perf_counter()
                    pipeline.reconstruct_frame(v.rig, im, cams, **v.kw)
                    per[v.label][r, k] = time.perf_counter() - t0
        for v in variants:
            with v:
                t0 = time.perf_counter()
                res = pipeline.reconstruct(v.rig, session, cams=cams, **v.kw)
                full[v.label] = min(full[v.label], time.perf_counter() - t0)
    out = {}
    for v in variants:
        with v:
            timer = instrument(v.rig)
            try:
                t0 = time.perf_counter()
                pipeline.reconstruct(v.rig, session, cams=cams, **v.kw)
                total = time.perf_counter() - t0
            finally:
                timer.restore()
        out[v.label] = {"frame": n / per[v.label].min(0).sum(), "full": n / full[v.label], "cold": cold[v.label],
                        "timer": timer, "total": total, "tracks": len(res["rows"])}
    return out


def report(label, n, m):
    fr, full, cold, timer, total = m["frame"], m["full"], m["cold"], m["timer"], m["total"]
    print(f"{label}:")
    print(f"  reconstruct_frame {fr:6.1f} pairs/s ({1e3 / fr:5.1f} ms/pair); whole reconstruct {full:6.1f} "
          f"pairs/s ({1e3 / full:5.1f} ms/pair); first pass {cold:5.1f} pairs/s")
    print(f"  120 Hz = 8.3 ms/pair: {120 / fr:.1f}x short" if fr < 120 else "  keeps up with 120 Hz")
    staged = 0.0
    parts = []
    for stage in ("detection", "matching", "triangulation", "size", "monocular", "tracking"):
        v = timer.excl.get(stage, 0.0)
        staged += v
        parts.append(f"{stage} {v / total:.1%}")
    parts.append(f"other {(total - staged) / total:.1%}")
    print(f"  stages (instrumented run, {1e3 * total / n:.1f} ms/pair): " + ", ".join(parts))
    print(f"  across stages, {CAMERA_MODEL}: {timer.model / total:.1%} ({timer.model_calls / n:.0f} calls/pair)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bubbles", type=int, default=5)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3, help="timed passes over the frames (fastest per frame)")
    ap.add_argument("--pin", action="store_true",
                    help="pin the process to one CPU (on a shared machine this can make it slower, not fairer)")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    cpu = pin_one_core() if a.pin else "not pinned"
    rig = load_rig("bubblebox-flatport").rig("water")
    cams = ("cam0", "cam1")
    from bubblebox_cal.geometry.ray_cache import CachedRig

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
        n_det = np.mean([sum(len(pipeline.detection.detect(im[c])) for c in cams) / 2 for im in images])
        pipeline.reconstruct_frame(rig, images[0], cams)   # warm-up (imports)
        new_detect = pipeline.detection.detect
        variants = [Variant("before: detection as in 9a5fca8, Rig", rig, reference_detect),
                    Variant("detection (this branch), Rig", rig, new_detect),
                    Variant("detection (this branch), CachedRig (whole-pixel rays cached per 32 px tile)",
                            CachedRig(rig), new_detect),
                    Variant("CachedRig, sub-pixel rays bilinear, --shape moments",
                            CachedRig(rig, subpixel="bilinear"), new_detect, shape_method="moments"),
                    Variant("CachedRig, sub-pixel rays bilinear, --shape cone (what reconstruct uses by default)",
                            CachedRig(rig, subpixel="bilinear"), new_detect)]
        m = measure(variants, session, images, cams, a.repeat)
        imgs = [im[c] for im in images for c in cams]
        t_det = {f.__name__: np.inf for f in (reference_detect, new_detect)}
        for _ in range(a.repeat):
            for im in imgs:
                for f in (reference_detect, new_detect):
                    t0 = time.perf_counter()
                    f(im)
                    t_det[f.__name__] = min(t_det[f.__name__], time.perf_counter() - t0)
    n = len(frames)
    print(f"{n} stereo pairs 1024x1024, {a.bubbles} bubbles ({n_det:.1f} detections per image), one thread "
          f"(CPU {cpu}); PNG decode {1e3 * t_decode:.1f} ms/pair (excluded: images pre-decoded); "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"detection, fastest image: {1e3 * t_det['detect']:.2f} ms now, {1e3 * t_det['reference_detect']:.2f} ms "
          f"before ({t_det['reference_detect'] / t_det['detect']:.1f}x)")
    for v in variants:
        report(v.label, n, m[v.label])
    b, c = m[variants[0].label], m[variants[-1].label]
    print(f"after / before (reconstruct_frame): {c['frame'] / b['frame']:.2f}x; "
          f"whole reconstruct: {c['full'] / b['full']:.2f}x")


if __name__ == "__main__":
    main()
