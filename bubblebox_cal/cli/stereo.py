"""`bubblebox-cal stereo SESSION --target SPEC --cameras CAM0,CAM1 --out DIR`."""
from __future__ import annotations

from bubblebox_cal.cli.options import add_detector_argument
from bubblebox_cal.cli.selection import add_selection_arguments, ties_of
from bubblebox_core.arg_types import nonneg_int
from bubblebox_core.cli import emit
from bubblebox_core.errors import InputError

HELP = "calibrate rig_from_camera of a stereo rig (optionally refining the housings) from synchronized views"
DESCRIPTION = """Wide-baseline stereo extrinsics through the full refractive models: synchronized views of one board
(ChArUco partial views are fine), each camera's model with its housing as starting values (--cameras, camera
files in session camera order). The first camera is the rig frame. Writes cam<k>.yaml (calibmar, with the pose of
cam<k> in cam0's frame), cam<k>.camera.json, result.json (rms_px, absolute parameter values with start and
standard deviation, rig_from_camera per camera, rig_from_target per frame, triangulation uncertainty at the
corridor centre — a warning instead for parallel cameras) and residual PNGs. What is estimated: --estimate minus
--fix (default `pose`, + `housing` with --refine-housings; names as result.json spells them, docs/calibration.md);
--tie cam0,cam1 shares one flat interface between cameras (estimated once, in the rig frame)."""


def add_arguments(p):
    p.add_argument("session", nargs="+", help="session folder, or two folders LEFT_DIR RIGHT_DIR")
    p.add_argument("--target", required=True, help="board spec")
    p.add_argument("--cameras", required=True, help="comma-separated camera files, in session camera order")
    p.add_argument("--refine-housings", action="store_true", help="estimate the housings jointly (= adding "
                   "`housing` to --estimate)")
    add_selection_arguments(p, default="pose")
    p.add_argument("--world-board", type=nonneg_int, metavar="VIEW", help="frame index of a reference board view in the "
                   "session (board hung plumb or laid level at the world origin): result.json gains the world "
                   "frame (world_from_rig, +z up), which `bundle import --rig result.json` carries into the bundle")
    p.add_argument("--world-board-mount", choices=("plumb", "level"), default="plumb",
                   help="how the reference board was mounted (default plumb: vertical, rows horizontal, top up)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--detections", help="detections file, resumed if it exists (default: OUT/detections.json; "
                   "never into the session folder)")
    add_detector_argument(p)


def _phase_printer(prefix: str):
    """Plain lines on stderr, `prefix: phase (elapsed s)`: progress that also reads well in a log."""
    import sys
    import time

    t0 = time.monotonic()
    return lambda text: print(f"{prefix}: {text} ({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)


def run(args) -> int:
    from pathlib import Path

    import numpy as np

    from bubblebox_cal import load_camera
    from bubblebox_cal.bundle.world_board import world_from_views
    from bubblebox_cal.calibration.outputs import write_outputs
    from bubblebox_cal.calibration.session_views import detection_labels, views_from_session
    from bubblebox_cal.calibration.targets import load_target
    from bubblebox_cal.calibration.workflows import calibrate_stereo
    from bubblebox_cal.cli.options import detection_kwargs, print_problem
    from bubblebox_cal.geometry.rig import Rig

    files = [f for f in args.cameras.split(",") if f]
    board = load_target(args.target)
    cams = [load_camera(f) for f in files]
    det_path = Path(args.detections) if args.detections else Path(args.out) / "detections.json"
    names, views = views_from_session(args.session, board, progress=not args.json, out=det_path,
                                      report=print_problem, **detection_kwargs(args))
    if len(names) != len(cams):
        raise InputError(f"the session has cameras {names} but --cameras gives {len(cams)} files")
    estimate = args.estimate + (",housing" if args.refine_housings else "")
    rep = calibrate_stereo(dict(zip(names, cams)), views, refine_housings=args.refine_housings,
                           log=None if args.json else _phase_printer("stereo"), estimate=estimate, fix=args.fix,
                           ties=ties_of(args), loss=args.loss)
    from bubblebox_cal.bundle import covariance

    r = rep.result
    # the camera parameters' covariance, which `bundle import --rig result.json` carries into the bundle
    cov = covariance.section(*(r.camera_covariance or (r.parameter_names, r.covariance)), rms_px=r.rms_px)
    extra = {covariance.FIELD: cov} if cov is not None else None
    if args.world_board is not None:
        r = rep.result
        extra = dict(extra or {})
        extra["world"] = world_from_views(Rig(dict(r.cameras), dict(r.rig_from_camera)), views, args.world_board,
                                           board, args.world_board_mount, source_name=" ".join(args.session))
    from bubblebox_core.html_report import file_input

    inputs = [file_input(s, "session") for s in args.session] + [file_input(args.target, "target")]
    doc = write_outputs(rep, args.out, extra=extra, inputs=inputs + [file_input(f, "camera file") for f in files],
                        labels=detection_labels(det_path))
    lines = [f"stereo: RMS {doc['rms_px']:.3f} px (residual length) over {len(views)} views -> {args.out}"]
    for k, T in rep.result.rig_from_camera.items():
        t = np.asarray(T)[:3, 3] * 1e3
        lines.append(f"  rig_from_{k}: t = [{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] mm")
    if rep.triangulation_std_m is not None:
        lines.append(f"  triangulation std at the corridor centre: {rep.triangulation_std_m * 1e3:.4f} mm")
    if extra and "world" in extra:
        w = extra["world"]
        lines.append(f"  world frame from board view {args.world_board} ({args.world_board_mount}): up in rig "
                     f"{np.round(np.asarray(w['world_from_rig'])[2, :3], 4).tolist()} +- {w['up_sigma_deg']:.3f} deg")
    if doc.get("trust"):
        lines.append(f"  trust: {doc['trust']}")
    lines.append(f"  verdict: {doc['verdict']}")
    lines += [f"  {f}" for f in doc.get("finding_lines", [])]
    lines += [f"  warning: {w}" for w in doc.get("warnings", [])]
    emit(args, doc, "\n".join(lines))
    return 1 if doc["verdict"] == "FAIL" else 0
