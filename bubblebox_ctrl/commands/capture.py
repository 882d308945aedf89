"""`bubblebox-ctrl capture`: synchronized stereo capture into a crash-safe session."""
from __future__ import annotations

import sys

from bubblebox_core.arg_types import finite_float, positive_float, positive_int
from bubblebox_core.cli import emit
from bubblebox_core.errors import InputError

HELP = "capture synchronized frames from two (or more) GigE cameras into a session"
DESCRIPTION = """Capture synchronized frames into SESSION (docs/capture.md, docs/session-format.md).

Frames are paired by trigger count (software trigger: frame id; free-run/hardware: camera timestamp),
never by arrival order. Dropped, failed and unpaired frames are reported with their frame numbers.
Exit code 0: every requested set complete; 1: frames missing or a camera lost (the session holds
everything written, state 'aborted' on a lost camera); 2: bad options or a camera not found.

  bubblebox-ctrl capture --cameras A,B --trigger software --frames 50 --out s1 --rate 10 --exposure 2ms
  bubblebox-ctrl capture --cameras 127.0.0.2,127.0.0.3 --trigger free-run --rate 120 --frames 1200 --out s2
  bubblebox-ctrl capture --cameras A,B --trigger /dev/ttyUSB0 --rate 120 --frames 600 --out s3
"""


def add_arguments(p):
    p.add_argument("--cameras", required=True,
                   help="comma-separated camera ids: serial number, Aravis device id or IP address")
    p.add_argument("--trigger", default="software",
                   help="'software' (host triggers every camera), 'free-run' (cameras run at --rate, paired by "
                        "timestamp; needs a shared clock), or the trigger box's pyserial URL (hardware, Line0)")
    p.add_argument("--frames", type=positive_int, required=True, help="synchronized sets to capture")
    p.add_argument("--out", required=True, help="session folder to create")
    p.add_argument("--rate", type=positive_float, default=10.0, help="trigger rate in Hz (default 10)")
    p.add_argument("--exposure", help="exposure time, e.g. 2ms, 500us (default: leave the camera's)")
    p.add_argument("--gain", type=finite_float, help="gain in the camera's units (Gain dB, or GainRaw)")
    p.add_argument("--pixel-format", default="Mono8", help="e.g. Mono8 (default), Mono16, RGB8, BayerRG8")
    p.add_argument("--roi", help="region of interest X,Y,WIDTH,HEIGHT in pixels")
    p.add_argument("--target", help="board for live feedback: checkerboard:9x6:0.025 or "
                                    "charuco:10x7:0.030:0.022:DICT_5X5_100")
    p.add_argument("--trigger-line", default="Line0", help="camera input line for hardware triggering")
    p.add_argument("--png-compression", type=int, default=1, choices=range(10), metavar="0-9",
                   help="PNG compression level (lossless at any level; 1 = fast, default)")
    p.add_argument("--image-format", default="png", choices=("png", "pgm", "tiff"),
                   help="lossless image format: png (default), pgm (raw, fastest; Mono only), tiff")
    p.add_argument("--frame-timeout", type=positive_float, help="seconds without a frame before a camera counts as lost")
    p.add_argument("--medium", default="water", choices=("water", "air"))


def run(args) -> int:
    from pathlib import Path

    from bubblebox_core.session import SessionError
    from bubblebox_core.target_spec import parse_target_spec
    from bubblebox_ctrl.cameras.aravis import CameraError, CameraNotFound, FeatureUnsupported
    from bubblebox_ctrl.capture import CaptureError, CaptureOptions, StereoCapture
    from bubblebox_ctrl.units import parse_duration_s

    cams = [c.strip() for c in args.cameras.split(",") if c.strip()]
    exposure = parse_duration_s(args.exposure, "--exposure") if args.exposure else None
    roi = tuple(int(v) for v in args.roi.split(",")) if args.roi else None
    if roi is not None and len(roi) != 4:
        raise InputError(f"--roi {args.roi!r}: expected X,Y,WIDTH,HEIGHT")
    if args.target:
        parse_target_spec(args.target)
    opts = CaptureOptions(cameras=cams, out=Path(args.out), frames=args.frames, trigger=args.trigger,
                          rate_hz=args.rate, exposure_s=exposure, gain=args.gain, pixel_format=args.pixel_format,
                          roi=roi, target=args.target, png_compression=args.png_compression,
                          frame_timeout_s=args.frame_timeout, image_format=args.image_format, trigger_line=args.trigger_line, medium=args.medium)
    from tqdm import tqdm

    bar = tqdm(total=args.frames, unit="set", desc="capture", file=sys.stderr, disable=None)
    last = [0]

    def progress(n):
        bar.update(n - last[0])
        last[0] = n

    def board(idx, found, coverage):
        marks = "  ".join(f"{c}: {'board' if f else ('no board' if f is False else 'not checked')}"
                          for c, f in found.items())
        cov = "  ".join(f"{c} {t}" for c, t in coverage.items())
        bar.write(f"frame {idx:6d}  {marks}   coverage {cov}", file=sys.stderr)

    cap = None
    try:
        cap = StereoCapture(opts, on_progress=progress, on_board=board if args.target else None)
        report = cap.run()
    except (CaptureError, CameraNotFound, FeatureUnsupported, SessionError) as e:
        bar.close()
        raise InputError(str(e)) from None
    except CameraError as e:
        bar.close()
        print(f"bubblebox-ctrl: capture failed: {e}", file=sys.stderr)
        return 1
    finally:
        bar.close()
        for problem in getattr(cap, "restore_problems", []):   # also after errors and Ctrl-C
            print(f"bubblebox-ctrl: {problem}", file=sys.stderr)
    report["session"] = str(opts.out)
    report["restore_problems"] = list(cap.restore_problems)
    lines = [f"session {opts.out}: {report['complete_sets']}/{report['frames_requested']} synchronized sets "
             f"({report['trigger']} trigger, {report['achieved_rate_hz']} sets/s, "
             f"{report['received_mb_per_s']} MB/s received)"]
    for name, c in report["cameras"].items():
        pk = c["packets"]
        lines.append(f"  {name} {c['camera']}: {c['written']} written, missing {_short(c['missing_frames'])}, "
                     f"failed {_short([f['frame'] for f in c['failed_frames']])}, "
                     f"unpaired {_short(c['unpaired_frames'])}, disk too slow {_short(c['writer_dropped_frames'])}; "
                     f"packets missing {pk['n_missing_packets']}, "
                     f"resent {pk['n_resent_packets']}")
    if report.get("board"):
        lines.append(f"  board found: {report['board']['found']}")
    if report["error"]:
        lines.append(f"  ERROR: {report['error']}")
    lines += [f"  NOT RESTORED: {p}" for p in report["restore_problems"]]
    emit(args, report, "\n".join(lines))
    return 0 if report["ok"] else 1


def _short(xs, n=12):
    if not xs:
        return "none"
    s = ",".join(str(x) for x in xs[:n])
    return f"{len(xs)} [{s}{',...' if len(xs) > n else ''}]"
