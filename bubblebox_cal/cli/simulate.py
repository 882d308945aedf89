"""`bubblebox-cal simulate`: render a virtual calibration session with exact ground truth."""
from __future__ import annotations

from bubblebox_core.arg_types import nonneg_float, nonneg_int, number_in

HELP = "render a virtual tank calibration session (images + exact ground truth) from a rig preset or file"
DESCRIPTION = """Render a virtual calibration session in the layout real capture writes (docs/session-format.md),
with exact ground truth in DIR/ground_truth/ (docs/virtual-tank.md).

examples:
  bubblebox-cal simulate --rig bubblebox-flatport --target charuco:10x7:0.030:0.022:DICT_5X5_100 --poses 40 --out tank
  bubblebox-cal simulate --rig bubblebox-deepsea --medium air --housing none --poses 30 --out inair
  bubblebox-cal simulate --rig my-rig.toml --bad blurred --poses 20 --out blurred --seed 7
"""


def add_arguments(p):
    from bubblebox_cal.simulation.pose_generators import BAD_KINDS

    p.add_argument("--rig", default="bubblebox-flatport",
                   help="preset (bubblebox-deepsea, bubblebox-flatport, gopro-tank, small-baseline) or a rig "
                        "description file (.toml); default bubblebox-flatport")
    p.add_argument("--target", default="charuco:10x7:0.030:0.022:DICT_5X5_100",
                   help="board spec (checkerboard:COLSxROWS:SQUARE_M or charuco:SQXxSQY:SQUARE_M:MARKER_M:DICT)")
    p.add_argument("--poses", type=number_in(int, 1, 100000), default=40, help="number of frames (board poses), default 40")
    p.add_argument("--out", required=True, help="session folder to create")
    p.add_argument("--seed", type=nonneg_int, default=0, help="random seed (same seed, same session); default 0")
    p.add_argument("--medium", choices=("water", "air"), default="water",
                   help="water (the rig's water, back-lit plates) or air (in-air intrinsic session)")
    p.add_argument("--housing", choices=("housing", "none"), default="housing",
                   help="in air: keep the housings (their water becomes air) or remove them (bare lenses)")
    p.add_argument("--bad", choices=BAD_KINDS, default=None, help="render a bad session of this kind")
    p.add_argument("--supersample", type=number_in(int, 1, 16), default=3, help="s x s rays per pixel (default 3)")
    p.add_argument("--noise", type=nonneg_float, default=1.0, help="read noise, 8-bit digital numbers (default 1.0)")
    p.add_argument("--blur", type=nonneg_float, default=0.6, help="lens blur, Gaussian sigma in px (default 0.6)")
    p.add_argument("--defocus", default=None, metavar="APERTURE_M:FOCUS_M",
                   help="depth of field: entrance-pupil diameter and focus distance in metres, e.g. 0.002:0.2")
    p.add_argument("--jpeg", type=number_in(int, 1, 100), default=None, metavar="QUALITY",
                   help="pass the images through JPEG compression at this quality (1-100)")
    p.add_argument("--video", default=None, metavar="FOURCC",
                   help="pass each camera's frames through video compression with this codec (mp4v, MJPG, XVID)")
    p.add_argument("--ideal", action="store_true",
                   help="no shot noise, vignetting or uneven light (read noise and blur as given)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing session in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from bubblebox_cal.calibration.targets import parse_target
    from bubblebox_cal.simulation.board_sessions import BoardSessionOptions, simulate_session
    from bubblebox_cal.simulation.rig_file import load_rig
    from bubblebox_core.cli import emit
    from bubblebox_core.errors import InputError
    from bubblebox_core.session import SessionError

    if args.poses < 1:
        raise InputError(f"--poses {args.poses}: give at least 1 pose")
    if args.supersample < 1 or args.supersample > 8:
        raise InputError(f"--supersample {args.supersample}: use 1..8")
    if args.jpeg is not None and not 1 <= args.jpeg <= 100:
        raise InputError(f"--jpeg {args.jpeg}: JPEG quality is 1..100")
    if args.noise < 0 or args.blur < 0:
        raise InputError("--noise and --blur must be >= 0")
    if args.housing == "none" and args.medium == "water":
        raise InputError("--housing none is for in-air sessions: add --medium air")
    board = parse_target(args.target)
    vrig = load_rig(args.rig)
    defocus = None
    if args.defocus:
        from bubblebox_cal.simulation.render import Defocus

        try:
            a, f = (float(x) for x in args.defocus.split(":"))
        except ValueError:
            raise InputError(f"--defocus {args.defocus!r}: give APERTURE_M:FOCUS_M, e.g. 0.002:0.2") from None
        if not (0 < a < 0.1 and 0 < f < 100):
            raise InputError(f"--defocus {args.defocus!r}: aperture (m) must be in (0, 0.1), focus (m) in (0, 100)")
        defocus = Defocus(a, f)
    kind = args.bad or "good"
    try:
        options = BoardSessionOptions(seed=args.seed, medium=args.medium, housing=args.housing, kind=kind,
                                      supersample=args.supersample, noise_sigma=args.noise, blur_sigma_px=args.blur,
                                      realistic=not args.ideal, jpeg_quality=args.jpeg, video_codec=args.video,
                                      defocus=defocus, overwrite=args.overwrite,
                                      progress=not args.no_progress and not args.json)
        summary = simulate_session(args.out, vrig, board, args.poses, options)
    except SessionError:
        raise
    except InputError as e:
        raise InputError(f"--rig {args.rig} --target {args.target}: {e}") from None
    doc = {"session": str(args.out), "rig": vrig.name, "target": board.spec, "medium": args.medium,
           "kind": kind, "seed": args.seed, **summary}
    cov = ", ".join(f"{k} {v:.0%}" for k, v in summary["coverage"].items())
    emit(args, doc, f"{args.out}: {summary['images']} images of {summary['frames']} frames ({kind}, {args.medium}), "
                    f"{summary['stereo_frames']} stereo-aimed; image coverage {cov}; ground truth in "
                    f"{args.out}/ground_truth ({summary['seconds']:.0f} s)")
    return 0
