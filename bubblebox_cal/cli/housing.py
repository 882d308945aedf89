"""`bubblebox-cal housing SESSION --target SPEC --intrinsics CAM --port flat|dome --out DIR`."""
from __future__ import annotations

from bubblebox_cal.cli.options import add_detector_argument
from bubblebox_cal.cli.selection import add_selection_arguments, parameter_lines
from bubblebox_core.arg_types import nonneg_float, number_in, positive_float
from bubblebox_core.cli import emit

HELP = "calibrate a camera's housing (flat-port normal + distance, or dome centre) from underwater views"
DESCRIPTION = """Housing calibration (the calibmar workflow): the in-air lens is given (--intrinsics, a camera file),
the housing is estimated from underwater views of the board through the full refractive model. What is
estimated: --estimate minus --fix, groups or result.json names (default `housing`: flat normal + distance, or
the dome centre; e.g. `--estimate housing,housing[cam0].thickness_0 --fix housing[cam0].distance`). Indices are
always held fixed. Writes cam0.yaml (calibmar), cam0.camera.json, result.json, residuals PNG and the
detections (DIR/detections.json unless --detections; never into the image folder). Also fits the best
perspective model to the same detections and says which to trust.

The housing's dimensions come from the --intrinsics file when it holds a housing of the --port kind; otherwise
they must be given (metres): dome --dome-radius and --glass-thickness, flat --distance and --glass-thickness.
Giving a dimension that differs from the file's housing is an error (drop the option, or remove the housing
from the file). Dimensions that look like millimetres (a dome radius above 1 m, glass above 0.1 m) are refused.

  bubblebox-cal housing water/ --target checkerboard:8x6:0.030 --intrinsics cam0.camera.json --port dome \\
      --dome-radius 0.043552 --glass-thickness 0.00375 --out housing/

RMS: residual length (OpenCV's figure, the same in every command). Verdict: FAIL (exit 1) when the solve
stopped at its iteration limit; WARN when the RMS is far above the detection noise, when more than 3 % of the
corners are outliers, or when points cannot be projected (each with the likely cause and the worst images).
Exit codes: 0 OK or WARN, 1 FAIL (the result is still written), 2 bad input."""

# plausible ranges (m): outside them a value was almost surely given in millimetres (or is a typo)
DOME_RADIUS_RANGE = (0.002, 1.0)
GLASS_THICKNESS_MAX = 0.1
FLAT_DISTANCE_MAX = 0.5


def add_arguments(p):
    p.add_argument("session", nargs="+", help="session folder, or a folder of images")
    p.add_argument("--target", required=True, help="board spec, e.g. charuco:10x7:0.030:0.022:DICT_5X5_100")
    p.add_argument("--intrinsics", required=True, help="camera file with the in-air lens (and nominal housing)")
    p.add_argument("--port", choices=("flat", "dome"), required=True)
    p.add_argument("--camera", default=None, help="session camera to use (default: the first)")
    p.add_argument("--detections", metavar="FILE",
                   help="detections file, resumed if it exists (default: DIR/detections.json)")
    p.add_argument("--distance", type=positive_float, default=None,
                   help="flat: nominal port distance from the projection centre, m (required unless the "
                        "--intrinsics file has a flat port)")
    p.add_argument("--glass-thickness", type=nonneg_float, default=None,
                   help="glass thickness, m (required unless the --intrinsics file has the housing)")
    p.add_argument("--glass-index", type=number_in(float, 1, 3), default=None,
                   help="glass refractive index (default: the file's housing, else 1.49)")
    p.add_argument("--water-index", type=number_in(float, 1, 2), default=None,
                   help="water refractive index (default: the file's housing, else 1.333)")
    p.add_argument("--dome-radius", type=positive_float, default=None,
                   help="dome: inner radius, m (required unless the --intrinsics file has a dome)")
    p.add_argument("--dome-centre", "--dome-center", dest="dome_centre", metavar="X:Y:Z", default=None,
                   help="dome: starting dome centre in the camera frame, m (default: the file's, else 0:0:0)")
    p.add_argument("--estimate-intrinsics", action="store_true", help="estimate the lens jointly (= adding "
                   "`intrinsics` to --estimate)")
    add_selection_arguments(p, default="housing", ties=False)
    p.add_argument("--no-progress", action="store_true", help="no progress lines")
    p.add_argument("--out", required=True, help="output folder")
    add_detector_argument(p)


def _parse_centre(text):
    from bubblebox_core.errors import InputError

    if text is None:
        return None
    try:
        c = [float(v) for v in str(text).replace(",", ":").split(":")]
        if len(c) != 3 or not all(abs(v) < float("inf") for v in c):
            raise ValueError
    except ValueError:
        raise InputError(f"--dome-centre {text!r}: expected X:Y:Z in metres (camera frame), e.g. 0.001:-0.001:-0.005"
                         ) from None
    return c


def check_units(port: str, *, radius=None, thickness=None, distance=None, centre=None, where: str = "") -> None:
    """InputError (exit 2) for housing dimensions that cannot be metres: the likely slip is millimetres."""
    from bubblebox_core.errors import InputError

    src = f" ({where})" if where else ""
    if radius is not None and not (DOME_RADIUS_RANGE[0] <= radius <= DOME_RADIUS_RANGE[1]):
        hint = f"; in metres that is {radius / 1e3:g}" if radius > DOME_RADIUS_RANGE[1] else ""
        raise InputError(f"--dome-radius {radius:g}{src}: a dome's inner radius is {DOME_RADIUS_RANGE[0]:g}-"
                         f"{DOME_RADIUS_RANGE[1]:g} m; the value looks like millimetres{hint} (give metres)")
    if thickness is not None and thickness > GLASS_THICKNESS_MAX:
        raise InputError(f"--glass-thickness {thickness:g}{src}: above {GLASS_THICKNESS_MAX:g} m; the value looks like "
                         f"millimetres; in metres that is {thickness / 1e3:g} (give metres)")
    if distance is not None and distance > FLAT_DISTANCE_MAX:
        raise InputError(f"--distance {distance:g}{src}: a flat port more than {FLAT_DISTANCE_MAX:g} m from the lens? "
                         f"the value looks like millimetres; in metres that is {distance / 1e3:g} (give metres)")
    if radius is not None and thickness is not None and thickness >= radius:
        raise InputError(f"--glass-thickness {thickness:g} m is not smaller than --dome-radius {radius:g} m{src}: "
                         "check both are metres")
    if centre is not None and radius is not None:
        import math

        n = math.sqrt(sum(v * v for v in centre))
        if n >= radius:
            raise InputError(f"--dome-centre {':'.join(f'{v:g}' for v in centre)}{src} is {n:g} m from the lens, "
                             f"outside the dome (radius {radius:g} m): give metres, e.g. 0.001:-0.001:-0.005")


def nominal_housing(args, file_housing, source: str):
    """The starting housing of --port: the file's (no conflicting option) or one built from the options (every
    dimension given). InputError naming the option and the fix otherwise."""
    from bubblebox_core.errors import InputError

    centre = _parse_centre(getattr(args, "dome_centre", None))
    if file_housing is not None and file_housing.kind == args.port:
        h = file_housing
        if args.port == "dome":
            have = {"--dome-radius": (args.dome_radius, h.inner_radius),
                    "--glass-thickness": (args.glass_thickness, h.thickness),
                    "--glass-index": (args.glass_index, h.glass_index),
                    "--water-index": (args.water_index, h.outer_index)}
        else:
            layers = list(h.layers)
            have = {"--distance": (args.distance, h.distance),
                    "--glass-thickness": (args.glass_thickness, layers[0][0] if len(layers) == 1 else None),
                    "--glass-index": (args.glass_index, layers[0][1] if len(layers) == 1 else None),
                    "--water-index": (args.water_index, h.outer_index)}
        for opt, (given, in_file) in have.items():
            if given is not None and (in_file is None or abs(given - in_file) > 1e-9 * max(1.0, abs(in_file))):
                raise InputError(f"{opt} {given:g} conflicts with the {args.port} port already in {source} "
                                 f"({opt.lstrip('-').replace('-', ' ')} {in_file if in_file is None else f'{in_file:g}'}"
                                 f"): drop {opt} to start from the file's housing, or give an --intrinsics file "
                                 "without a housing (the in-air lens only) to use the options")
        if args.port == "dome":
            check_units("dome", radius=h.inner_radius, thickness=h.thickness, where=f"the dome in {source}")
            if centre is not None:
                check_units("dome", radius=h.inner_radius, centre=centre)
                h = type(h)(centre, h.inner_radius, h.thickness, h.glass_index, h.outer_index, h.inner_index)
        else:
            if centre is not None:
                raise InputError("--dome-centre is for --port dome")
            check_units("flat", distance=h.distance, where=f"the flat port in {source}")
        return h, []
    glass_index = 1.49 if args.glass_index is None else args.glass_index
    water_index = 1.333 if args.water_index is None else args.water_index
    assumed = []
    if args.glass_index is None:
        assumed.append("glass index 1.49 (--glass-index)")
    if args.water_index is None:
        assumed.append("water index 1.333 (--water-index)")
    what = (f"{source} has a {file_housing.kind} port, not {args.port}" if file_housing is not None
            else f"{source} has no housing")
    if args.port == "dome":
        missing = [o for o, v in (("--dome-radius", args.dome_radius), ("--glass-thickness", args.glass_thickness))
                   if v is None]
        if missing:
            raise InputError(f"{what}: give the dome's {' and '.join(missing)} in metres (e.g. --dome-radius "
                             "0.043552 --glass-thickness 0.00375), or an --intrinsics file with a dome")
        check_units("dome", radius=args.dome_radius, thickness=args.glass_thickness, centre=centre)
        from bubblebox_cal.geometry.housings.dome import DomePort

        return DomePort(centre or [0, 0, 0], args.dome_radius, args.glass_thickness, glass_index, water_index), assumed
    if centre is not None:
        raise InputError("--dome-centre is for --port dome")
    missing = [o for o, v in (("--distance", args.distance), ("--glass-thickness", args.glass_thickness)) if v is None]
    if missing:
        raise InputError(f"{what}: give the flat port's {' and '.join(missing)} in metres (e.g. --distance 0.02 "
                         "--glass-thickness 0.01), or an --intrinsics file with a flat port")
    check_units("flat", thickness=args.glass_thickness, distance=args.distance)
    from bubblebox_cal.geometry.housings.flat import FlatPort

    return FlatPort([0, 0, 1], args.distance, [(args.glass_thickness, glass_index)], water_index), assumed


def run(args) -> int:
    from pathlib import Path

    import numpy as np

    from bubblebox_cal import load_camera
    from bubblebox_cal.calibration.outputs import write_outputs
    from bubblebox_cal.calibration.session_views import views_from_session
    from bubblebox_cal.calibration.targets import load_target
    from bubblebox_cal.calibration.workflows import calibrate_housing
    from bubblebox_cal.cli.options import detection_kwargs, print_problem
    from bubblebox_cal.geometry.camera import Camera
    from bubblebox_core.progress import progress_bar

    board = load_target(args.target)
    cam = load_camera(args.intrinsics)
    h, assumed = nominal_housing(args, cam.housing, args.intrinsics)
    cam = Camera(cam.lens, h)
    det_path = Path(args.detections) if args.detections else Path(args.out) / "detections.json"
    names, views = views_from_session(args.session, board, progress=not (args.json or args.no_progress),
                                      out=det_path, report=print_problem, **detection_kwargs(args))
    name = args.camera or names[0]
    views = [v for v in views if v.camera == name]
    bar = progress_bar(None, f"housing {name}: solve", "evaluations", disable=args.json or args.no_progress)
    try:
        estimate = args.estimate + (",intrinsics" if args.estimate_intrinsics else "")
        rep = calibrate_housing(cam, views, estimate=estimate, fix=args.fix, loss=args.loss, progress=bar)
    finally:
        bar.close()
    from bubblebox_cal.calibration.board_detection import Detections
    from bubblebox_core.html_report import file_input

    det = Detections.load(det_path)
    labels = {(c, int(f)): f"{c}/{f} ({r.get('file')})" for c in det.camera_names for f, r in det.results(c).items()}
    inputs = [file_input(s, "session") for s in args.session]
    doc = write_outputs(rep, args.out, inputs=inputs + [file_input(args.target, "target"),
                                                        file_input(args.intrinsics, "intrinsics")],
                        extra={"detections": str(det_path), "assumed": assumed}, labels=labels)
    h = rep.result.cameras[name].housing
    lines = [f"housing ({args.port}) of {name}: RMS {doc['rms_px']:.3f} px (residual length) over {len(views)} "
             f"views -> {args.out}"]
    lines += parameter_lines(doc)
    if args.port == "flat":
        lines.append(f"  normal {np.round(h.normal, 6).tolist()}, distance {h.distance * 1e3:.3f} mm")
    else:
        lines.append(f"  dome centre {np.round(np.asarray(h.centre) * 1e3, 4).tolist()} mm")
    if assumed:
        lines.append(f"  assumed: {', '.join(assumed)}")
    if doc.get("trust"):
        lines.append(f"  trust: {doc['trust']}")
    lines.append(f"  verdict: {doc['verdict']}")
    lines += [f"  {f}" for f in doc.get("finding_lines", [])]
    lines += [f"  warning: {w}" for w in doc.get("warnings", [])]
    lines.append(f"  detections: {det_path}")
    emit(args, doc, "\n".join(lines))
    return 1 if doc["verdict"] == "FAIL" else 0
