"""`bubblebox-cal intrinsics`: perspective (in-air) calibration of each camera of a session."""
from __future__ import annotations

from bubblebox_cal.cli.options import add_detector_argument
from bubblebox_core.arg_types import number_in, positive_float

HELP = "in-air intrinsic calibration (OpenCV or mrcal backend) from a session or image folders"
DESCRIPTION = """Detect the board (resuming an existing detections file) and calibrate each camera.

  bubblebox-cal intrinsics SESSION --target charuco:10x7:0.030:0.022:DICT_5X5_100 --out cal/
  bubblebox-cal intrinsics imgs/ --target checkerboard:9x6:0.025 --backend opencv --model OPENCV_FISHEYE \\
      --out cal/

Models: PINHOLE, OPENCV, FULL_OPENCV (rational; = mrcal LENSMODEL_OPENCV8), OPENCV_FISHEYE (opencv backend),
LENSMODEL_SPLINED_STEREOGRAPHIC_... or 'splined' (mrcal backend). DIR/CAMERA/ receives CAMERA.camera.json (our
camera file), CAMERA.cameramodel (mrcal), intrinsics-report.json and PNG plots.

RMS: residual length over the inlier corners (OpenCV's figure, the same in every command); the per-axis
figure (mrcal's) is printed beside it. A model whose distortion folds inside the image, whose radial
coefficients are beyond a real lens's, or whose projection uncertainty at --uncertainty-distance exceeds 1 px is
refused in favour of the next smaller model (--keep-model to keep it). A RMS far above the detection noise or
more than 3 % outliers is a WARN naming the likely cause and the worst images.
Exit codes: 0 calibrated (verdict OK or WARN), 2 bad input."""


def add_arguments(p):
    p.add_argument("session", nargs="+", metavar="SESSION", help="session folder, or one or two image folders")
    p.add_argument("--target", required=True, help="board spec string or board file (.json/.yaml)")
    p.add_argument("--backend", choices=("mrcal", "opencv"), default="mrcal", help="solver (default mrcal)")
    p.add_argument("--model", default="FULL_OPENCV",
                   help="lens model (default FULL_OPENCV); refused in favour of a smaller one (OPENCV, PINHOLE) "
                        "when it is degenerate for the views, with the reason")
    p.add_argument("--keep-model", action="store_true",
                   help="keep --model even when it is degenerate for the views (a WARN instead of a smaller model)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--camera", action="append", help="only this camera (repeatable)")
    p.add_argument("--detections", help="detections file (default: DIR/detections.json)")
    p.add_argument("--uncertainty-distance", type=positive_float, default=0.208,
                   help="distance (m) at which the projection uncertainty is mapped (default 0.208: the middle of "
                        "the Bubble Box corridor, 0.110-0.306 m, where the camera is used)")
    p.add_argument("--workers", type=number_in(int, 1, 512), help="detection processes (default: all available cores)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    add_detector_argument(p)


def run(args) -> int:
    from pathlib import Path

    from bubblebox_cal.calibration.board_detection import detect_session, problem_lines
    from bubblebox_cal.calibration.intrinsics import (
        CalibrationError,
        calibrate_intrinsics,
        normalize_model,
        write_outputs,
    )
    from bubblebox_cal.cli.options import detection_kwargs
    from bubblebox_core.cli import emit
    from bubblebox_core.errors import require_mrcal
    from bubblebox_core.residuals import RMS_DEFINITION

    out = Path(args.out)
    sess = args.session if len(args.session) > 1 else args.session[0]
    normalize_model(args.backend, args.model)
    if args.backend == "mrcal":
        require_mrcal("intrinsics --backend mrcal (the default; --backend opencv works without it)")
    det = detect_session(sess, args.target, out=args.detections or out / "detections.json",
                         workers=args.workers, progress=not args.no_progress, cameras=args.camera,
                         **detection_kwargs(args))
    bad = det.unusable_images()
    doc = {"detections": str(det.path), "cameras": {}, "unusable_images": bad, "missing_files": det.missing}
    lines = [f"skipped {b['camera']} frame {b['frame']} ({b['file']}): {b['reason']}" for b in bad]
    lines += [f"missing: {m}" for m in det.missing]
    lines += [f"skipped {p}" for p in problem_lines(det, args.camera, skip_unusable=True)]
    for cam in (args.camera or det.camera_names):
        obs = det.observations(cam)
        counts = det.counts(cam)
        src = f"session {det.session_root}, camera {cam}"
        if not obs:
            raise CalibrationError(
                f"{src}: no usable board detections ({', '.join(f'{v} {k}' for k, v in counts.items())}); "
                f"check --target {det.board.spec} against the printed board's label. Reasons: " +
                "; ".join(sorted({r for _, _, r in det.problems(cam)})[:3]))
        labels = {f: r.get("file", f"frame {f}") for f, r in det.results(cam).items()}
        res = calibrate_intrinsics(obs, det.board, det.image_size(cam), backend=args.backend,
                                   model=args.model, source=src,
                                   uncertainty_distance_m=args.uncertainty_distance,
                                   keep_model=args.keep_model, labels=labels)
        files = write_outputs(res, out / cam, name=cam, source=src, plots=not args.no_plots)
        doc["cameras"][cam] = res.summary() | {"files": files, "detections": counts,
                                               "unusable_images": det.unusable_images(cam)}
        lines.append(f"{cam}: {res.backend} {res.model}, {len(res.frames)} views, RMS {res.rms_px:.3f} px "
                     f"(residual length; {res.rms_px_per_axis:.3f} px per axis), {len(res.outliers)} outliers "
                     f"-> {out / cam}")
        for r in res.model_refusals:
            lines.append(f"  refused {r['model']} ({'; '.join(r['reasons'])}); fitted {r['replaced_by']} instead")
        if res.lens is not None:
            fx, fy, cx, cy = res.lens.intrinsics()
            lines.append(f"  fx {fx:.2f}  fy {fy:.2f}  cx {cx:.2f}  cy {cy:.2f} px")
        lines.append(f"  verdict: {res.verdict}")
        lines += [f"  {f.line()}" for f in res.findings]
        lines += [f"  advice: {a}" for a in res.advice]
    doc["rms_definition"] = RMS_DEFINITION
    emit(args, doc, "\n".join(lines))
    return 0
