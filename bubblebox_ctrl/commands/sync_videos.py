"""`bubblebox-ctrl sync-videos LEFT RIGHT --out SESSION`: align two videos on the sync flash, extract pairs."""
from __future__ import annotations

from bubblebox_core.arg_types import fraction, nonneg_int, number_in, positive_int
from bubblebox_core.cli import emit
from bubblebox_core.errors import CheckFailed, InputError

HELP = "find the sync flash in two videos (GoPro variant), report the offset, extract synchronized pairs"
DESCRIPTION = """Find the trigger box's coded sync flash in LEFT and RIGHT automatically, report the frame offset
(flash frame index in RIGHT minus in LEFT), the sub-frame offset from the rolling-shutter band and a
confidence, and write synchronized pairs (LEFT frame i, RIGHT frame i + round(subframe_offset)) into SESSION.

Exit 0: synchronized; 1: no flash, two ambiguous flashes, or confidence below --min-confidence;
2: unreadable video, different frame rates, bad options.

  bubblebox-ctrl sync-videos left.mp4 right.mp4 --out tank1 --every 10
  bubblebox-ctrl sync-videos left.mp4 right.mp4 --json --no-extract
"""


def add_arguments(p):
    p.add_argument("left", help="LEFT video (becomes cam0)")
    p.add_argument("right", help="RIGHT video (becomes cam1)")
    p.add_argument("--out", help="session folder to write the pairs to (required unless --no-extract)")
    p.add_argument("--no-extract", action="store_true", help="only report the offset")
    p.add_argument("--every", type=positive_int, default=1, help="keep every Nth pair (default 1)")
    p.add_argument("--start", type=nonneg_int, default=0, help="first LEFT frame to extract")
    p.add_argument("--max-pairs", type=positive_int, help="stop after this many pairs")
    p.add_argument("--readout", type=fraction, default=1.0,
                   help="rolling-shutter readout time as a fraction of the frame period (0 = global shutter; "
                        "default 1.0)")
    p.add_argument("--bands", type=number_in(int, 1, 10000), default=64, help="horizontal bands per frame for the sub-frame estimate")
    p.add_argument("--search-from", type=nonneg_int, help="search for the flash from this frame (both videos)")
    p.add_argument("--search-to", type=nonneg_int, help="search for the flash up to this frame (both videos)")
    p.add_argument("--pattern", help="sync code the trigger box flashes (its SYNC:PATTern, firmware default "
                                     "1111100110101); each flash must show exactly this code")
    p.add_argument("--min-confidence", type=fraction, default=0.3, help="fail (exit 1) below this confidence")


def run(args) -> int:
    from bubblebox_ctrl.video_sync import (
        VideoSyncError,
        extract_pairs,
        read_brightness,
        restrict,
        synchronize,
    )

    if not args.no_extract and not args.out:
        raise InputError("give --out SESSION for the pairs, or --no-extract to only report the offset")
    if args.every < 1 or not (0.0 <= args.readout <= 2.0) or args.bands < 1:
        raise InputError("--every must be >= 1, --readout within 0..2 frame periods, --bands >= 1")
    from pathlib import Path

    from bubblebox_core.progress import progress_bar

    bars = []

    def progress_for(path):
        def start(total):
            bar = progress_bar(total, f"scan {Path(path).name}", "frame")
            bars.append(bar)
            return lambda: bar.update(1)
        return start

    try:
        b = [restrict(read_brightness(p, bands=args.bands, progress=progress_for(p)), args.search_from,
                      args.search_to) for p in (args.left, args.right)]
        res = synchronize(*b, readout=args.readout, pattern=args.pattern)
    except VideoSyncError as e:
        raise CheckFailed(str(e)) from None
    finally:
        for bar in bars:
            bar.close()
    doc = res.to_dict()
    text = (f"flash: LEFT frame {res.left_flash_frame} (onset {res.left_onset:.3f}), RIGHT frame "
            f"{res.right_flash_frame} (onset {res.right_onset:.3f})\n"
            f"frame_offset {res.frame_offset}  subframe_offset {res.subframe_offset:+.3f} frames "
            f"({res.offset_s * 1e3:+.2f} ms)  confidence {res.confidence:.2f} "
            f"({res.edges_matched} edges, spread {res.edge_spread_frames:.3f} frames)")
    if res.confidence < args.min_confidence:
        emit(args, doc | {"ok": False}, text)
        raise CheckFailed(f"sync confidence {res.confidence:.2f} below --min-confidence {args.min_confidence}")
    if not args.no_extract:
        bar = progress_bar(None, "extract", "pair")
        try:
            ext = extract_pairs(args.left, args.right, res, args.out, every=args.every, start=args.start,
                                max_pairs=args.max_pairs, progress=lambda n: bar.update(1))
        finally:
            bar.close()
        doc.update(ext)
        text += f"\n{ext['pairs_written']} synchronized pairs written to {ext['session']}"
    emit(args, doc | {"ok": True}, text)
    return 0
