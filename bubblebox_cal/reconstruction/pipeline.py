"""The reconstruction pipeline: stereo image sequence + calibrated rig -> 3D bubbles, tracks, statistics.

Orchestration only: options (`options.py`) -> preprocessing (`preprocess.py`) -> per-frame work (`frame.py`,
in worker processes when asked) -> tracks and rows (`tracks.py`) -> summary (`summary.py`).
Depends on numpy, scipy, OpenCV, the bundle loader's Rig and the session reader only.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from bubblebox_cal.geometry.ray_cache import CachedRig
from bubblebox_cal.reconstruction import detection, halo, uncertainty, vertical
from bubblebox_cal.reconstruction import tracks as _tracks
from bubblebox_cal.reconstruction.frame import reconstruct_frame
from bubblebox_cal.reconstruction.observation import Observation
from bubblebox_cal.reconstruction.options import SHAPE_METHODS, ReconstructionError, ReconstructionOptions
from bubblebox_cal.reconstruction.preprocess import Preprocessor
from bubblebox_cal.reconstruction.summary import FrameStats, summarize

__all__ = ["reconstruct", "reconstruct_bundle", "reconstruct_frame", "plan_frames", "frame_function", "link_frames",
           "cached_rig", "with_world_fields", "FramePlan", "ReconstructionOptions", "ReconstructionError", "Observation",
           "SHAPE_METHODS"]


def reconstruct(rig, session, options: ReconstructionOptions | None = None, *, progress=None, calibration=None,
                **overrides) -> dict:
    """Run the pipeline over a `bubblebox_core.session.Session` with `options` (keyword arguments override its
    fields, e.g. `cams=("cam0", "cam2")`). `rig`'s frame is the frame of every output position (the world
    frame, +z up, when given a `BundleRig.in_world()`). `progress(n)` is called after each frame.
    Returns {"tracks", "rows", "summary", "preprocessor"}.
    `calibration`: the calibration covariance for the error bars (`uncertainty.CalibrationCovariance`);
    default: the covariance `rig` carries when it is a `BundleRig` (none: the calibration share is NaN).

    The stages are public for callers that spread the frame stage elsewhere (`reconstruct-batch` on a
    cluster): `plan_frames` -> `frame_function` per frame (any process, any order) -> `link_frames`."""
    opt = dataclasses.replace(options or ReconstructionOptions(), **overrides)
    if calibration is None and opt.error_bars and not opt.mono and hasattr(rig, "info"):
        calibration = uncertainty.CalibrationCovariance.from_bundle(rig, cams=opt.cams)
    rig = cached_rig(rig)
    plan = plan_frames(rig, session, opt)
    one = frame_function(rig, session, plan)
    per_frame = []
    for n, (f, t, r) in enumerate(_frame_results(one, plan.frames, plan.times, opt.workers)):
        per_frame.append((f, t, r))
        if progress:
            progress(n)
    return link_frames(rig, plan, per_frame, calibration=calibration)


@dataclasses.dataclass
class FramePlan:
    """What the frame stage needs for one sequence, fixed before any frame is reconstructed: the options,
    the frames (indices, times s, in time order), the fitted preprocessing stage (or None) and its ROIs.
    Picklable (it travels to cluster workers with the rig)."""
    options: ReconstructionOptions
    frames: list
    times: list
    preprocessor: object = None
    rois: dict | None = None
    backgrounds: dict | None = None     # per-camera back-light model (`detection`), None: uniform light
    light_spread: dict | None = None    # {camera: the back-light's relative unevenness}, for the validity check


def cached_rig(rig):
    """`rig` with its per-pixel ray cache (a `CachedRig`; unchanged when it is one already)."""
    if isinstance(rig, CachedRig):
        return rig
    # sub-pixel rays (centres, contour samples) from the cached whole-pixel rays: < 0.5 um at 0.4 m
    # against the exact model (tests/test_reconstruction_speed.py), saves a refractive call per stage
    return CachedRig(rig, subpixel="bilinear")


def plan_frames(rig, session, opt: ReconstructionOptions) -> FramePlan:
    """Check the options against the rig and session, list the frames and their times and fit the
    preprocessing stage (on frames spread over the whole sequence)."""
    _check(opt, rig, session)
    cams = opt.cams
    idx = session.synchronized_frames(list(cams))
    if not idx:
        raise ReconstructionError(f"{session.root}: no frame was captured by " + " and ".join(cams))
    times = _frame_times(session, cams[0], idx, opt.fps)
    pre = _fit_preprocessor(session, idx, _reader(rig, session, cams), opt)
    rois = {c: pre.roi(c) for c in cams} if pre is not None and opt.roi is not None else None
    backgrounds, light_spread = _background_models(idx, _reader(rig, session, cams), pre, cams)
    return FramePlan(opt, list(idx), times, pre, rois, backgrounds, light_spread)


def _reader(rig, session, cams):
    def read(f):
        images = {c: session.read_image(c, f, 0) for c in cams}
        for c in cams:
            if images[c].shape[::-1][:2] != (rig.cameras[c].width, rig.cameras[c].height):
                raise ReconstructionError(
                    f"{session.root}: frame {f} of {c} is {images[c].shape[1]}x{images[c].shape[0]}, the "
                    f"bundle's {c} is {rig.cameras[c].width}x{rig.cameras[c].height}: wrong bundle for these images")
        return images
    return read


def frame_function(rig, session, plan: FramePlan):
    """frame index -> `frame.reconstruct_frame`'s result for that frame of `session` (read, preprocessed)."""
    opt, pre, rois = plan.options, plan.preprocessor, plan.rois
    cams = opt.cams
    read = _reader(rig, session, cams)
    fixed = tuple(c for c in cams if pre is not None and pre.deblurs(c))

    def one(f):
        images = read(f)
        if pre is not None:
            images = {c: pre.apply(c, images[c])[0] for c in cams}
        return reconstruct_frame(rig, images, cams, mono_distance_m=opt.mono_distance_m, rois=rois,
                                 shape_method=opt.shape_method, gate_px=opt.epipolar_gate_px,
                                 max_ray_gap_m=opt.max_ray_gap_m, backgrounds=plan.backgrounds,
                                 fixed_threshold=fixed)
    return one


def link_frames(rig, plan: FramePlan, per_frame, *, calibration=None) -> dict:
    """per_frame: [(frame, time s, frame result)] for every frame of `plan`, in time order -> the result
    (tracks, rows, summary): tracking runs once over the whole sequence's observations. `calibration`
    (`uncertainty.CalibrationCovariance`, in `rig`'s frame): the calibration share of the error bars (None:
    reported missing)."""
    opt = plan.options
    if [f for f, _, _ in per_frame] != list(plan.frames):
        raise ReconstructionError("link_frames: the frame results do not cover the plan's frames in order")
    stats = FrameStats(opt.cams, list(plan.frames), list(plan.times))
    stats.light_spread = plan.light_spread
    obs = []
    for f, t, r in per_frame:
        stats.add(r)
        obs.append((f, t, r["bubbles"]))
    obs = halo.correct_observations(obs, opt.backlight_half_angle_deg)
    linked = _tracks.link(obs, opt)
    rows = _tracks.bubble_rows(linked.tracks, opt)
    summary = summarize(rows, linked, stats, opt, rig=rig, preprocessor=plan.preprocessor)
    if opt.error_bars:
        summary.update(uncertainty.add_error_bars(rows, linked.tracks, rig, opt, calibration, stats.duration_s))
        if calibration is None and not opt.mono and rows:
            # a notice, not a data flag: the data are fine, their error bars lack a share (the exit code of
            # `reconstruct` follows the data flags)
            summary["notes"].append(uncertainty.MISSING)
    return {"tracks": linked.tracks, "rows": rows, "summary": summary, "preprocessor": plan.preprocessor,
            "observations": obs}


def reconstruct_bundle(bundle_rig, session, options: ReconstructionOptions | None = None, *, up: str = "bundle",
                       progress=None) -> dict:
    """`reconstruct` in the world frame of a loaded bundle (`up="bundle"`; refused when the bundle has none) or
    of the vertical estimated from the bubbles (`up="auto"`: a first pass with second-moment sizes, then the
    reconstruction in the estimated frame). The summary says which vertical was used (`up_in_rig`,
    `up_source`, `up_sigma_deg`) and how far the bubbles' mean rise direction is from it (`up_deviation_deg`,
    flagged above `vertical.UP_DEVIATION_FLAG_DEG` + 3 standard errors)."""

    opt = options or ReconstructionOptions()
    world = vertical.world_frame(bundle_rig, up)
    if world["world_from_rig"] is None:
        world, _ = vertical.estimate_world(bundle_rig, session, opt, reconstruct)
    cal = (uncertainty.CalibrationCovariance.from_bundle(bundle_rig, world["world_from_rig"], opt.cams)
           if opt.error_bars and not opt.mono else None)
    result = reconstruct(bundle_rig.in_world(world["world_from_rig"]), session, opt, progress=progress,
                         calibration=cal)
    return with_world_fields(result, world)


def with_world_fields(result: dict, world: dict) -> dict:
    """`result` (of `reconstruct` in the frame `world` describes, `vertical.world_frame`) with the vertical's
    fields and the rise-direction check in its summary."""
    fields, flags = vertical.vertical_check(result["tracks"], world)
    s = result["summary"]
    s.update(fields)
    s["world_from_rig"] = np.asarray(world["world_from_rig"]).tolist()
    if world["up_source"] == "estimated-from-bubbles":
        s["up_tracks"] = world.get("up_tracks")
        s["flags"].append(f"vertical estimated from the bubbles' mean rise direction ({world.get('up_tracks')} tracks,"
                          f" +- {world['up_sigma_deg']:.2f} deg): currents tilt it; set the bundle's world frame "
                          "for results you can trust")
    s["flags"] += flags
    result["frame"] = "world"
    return result


def _check(opt: ReconstructionOptions, rig, session) -> None:
    if opt.shape_method not in SHAPE_METHODS:
        raise ReconstructionError(f"shape method {opt.shape_method!r}: use one of {', '.join(SHAPE_METHODS)}")
    if not (isinstance(opt.workers, int) and opt.workers >= 1):
        raise ReconstructionError(f"workers {opt.workers!r}: give a whole number of processes >= 1")
    cams = opt.cams
    if len(cams) not in (1, 2) or len(set(cams)) != len(cams):
        raise ReconstructionError(f"cameras {list(cams)}: give two different cameras (stereo) or one (mono)")
    for c in cams:
        if c not in session.cameras:
            raise ReconstructionError(f"{session.root}: the sequence has cameras {session.cameras}, "
                                      f"the pipeline needs {list(cams)}")
        if c not in rig.cameras:
            raise ReconstructionError(f"the bundle has cameras {rig.names}, the sequence needs {c}")
    if opt.mono_distance_m is not None and not opt.mono_distance_m > 0:
        raise ReconstructionError(f"mono distance {opt.mono_distance_m} m: give a positive distance")


def _frame_times(session, cam, idx, fps) -> list:
    """Time (s) of each frame: its `timestamp_s`, or index / fps where given or where a frame has none."""
    times = []
    for f in idx:
        ts = session.frame(cam, f).meta.get("timestamp_s")
        if fps is not None or ts is None:
            if fps is None:
                raise ReconstructionError(f"{session.root}: frames carry no timestamp_s; give --fps")
            ts = f / fps
        times.append(float(ts))
    return times


def _background_models(idx, read, pre, cams, n: int = 9):
    """Per camera the back-light model from `n` frames spread over the sequence (`detection.background_model`):
    ({camera: model, only for uneven light}, {camera: relative spread of the light})."""
    k = np.unique(np.linspace(0, len(idx) - 1, min(n, len(idx))).astype(int))
    frames = [read(idx[i]) for i in k]
    if pre is not None:
        frames = [{c: pre.apply(c, im[c])[0] for c in cams} for im in frames]
    models, spread = {}, {}
    for c in cams:
        m, sp = detection.background_model([im[c] for im in frames])
        spread[c] = sp
        if m is not None:
            models[c] = m
    return (models or None), spread


def _fit_preprocessor(session, idx, read, opt):
    """The preprocessing stage fitted on up to `opt.preprocess_frames` frames spread over the sequence, or
    None when neither an ROI nor deblurring is asked for."""
    if opt.roi is None and not opt.deblur:
        return None

    k = np.unique(np.linspace(0, len(idx) - 1, min(opt.preprocess_frames, len(idx))).astype(int))
    frames = [read(idx[i]) for i in k]
    return Preprocessor.fit({c: [im[c] for im in frames] for c in opt.cams}, roi=opt.roi, deblur=opt.deblur)


_WORK = None   # the per-frame function, inherited by forked workers


def _work(f):
    return _WORK(f)


def _frame_results(one, idx, times, workers):
    """(frame, time, one(frame)) in frame order, computed here or by `workers` forked processes."""
    global _WORK
    if workers == 1 or len(idx) < 2:
        for f, t in zip(idx, times):
            yield f, t, one(f)
        return
    import multiprocessing as mp

    import cv2
    # OpenCV's worker threads do not survive fork (a child's first parallel call would wait on them forever):
    # run OpenCV single-threaded while the workers exist (one process per core anyway)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    _WORK = one
    try:
        with mp.get_context("fork").Pool(min(workers, len(idx))) as pool:
            for f, t, r in zip(idx, times, pool.imap(_work, idx, chunksize=2)):
                yield f, t, r
    finally:
        _WORK = None
        cv2.setNumThreads(threads)

