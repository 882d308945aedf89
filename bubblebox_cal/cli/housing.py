"""`bubblebox-cal housing SESSION --target SPEC --intrinsics CAM --port flat|dome --out DIR`."""
from __future__ import annotations

from bubblebox_cal.cli.selection import add_selection_arguments, parameter_lines
from bubblebox_core.arg_types import nonneg_float, number_in, positive_float
from bubblebox_core.cli import emit

HELP = "calibrate a camera's housing (flat-port normal + distance, or dome centre) from underwater views"
DESCRIPTION = """Housing calibration (the calibmar workflow): the in-air lens is given (--intrinsics, a camera file),
the housing is estimated from underwater views of the board through the full refractive model. Starting values:
the housing in the --intrinsics file if it has one of the --port kind, else the nominal sizes below. What is
estimated: --estimate minus --fix, groups or result.json names (default `housing`: flat normal + distance, or
the dome centre; e.g. `--estimate housing,housing[cam0].thickness_0 --fix housing[cam0].distance` for a tank
wall). Indices are always held fixed. Writes cam0.yaml (calibmar), cam0.camera.json, result.json, residuals PNG.
Also fits the best perspective model to the same detections and says which to trust."""


def add_arguments(p):
    p.add_argument("session", nargs="+", help="session folder, or a folder of images")
    p.add_argument("--target", required=True, help="board spec, e.g. charuco:10x7:0.030:0.022:DICT_5X5_100")
    p.add_argument("--intrinsics", required=True, help="camera file with the in-air lens (and nominal housing)")
    p.add_argument("--port", choices=("flat", "dome"), required=True)
    p.add_argument("--camera", default=None, help="session camera to use (default: the first)")
    p.add_argument("--distance", type=positive_float, default=0.02, help="flat: nominal port distance, m (0.02)")
    p.add_argument("--glass-thickness", type=nonneg_float, default=0.01, help="glass thickness, m (0.01)")
    p.add_argument("--glass-index", type=number_in(float, 1, 3), default=1.49, help="glass refractive index (1.49)")
    p.add_argument("--water-index", type=number_in(float, 1, 2), default=1.333, help="water refractive index (1.333)")
    p.add_argument("--dome-radius", type=positive_float, default=0.05, help="dome: inner radius, m (0.05)")
    p.add_argument("--estimate-intrinsics", action="store_true", help="estimate the lens jointly (= adding "
                   "`intrinsics` to --estimate)")
    add_selection_arguments(p, default="housing", ties=False)
    p.add_argument("--out", required=True, help="output folder")


def run(args) -> int:
    import numpy as np

    from bubblebox_cal import load_camera
    from bubblebox_cal.calibration.outputs import write_outputs
    from bubblebox_cal.calibration.session_views import views_from_session
    from bubblebox_cal.calibration.targets import load_target
    from bubblebox_cal.calibration.workflows import calibrate_housing
    from bubblebox_cal.geometry.camera import Camera

    board = load_target(args.target)
    cam = load_camera(args.intrinsics)
    if cam.housing is None or cam.housing.kind != args.port:
        if args.port == "flat":
            from bubblebox_cal.geometry.housings.flat import FlatPort

            h = FlatPort([0, 0, 1], args.distance, [(args.glass_thickness, args.glass_index)], args.water_index)
        else:
            from bubblebox_cal.geometry.housings.dome import DomePort

            h = DomePort([0, 0, 0], args.dome_radius, args.glass_thickness, args.glass_index, args.water_index)
        cam = Camera(cam.lens, h)
    names, views = views_from_session(args.session, board, progress=not args.json)
    name = args.camera or names[0]
    views = [v for v in views if v.camera == name]
    estimate = args.estimate + (",intrinsics" if args.estimate_intrinsics else "")
    rep = calibrate_housing(cam, views, estimate=estimate, fix=args.fix, loss=args.loss)
    from bubblebox_core.html_report import file_input

    inputs = [file_input(s, "session") for s in args.session]
    doc = write_outputs(rep, args.out, inputs=inputs + [file_input(args.target, "target"),
                                                        file_input(args.intrinsics, "intrinsics")])
    h = rep.result.cameras[name].housing
    lines = [f"housing ({args.port}) of {name}: RMS {doc['rms_px']:.3f} px over {len(views)} views -> {args.out}"]
    lines += parameter_lines(doc)
    if args.port == "flat":
        lines.append(f"  normal {np.round(h.normal, 6).tolist()}, distance {h.distance * 1e3:.3f} mm")
    else:
        lines.append(f"  dome centre {np.round(np.asarray(h.centre) * 1e3, 4).tolist()} mm")
    if rep.trust:
        lines.append(f"  trust: {rep.trust}")
    lines += [f"  warning: {w}" for w in doc.get("warnings", [])]
    emit(args, doc, "\n".join(lines))
    return 0
