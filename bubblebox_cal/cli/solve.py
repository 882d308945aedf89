"""`bubblebox-cal solve CORRESPONDENCES.json --estimate housing,pose --out DIR`."""
from __future__ import annotations

from bubblebox_cal.cli.selection import add_selection_arguments, parameter_lines, ties_of
from bubblebox_core.cli import emit

HELP = "calibrate from a correspondence file (2D pixels + 3D target points, any target)"
DESCRIPTION = """Adjust what --estimate names, minus what --fix names, from per-image 2D-3D correspondences
(docs/calibration.md). Both take groups and parameter names exactly as result.json names them:
  intrinsics | focal | principal_point | distortion   lens parameters of every camera
  housing     each housing's default free parameters (flat: normal_a, normal_b, distance; dome: centre)
  pose        rig_from_camera of every camera but the first (the rig frame)
  lens[cam0].fx  housing[cam0].thickness_0  housing[*].distance  camera_pose[cam1]  interface[cam0+cam1].distance
--tie cam0,cam1 makes the cameras share one flat interface (one plane in the rig frame, estimated once).
Target poses are always estimated. Writes cam<k>.yaml (calibmar), cam<k>.camera.json and result.json
(absolute parameter values with their start and standard deviation, rig_from_target of every frame)."""


def add_arguments(p):
    p.add_argument("correspondences", help="correspondence JSON file")
    add_selection_arguments(p, default="housing,pose")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG residual plots")


def run(args) -> int:
    from bubblebox_cal.calibration.correspondences import correspondence_labels, load_correspondences
    from bubblebox_cal.calibration.outputs import write_outputs
    from bubblebox_cal.calibration.workflows import solve_correspondences

    cameras, views = load_correspondences(args.correspondences)
    rep = solve_correspondences(cameras, views, args.estimate, args.fix, ties=ties_of(args), loss=args.loss)
    from bubblebox_core.html_report import file_input

    doc = write_outputs(rep, args.out, plots=not args.no_plots,
                        inputs=[file_input(args.correspondences, "correspondences")],
                        labels=correspondence_labels(args.correspondences))
    lines = [f"solve: RMS {doc['rms_px']:.4f} px (residual length) over {len(views)} images -> {args.out}"]
    lines += parameter_lines(doc)
    lines.append(f"  verdict: {doc['verdict']}")
    lines += [f"  {f}" for f in doc.get("finding_lines", [])]
    lines += [f"  warning: {w}" for w in doc.get("warnings", [])]
    emit(args, doc, "\n".join(lines))
    return 1 if doc["verdict"] == "FAIL" else 0
