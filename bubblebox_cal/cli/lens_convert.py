"""`bubblebox-cal lens-convert`: convert an in-air lens model between mrcal and OpenCV files."""
from __future__ import annotations

HELP = "convert an in-air lens model between mrcal .cameramodel and OpenCV FileStorage YAML/XML"
DESCRIPTION = """Convert an in-air lens model between mrcal and OpenCV files, losslessly.

Formats are chosen by suffix (.cameramodel = mrcal; .yml/.yaml/.xml = OpenCV FileStorage) or by --from/--to
(needed for .json, which could also be a bubblebox camera file). Only models both sides share convert:
OPENCV_FISHEYE has no mrcal equivalent, mrcal-only models (splined, CAHVOR, ...) have no OpenCV one.
The mrcal pose (rt_cam_ref) is kept when converting mrcal -> mrcal and dropped (with a note) for OpenCV.

examples:
  bubblebox-cal lens-convert left.cameramodel left.yaml
  bubblebox-cal lens-convert cam.yaml cam.cameramodel
"""

_SUFFIX = {".cameramodel": "mrcal", ".yml": "opencv", ".yaml": "opencv", ".xml": "opencv"}


def add_arguments(p):
    p.add_argument("input", help="input file")
    p.add_argument("output", help="output file (written atomically)")
    p.add_argument("--from", dest="from_fmt", choices=("mrcal", "opencv"), help="input format")
    p.add_argument("--to", dest="to_fmt", choices=("mrcal", "opencv"), help="output format")


def _fmt(path, given, what):
    from pathlib import Path

    from bubblebox_core.errors import InputError

    fmt = given or _SUFFIX.get(Path(path).suffix.lower())
    if fmt is None:
        raise InputError(f"{path}: cannot tell the {what} format from the suffix; pass --{'from' if what == 'input' else 'to'} "
                         "mrcal or opencv")
    return fmt


def run(args) -> int:
    import numpy as np

    from bubblebox_cal.io.mrcal import read_cameramodel, write_cameramodel
    from bubblebox_cal.io.opencv import read_opencv_camera, write_opencv_camera
    from bubblebox_core.cli import emit

    src, dst = _fmt(args.input, args.from_fmt, "input"), _fmt(args.output, args.to_fmt, "output")
    notes = []
    if src == "mrcal":
        lens, pose = read_cameramodel(args.input)
    else:
        lens, pose = read_opencv_camera(args.input), None
    if dst == "mrcal":
        write_cameramodel(args.output, lens, pose, note=f"converted from {args.input} by bubblebox-cal")
    else:
        if pose is not None and not np.allclose(pose, np.eye(4)):
            notes.append("the mrcal pose (rt_cam_ref) is not part of an OpenCV camera file and was dropped")
        write_opencv_camera(args.output, lens)
    doc = {"input": args.input, "output": args.output, "from": src, "to": dst, "model": lens.name,
           "parameters": lens.params.tolist(), "width": lens.width, "height": lens.height, "notes": notes}
    text = f"{args.input} ({src}) -> {args.output} ({dst}): {lens.name} {lens.width}x{lens.height}"
    emit(args, doc, "\n".join([text] + [f"note: {n}" for n in notes]))
    return 0
