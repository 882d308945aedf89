"""`bubblebox-cal solve CORRESPONDENCES.json --estimate housing,pose --out DIR`."""
from __future__ import annotations

from bubblebox_core.cli import emit

HELP = "calibrate from a correspondence file (2D pixels + 3D target points, any target)"
DESCRIPTION = """Adjust what --estimate names from per-image 2D-3D correspondences (docs/calibration.md):
  intrinsics  the lens parameters of every camera
  housing     flat port normal + distance, or dome centre
  pose        rig_from_camera of every camera but the first (the rig frame)
Target poses are always estimated. Writes cam<k>.yaml (calibmar), cam<k>.camera.json and result.json."""


def add_arguments(p):
    p.add_argument("correspondences", help="correspondence JSON file")
    p.add_argument("--estimate", default="housing,pose", help="comma list of intrinsics,housing,pose")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG residual plots")


def run(args) -> int:
    from bubblebox_cal.calibration.correspondences import correspondence_labels, load_correspondences
    from bubblebox_cal.calibration.outputs import write_outputs
    from bubblebox_cal.calibration.workflows import solve_correspondences

    estimate = [e.strip() for e in args.estimate.split(",") if e.strip()]
    cameras, views = load_correspondences(args.correspondences)
    rep = solve_correspondences(cameras, views, estimate)
    from bubblebox_core.html_report import file_input

    doc = write_outputs(rep, args.out, plots=not args.no_plots,
                        inputs=[file_input(args.correspondences, "correspondences")],
                        labels=correspondence_labels(args.correspondences))
    lines = [f"solve: RMS {doc['rms_px']:.4f} px (residual length) over {len(views)} images -> {args.out}"]
    for n, p in doc["parameters"].items():
        lines.append(f"  {n:40s} {p['value']: .6g} ± {p['std']:.2g}")
    lines.append(f"  verdict: {doc['verdict']}")
    lines += [f"  {f}" for f in doc.get("finding_lines", [])]
    lines += [f"  warning: {w}" for w in doc.get("warnings", [])]
    emit(args, doc, "\n".join(lines))
    return 1 if doc["verdict"] == "FAIL" else 0
