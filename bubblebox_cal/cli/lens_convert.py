"""`bubblebox-cal lens-convert`: convert one camera between mrcal, OpenCV, calibmar, ROS and bubblebox files."""
from __future__ import annotations

from bubblebox_core.arg_types import positive_float

HELP = "convert one camera between mrcal .cameramodel, OpenCV FileStorage, calibmar, ROS camera_info, bubblebox"
DESCRIPTION = """Convert one camera file to another format.

Input: any camera file bubblebox reads (mrcal .cameramodel, OpenCV FileStorage YAML/XML/JSON, ROS camera_info
YAML, calibmar calibration.yaml, bubblebox *.camera.json), recognised by name and content.
Output format by suffix (.cameramodel = mrcal; .yml/.yaml/.xml = OpenCV FileStorage; .json = bubblebox) or --to
(calibmar needs --to calibmar). What the output cannot hold is said in a note: the pose (calibmar, bubblebox),
mrcal's optimization_inputs and valid_intrinsics_region (kept mrcal -> mrcal, dropped otherwise).
Lens models: OPENCV_FISHEYE has no mrcal equivalent, mrcal-only models (splined, CAHVOR, ...) no OpenCV or
calibmar one. A camera with a housing written to mrcal or OpenCV becomes its best perspective approximation over
--range (the caustic check's fit; refused when it fails --threshold-px unless --approximate), with its error
figures in the file header.

examples:
  bubblebox-cal lens-convert left.cameramodel left.yaml
  bubblebox-cal lens-convert cam.yaml cam.cameramodel
  bubblebox-cal lens-convert camera_info.yaml calibration.yaml --to calibmar
"""


def add_arguments(p):
    p.add_argument("input", help="input camera file")
    p.add_argument("output", help="output file (written atomically)")
    p.add_argument("--from", dest="from_fmt", choices=("mrcal", "opencv", "ros", "calibmar", "bubblebox"),
                   help="input format (default: recognised by name and content)")
    p.add_argument("--to", dest="to_fmt", choices=("bubblebox", "calibmar", "opencv", "mrcal"), help="output format (default: by suffix)")
    p.add_argument("--range", default="0.110:0.306", metavar="NEAR:FAR",
                   help="working range of a perspective approximation, camera-frame depths in m (0.110:0.306)")
    p.add_argument("--threshold-px", type=positive_float, default=None, help="caustic-check threshold, px (0.2)")
    p.add_argument("--approximate", action="store_true",
                   help="write a perspective approximation even if it fails the threshold")


def run(args) -> int:
    from pathlib import Path

    from bubblebox_cal.io.camera_files import CAMERA_READERS, load_camera_with_pose, write_camera_file, write_format_for
    from bubblebox_core.cli import emit
    from bubblebox_core.errors import InputError

    src = Path(args.input)
    dst = write_format_for(args.output, args.to_fmt)
    if args.from_fmt:
        try:
            text = None if args.from_fmt == "mrcal" else src.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"{src}: cannot read the camera file ({e})") from None
        camera, ref_from_camera = CAMERA_READERS[args.from_fmt][1](src, text)
        src_fmt = args.from_fmt
    else:
        camera, ref_from_camera = load_camera_with_pose(src)
        src_fmt = _reader_name(src)
    camera_from_ref = None
    if ref_from_camera is not None:
        import numpy as np

        camera_from_ref = np.linalg.inv(ref_from_camera)
    extras, notes, header = {}, [], [f"converted from {src} by bubblebox-cal lens-convert"]
    if src_fmt == "mrcal":
        from bubblebox_cal.io.mrcal import cameramodel_extras

        extras = cameramodel_extras(src)
    approximation = None
    if camera.housing is not None and dst in ("mrcal", "opencv"):
        camera, camera_from_ref, approximation = _approximate(args, camera, camera_from_ref)
        header.append(approximation["text"])
        extras = {}
    notes += write_camera_file(args.output, camera, dst, camera_from_ref, header, **extras)
    lens = camera.lens
    doc = {"input": str(src), "output": args.output, "from": src_fmt, "to": dst, "model": lens.name,
           "parameters": lens.params.tolist(), "width": lens.width, "height": lens.height,
           "housing": None if camera.housing is None else camera.housing.kind, "notes": notes,
           "perspective_approximation": approximation}
    text = f"{src} ({src_fmt}) -> {args.output} ({dst}): {lens.name} {lens.width}x{lens.height}"
    lines = [text] + ([f"  {approximation['text']}"] if approximation else []) + [f"note: {n}" for n in notes]
    emit(args, doc, "\n".join(lines))
    return 0


def _reader_name(path) -> str:
    from bubblebox_cal.io.camera_files import CAMERA_READERS

    text = None
    if path.suffix != ".cameramodel":
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            return "?"
    return next((n for n, (claims, _) in CAMERA_READERS.items() if claims(path, text)), "?")


def _approximate(args, camera, camera_from_ref):
    import numpy as np

    from bubblebox_cal.bundle.exports import CameraExport, perspective_approximation
    from bubblebox_cal.cli.caustic_check import parse_range
    from bubblebox_core.errors import InputError

    pcam, virtual_from_camera, fig = perspective_approximation(camera, parse_range(args.range), args.threshold_px)
    fig["text"] = CameraExport(str(args.input), pcam, np.eye(4), False, fig).describe()
    if fig["verdict"] != "perspective-ok" and not args.approximate:
        raise InputError(f"{args.input}: the output format cannot hold the housing and the best perspective "
                         f"approximation fails the threshold ({fig['text']}); pass --approximate to write it anyway, "
                         "or write --to calibmar / a .camera.json")
    T = np.eye(4) if camera_from_ref is None else camera_from_ref
    return pcam, virtual_from_camera @ T, fig
