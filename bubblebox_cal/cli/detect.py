"""`bubblebox-cal detect`: find the board in every image of a session (parallel, resumable)."""
from __future__ import annotations

from bubblebox_cal.cli.options import add_detector_argument
from bubblebox_core.arg_types import number_in, positive_float, positive_int

HELP = "detect a checkerboard/ChArUco board in every image of a session, one folder or two folders"
DESCRIPTION = """Detect the board in every image and write a detections file (docs/detections-format.md).

  bubblebox-cal detect SESSION --target charuco:10x7:0.030:0.022:DICT_5X5_100
  bubblebox-cal detect gopro_left/ gopro_right/ --target checkerboard:9x6:0.025 --out det.json

SESSION is a session folder, a folder of images (one camera) or two folders (stereo pairs by file name).
A second run resumes: finished images are not redone."""


def add_arguments(p):
    p.add_argument("session", nargs="+", metavar="SESSION", help="session folder, or one or two image folders")
    p.add_argument("--target", required=True, help="board spec string or board file (.json/.yaml)")
    p.add_argument("--out", help="detections file (default: SESSION/detections.json)")
    p.add_argument("--camera", action="append", help="only this camera (repeatable)")
    p.add_argument("--workers", type=number_in(int, 1, 512), help="processes (default: all available cores)")
    p.add_argument("--no-resume", action="store_true", help="redo every image")
    p.add_argument("--min-corners", type=positive_int, default=8, help="fewest corners for a usable view (default 8)")
    p.add_argument("--max-blur", type=positive_float, default=3.0, help="largest edge blur, px sigma (default 3)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_detector_argument(p)
    p.add_argument("--corners-vnl", metavar="FILE",
                   help="also write the detections as mrcal's corners.vnl (mrcal-calibrate-cameras --corners-cache "
                        "FILE 'cam0/*.png' ..., run in the session folder)")


def run(args) -> int:
    from bubblebox_cal.calibration.board_detection import DetectorSettings, detect_session
    from bubblebox_core.cli import emit

    det = detect_session(args.session if len(args.session) > 1 else args.session[0], args.target,
                         out=args.out, workers=args.workers, resume=not args.no_resume,
                         progress=not args.no_progress, cameras=args.camera,
                         settings=DetectorSettings(min_corners=args.min_corners, max_blur_px=args.max_blur,
                                                  detector=args.detector),
                         allow_turned=args.allow_turned_boards)
    counts = det.counts()
    lines = [f"{det.path}: {det.board.spec}"]
    if args.corners_vnl:
        from bubblebox_cal.calibration.board_detection import corners_vnl_text
        from bubblebox_core.atomic import atomic_write_text

        atomic_write_text(args.corners_vnl, corners_vnl_text(det, args.camera))
        lines.append(f"mrcal corners: {args.corners_vnl}")
    for cam, n in counts.items():
        lines.append(f"  {cam}: " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in n.items()))
        for f, status, reason in det.problems(cam):  # every image not used, with its reason
            lines.append(f"    frame {f}: {status.replace('_', ' ')}: {reason}")
    lines += [f"  missing: {m}" for m in det.missing]
    emit(args, {"detections": str(det.path), "target": det.board.spec, "counts": counts,
                "corners_vnl": args.corners_vnl,
                "problems": {c: det.problems(c) for c in det.camera_names},
                "unusable_images": det.unusable_images(), "missing_files": det.missing}, "\n".join(lines))
    return 0
