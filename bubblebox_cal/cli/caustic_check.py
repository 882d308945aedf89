"""`bubblebox-cal caustic-check CAMERA --range NEAR:FAR`: perspective or refractive? (docs/caustic-check.md)"""
from __future__ import annotations

import math

from bubblebox_core.arg_types import number_in, positive_float
from bubblebox_core.cli import emit
from bubblebox_core.errors import InputError

HELP = "is this housing's caustic small enough for a perspective model? (verdict, heat map)"
DESCRIPTION = """\
Caustic-size check (Bubble Box paper §2.2.2): computes the caustic of a refractive camera over the image,
fits the best perspective model (pinhole + OpenCV distortion + a shifted, rotated centre) to its rays over
the working range and reports the worst/RMS reprojection error (px), the 3D error (mm), the volume error of
a 5 mm bubble, the effect of deploying the tank calibration at depth, and a verdict:
  perspective-ok       the worst reprojection error is <= --threshold-px everywhere in the image and range
  refractive-required  otherwise: model the housing's refraction

CAMERA: a bubblebox camera file (*.camera.json), a calibmar calibration.yaml, or a built-in camera
default:flatport, default:dome, default:gopro.
The working range is camera-frame depth z (m), e.g. 0.110:0.306 for the Bubble Box corridor.

Exit codes: 0 the check ran (whatever the verdict: the verdict is information, read it from the output or
--json), 2 bad input (unreadable camera file, bad range, ...).
"""


def add_arguments(p):
    p.add_argument("camera", metavar="CAMERA", help="camera file, calibmar calibration.yaml, or default:NAME")
    p.add_argument("--range", dest="range", required=True, metavar="NEAR:FAR",
                   help="working range: camera-frame depths in metres, e.g. 0.05:0.30")
    p.add_argument("--threshold-px", type=positive_float, default=None,
                   help="verdict threshold on the worst reprojection error, px (default 0.2)")
    p.add_argument("--model", default="OPENCV", choices=["PINHOLE", "RADIAL", "OPENCV", "FULL_OPENCV"],
                   help="perspective lens model fitted (default OPENCV)")
    p.add_argument("--grid", type=number_in(int, 5, 1000), default=31, help="pixel grid points along the longer image side (31)")
    p.add_argument("--depths", type=number_in(int, 2, 1000), default=7, help="depths sampled over the range (7)")
    p.add_argument("--bubble-diameter", type=positive_float, default=0.005, help="bubble diameter, m (0.005)")
    p.add_argument("--bubble-depth", type=positive_float, default=None,
                   help="bubble depth z, m (default: the middle of the range, i.e. of the corridor)")
    p.add_argument("--deploy-water", default="none", metavar="T:S:DEPTH",
                   help="also show the effect of using the camera in other water: °C:PSU:metres, e.g. 3:35:1500, "
                        "or 'deep-sea' (= 3:35:1500). Default 'none': the camera's own water (its housing's outer "
                        "index: the tank or session water it was calibrated in)")
    p.add_argument("--roi", metavar="U0:V0:U1:V1", default=None,
                   help="check only this pixel box (e.g. the bubble region of interest); default the whole image")
    p.add_argument("--plot", metavar="PNG", help="write the error heat maps and the caustic to this PNG")
    p.add_argument("--export-perspective", metavar="FILE",
                   help="write the fitted perspective camera (its pose: the virtual centre in the camera frame) "
                        "to FILE: .cameramodel mrcal, .yaml/.yml/.xml OpenCV, .json bubblebox; refused when the "
                        "verdict is refractive-required unless --approximate")
    p.add_argument("--export-format", choices=("bubblebox", "calibmar", "opencv", "mrcal"),
                   help="format of --export-perspective (default: by suffix)")
    p.add_argument("--approximate", action="store_true",
                   help="with --export-perspective: write it even if it fails the threshold")


def parse_range(text: str) -> tuple[float, float]:
    """'NEAR:FAR' in metres -> (near, far); InputError naming the problem."""
    parts = str(text).split(":")
    if len(parts) != 2:
        raise InputError(f"--range {text!r}: expected NEAR:FAR in metres, e.g. 0.05:0.30")
    try:
        near, far = float(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(f"--range {text!r}: NEAR and FAR must be numbers (metres), e.g. 0.05:0.30") from None
    if not (math.isfinite(near) and math.isfinite(far)) or near <= 0:
        raise InputError(f"--range {text!r}: NEAR must be a positive distance in metres")
    if far <= near:
        raise InputError(f"--range {text!r}: NEAR must be smaller than FAR (did you mean {parts[1]}:{parts[0]}?)")
    return near, far


def parse_roi(text):
    """'U0:V0:U1:V1' px -> tuple, or None."""
    if text is None:
        return None
    parts = str(text).split(":")
    try:
        if len(parts) != 4:
            raise ValueError
        return tuple(float(x) for x in parts)
    except ValueError:
        raise InputError(f"--roi {text!r}: expected U0:V0:U1:V1 in pixels, e.g. 320:180:960:540") from None


DEEP_SEA = "3:35:1500"  # °C:PSU:m, the Bubble Box's design deployment


def parse_water(text: str):
    """'T:S:DEPTH' -> WaterConditions, or None for 'none'."""
    if str(text).lower() == "none":
        return None
    if str(text).lower() in ("deep-sea", "deepsea"):
        text = DEEP_SEA
    from bubblebox_cal.geometry.water import WaterConditions, WaterError

    parts = str(text).split(":")
    try:
        if len(parts) != 3:
            raise ValueError
        t, s, z = (float(x) for x in parts)
    except ValueError:
        raise InputError(f"--deploy-water {text!r}: expected TEMPERATURE_C:SALINITY_PSU:DEPTH_M, e.g. 3:35:1500, "
                         "or 'none'") from None
    try:
        w = WaterConditions(t, s, z)
        w.refractive_index()
    except WaterError as e:
        raise InputError(f"--deploy-water {text!r}: {e}") from None
    return w


def load_camera_arg(spec: str):
    """CAMERA argument -> (Camera, label). default:NAME or a file path; InputError on failure."""
    if spec.startswith("default:"):
        from bubblebox_cal.simulation.default_cameras import DEFAULT_CAMERAS, default_camera

        name = spec.split(":", 1)[1]
        if name not in DEFAULT_CAMERAS:
            raise InputError(f"camera {spec!r}: no such built-in camera; use one of "
                             f"{', '.join('default:' + k for k in DEFAULT_CAMERAS)}")
        return default_camera(name), spec
    from bubblebox_cal import load_camera

    return load_camera(spec), spec


def describe_housing(camera) -> str:
    if camera.housing is None:
        return "no housing (single-viewpoint camera)"
    return camera.housing.describe()


def report_text(label: str, camera, r, deploy=None) -> str:
    """Human-readable summary of a CausticCheck."""
    c = r.caustic
    v = r.fit.virtual_centre * 1e3
    lines = [
        f"caustic check: {label} ({camera.width} x {camera.height} px"
        + (", region u {:g}...{:g}, v {:g}...{:g} px".format(r.image_box[0], r.image_box[2], r.image_box[1],
                                                            r.image_box[3])
           if tuple(r.image_box) != (0.0, 0.0, camera.width - 1.0, camera.height - 1.0) else "") + ")",
        f"  housing: {describe_housing(camera)}",
        f"  working range: z = {r.z_range[0]:.3f} ... {r.z_range[1]:.3f} m, {r.samples} samples"
        + (f" ({r.skipped_samples} inside the housing or without a ray, skipped)" if r.skipped_samples else ""),
        f"  caustic: axial extent {c.axial_extent_m * 1e3:.4g} mm, radial extent {c.radial_extent_m * 1e3:.4g} mm"
        f" (rays' RMS distance from the axis {c.axis_rms_m * 1e6:.3f} µm)",
        f"  best perspective model: {r.model}, virtual centre at ({v[0]:.3f}, {v[1]:.3f}, {v[2]:.3f}) mm",
        f"    reprojection error: max {r.max_reprojection_error_px:.4g} px, RMS {r.rms_reprojection_error_px:.4g} px",
        f"    3D error: max {r.max_3d_error_m * 1e3:.4g} mm, RMS {r.rms_3d_error_m * 1e3:.4g} mm",
        f"    {r.bubble_diameter_m * 1e3:g} mm bubble at z = {r.bubble_depth_m:.3f} m: volume error up to "
        f"{r.bubble_volume_error_max * 100:.3g} % over the image ({r.bubble_volume_error_centre * 100:+.3g} % at the "
        "centre)",
    ]
    if r.invalid_samples:
        lines.append(f"    {r.invalid_samples} samples the perspective model cannot image at all")
    w = r.water
    if w is not None:
        where = (f"{deploy.depth_m:g} m, {deploy.temperature_c:g} °C, {deploy.salinity_psu:g} PSU"
                 if deploy is not None else "deployment")
        lines += [
            f"  water: calibrated in n = {w['n_calibration']:.5f}, used at {where} (n = {w['n_deployment']:.5f}):",
            f"    keeping the refractive calibration: max {w['refractive_max_px']:.3g} px, "
            f"RMS {w['refractive_rms_px']:.3g} px, 3D max {w['refractive_max_3d_m'] * 1e3:.3g} mm "
            "(update the water index at deployment)",
            f"    keeping the perspective calibration: max {w['perspective_max_px']:.3g} px, "
            f"RMS {w['perspective_rms_px']:.3g} px, 3D max {w['perspective_max_3d_m'] * 1e3:.3g} mm",
        ]
    if r.water is None and camera.housing is not None:
        n_own = getattr(camera.housing, "outer_index", None)
        lines.append(f"  water: the camera's own (n = {n_own:.5f}, from its housing); --deploy-water T:S:DEPTH "
                     "(e.g. deep-sea) shows the effect of other water" if n_own else "  water: the camera's own")
    lines += [f"  note: {n}" for n in r.notes]
    rel = "<=" if r.max_reprojection_error_px <= r.threshold_px else ">"
    lines.append(f"verdict: {r.verdict.upper()} (worst {r.max_reprojection_error_px:.3g} px {rel} threshold "
                 f"{r.threshold_px:g} px)")
    return "\n".join(lines)


def run_check(camera, z_range, *, threshold_px=None, model="OPENCV", grid=31, depths=7, bubble_diameter=0.005,
              bubble_depth=None, deploy=None, roi=None):
    """The check as the CLI and the demo run it; InputError on values the check rejects."""
    from bubblebox_cal.analysis import caustic

    if threshold_px is None:
        threshold_px = caustic.DEFAULT_THRESHOLD_PX
    if not (math.isfinite(threshold_px) and threshold_px > 0):
        raise InputError(f"--threshold-px {threshold_px}: must be a positive number of pixels")
    if grid < 5 or depths < 2:
        raise InputError(f"--grid {grid} / --depths {depths}: need at least 5 grid points and 2 depths")
    if not bubble_diameter > 0:
        raise InputError(f"--bubble-diameter {bubble_diameter}: must be > 0 (metres)")
    n_deploy = None
    if deploy is not None and camera.housing is not None:
        n_deploy = deploy.refractive_index()
    try:
        r = caustic.check(camera, z_range, threshold_px=threshold_px, model=model, n=grid, n_depths=depths,
                          bubble_depth=bubble_depth, bubble_diameter=bubble_diameter, deploy_index=n_deploy,
                          roi=roi)
    except InputError as e:
        raise InputError(f"--roi: {e}" if str(e).startswith("region of interest") else str(e)) from None
    if camera.housing is None:
        no_housing_verdict(camera, r)
    return r


def no_housing_verdict(camera, r) -> None:
    """A camera without a housing has one viewpoint: it is perspective by construction, whatever the fit says.
    A fit that misses is the lens model's fault (absurd or folding distortion, a model the fitted family cannot
    hold), never refraction: the verdict stays perspective-ok and the notes say what is wrong with the lens."""
    from bubblebox_cal.analysis.caustic import PERSPECTIVE_OK
    from bubblebox_cal.calibration.diagnostics import lens_model_problems

    r.notes.append("no housing: a single-viewpoint camera is perspective by construction (no caustic); the "
                   "verdict is perspective-ok whatever the lens")
    problems = lens_model_problems(camera.lens)
    if problems:
        r.notes.append(f"the lens model ({camera.lens.name}) is degenerate: " + "; ".join(p for _, p in problems)
                       + " — recalibrate it (`bubblebox-cal intrinsics`, which refuses such models in favour of a "
                       "smaller one)")
    if r.verdict != PERSPECTIVE_OK:
        r.notes.append(f"the fitted {r.model} model misses this lens model by up to {r.max_reprojection_error_px:.3g}"
                       f" px: that is the lens model (try --model FULL_OPENCV, or recalibrate the lens), not "
                       "refraction")
        r.verdict = PERSPECTIVE_OK


def export_perspective(args, label, camera, r) -> dict:
    """Write the check's perspective fit to --export-perspective; InputError (nothing written) when it fails the
    threshold without --approximate."""
    from bubblebox_cal.bundle.exports import CameraExport, approximation_figures
    from bubblebox_cal.geometry.camera import Camera
    from bubblebox_cal.io.camera_files import write_camera_file, write_format_for
    from bubblebox_core import __version__

    fmt = write_format_for(args.export_perspective, args.export_format)
    fig = approximation_figures(camera, r)
    text = CameraExport(label, Camera(r.fit.lens), r.fit.virtual_from_camera, False, fig).describe()
    if r.verdict != "perspective-ok" and not args.approximate:
        raise InputError(f"--export-perspective {args.export_perspective}: not written, the perspective model fails "
                         f"the threshold ({text}); pass --approximate to write it anyway")
    header = [f"perspective approximation written by bubblebox {__version__} caustic-check", text,
              "pose: camera_from_ref = virtual_from_camera (ref = the physical camera's frame)"]
    notes = write_camera_file(args.export_perspective, Camera(r.fit.lens), fmt, r.fit.virtual_from_camera, header)
    return {"file": str(args.export_perspective), "format": fmt, "notes": notes, **fig}


def run(args) -> int:
    z_range = parse_range(args.range)
    deploy = parse_water(args.deploy_water)
    roi = parse_roi(args.roi)
    camera, label = load_camera_arg(args.camera)
    if args.export_perspective:
        from bubblebox_cal.io.camera_files import write_format_for
        from bubblebox_core.errors import require_mrcal

        if write_format_for(args.export_perspective, args.export_format) == "mrcal":
            require_mrcal("--export-perspective to a .cameramodel")
    r = run_check(camera, z_range, threshold_px=args.threshold_px, model=args.model, grid=args.grid,
                  depths=args.depths, bubble_diameter=args.bubble_diameter, bubble_depth=args.bubble_depth,
                  deploy=deploy, roi=roi)
    doc = {"camera": label, **r.to_dict()}
    if r.water is not None and deploy is not None:
        doc["water"]["deployment_conditions"] = deploy.to_dict()
    if args.plot:
        from bubblebox_cal.analysis.caustic_plot import plot_check

        try:
            plot_check(r, args.plot, title=label)
        except OSError as e:
            raise InputError(f"--plot {args.plot}: cannot write ({e.strerror})") from None
        doc["plot"] = str(args.plot)
    text = report_text(label, camera, r, deploy)
    if args.plot:
        text += f"\nheat map: {args.plot}"
    if args.export_perspective:
        doc["export"] = export_perspective(args, label, camera, r)
        text += f"\nperspective model: {args.export_perspective} ({doc['export']['format']})" + "".join(
            f"\nnote: {n}" for n in doc["export"]["notes"])
    emit(args, doc, text)
    return 0
