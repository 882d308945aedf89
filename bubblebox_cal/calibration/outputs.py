"""Write a calibration run into its output folder: cam<k>.yaml (calibmar), cam<k>.camera.json, result.json,
residual plots. All files atomic."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bubblebox_cal.calibration.diagnostics import diagnose_adjustment, verdict
from bubblebox_cal.calibration.workflows import CalibrationReport
from bubblebox_cal.geometry import poses
from bubblebox_cal.io.camera_files import save_camera
from bubblebox_core.atomic import atomic_write_bytes, atomic_write_json
from bubblebox_core.residuals import RMS_DEFINITION


def write_outputs(report: CalibrationReport, out_dir, *, plots: bool = True, extra: dict | None = None,
                  inputs=(), labels: dict | None = None) -> dict:
    """Returns the result document (also written as result.json; `report.html` beside it). `inputs`:
    [{kind, path, sha256}] shown in the report; `labels` {(camera, frame): image file} names the images in the
    findings."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = report.to_json()
    findings = diagnose_adjustment(report.result, labels=labels)
    doc["rms_definition"] = RMS_DEFINITION
    doc["verdict"] = verdict(findings)
    doc["findings"] = [f.to_dict() for f in findings]
    doc["finding_lines"] = [f.line() for f in findings]
    if doc["verdict"] != "OK" and doc.get("trust"):
        # "either" / "refractive" compare two fits; neither is to be trusted when the calibration is lost
        doc["trust"] = f"undecided: the calibration is {doc['verdict']} (see findings); was: {doc['trust']}"
    files, notes = [], []
    names = list(report.result.cameras)
    for i, (k, cam) in enumerate(report.result.cameras.items()):
        save_camera(cam, out / f"{k}.camera.json")
        files.append(f"{k}.camera.json")
        try:
            from bubblebox_cal.io.calibmar import write_calibmar

            ref = names[0]
            # calibmar stereo convention: the pose of this camera in the first camera's frame
            pose = None
            if i > 0:
                pose = poses.invert(report.result.rig_from_camera[ref]) @ report.result.rig_from_camera[k]
            write_calibmar(cam, out / f"{k}.yaml", pose)
            files.append(f"{k}.yaml")
        except ValueError as e:  # e.g. a multi-layer flat stack calibmar cannot represent
            notes.append(f"{k}.yaml not written: {e}")
    doc["files"] = files
    if notes:
        doc["warnings"] = list(doc.get("warnings", [])) + notes
    if extra:
        doc.update(extra)
    if plots:
        doc["plots"] = _residual_plots(report, out)
    atomic_write_json(out / "result.json", doc)
    doc["report"] = str(write_html_report(report, doc, out, inputs=inputs))
    return doc


def write_html_report(report: CalibrationReport, doc: dict, out: Path, inputs=()) -> Path:
    """`report.html` of a housing / stereo / solve run: RMS per camera, invalid projections, the perspective
    comparison and the trust recommendation, the triangulation uncertainty, the plots, warnings, next steps."""
    import sys

    from bubblebox_core.html_report import write_report

    r = report.result
    figures = [{"name": "reprojection RMS, residual length (all cameras)", "value": r.rms_px, "unit": "px"},
               {"name": "projections that failed", "value": r.n_invalid, "threshold": 0,
                "status": "OK" if r.n_invalid == 0 else "WARN",
                "reason": "" if r.n_invalid == 0 else "points the model cannot image: check the housing"}]
    for k, res in r.residuals.items():
        ok = np.all(np.isfinite(res), axis=1)
        figures.append({"name": "reprojection RMS", "camera": k, "unit": "px",
                        "value": float(np.sqrt(np.mean(np.sum(res[ok] ** 2, 1)))) if ok.any() else None})
    p = report.perspective or {}
    if p.get("rms_px") is not None:
        figures.append({"name": "perspective-only model RMS (same data)", "value": p["rms_px"], "unit": "px"})
    if report.trust:
        figures.append({"name": "model to trust", "value": report.trust})
    if report.triangulation_std_m is not None:
        figures.append({"name": "triangulation 1-sigma at the corridor centre", "unit": "mm",
                        "value": report.triangulation_std_m * 1e3})
    warn = list(doc.get("finding_lines", [])) + list(doc.get("warnings", []))
    if r.rank_deficient:
        warn.append("the problem is rank deficient: some parameters are not determined by these views")
    verdict = doc.get("verdict", "OK")
    if verdict == "OK" and warn:
        verdict = "WARN"
    nxt = {"housing": "calibrate the pair with `bubblebox-cal stereo` (or the whole rig with `solve`)",
           "stereo": "build and validate the bundle: `bubblebox-cal bundle import` / `validate`",
           "solve": "validate the bundle against a separate session: `bubblebox-cal validate`"}
    steps = ["look at the warnings first: each says what to change in the views"] if warn else []
    steps.append(nxt.get(report.kind, "validate the result against a separate session"))
    return write_report(out / "report.html", title=f"{report.kind} calibration", command=" ".join(sys.argv),
                        verdict=verdict, summary=f"{report.kind}: RMS {r.rms_px:.4g} px, solver {r.status}",
                        figures=figures, images=[out / f for f in doc.get("plots", [])], warnings=warn,
                        next_steps=steps, inputs=list(inputs),
                        tables=[("files", ["file"], [[f] for f in doc.get("files", [])])])


def _residual_plots(report: CalibrationReport, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import io

    import matplotlib.pyplot as plt

    written = []
    r = report.result
    for k, res in r.residuals.items():
        cam = r.cameras[k]
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
        ok = np.all(np.isfinite(res), axis=1)
        e = np.linalg.norm(res[ok], axis=1)
        # the range follows the bulk: one gross outlier must not squeeze every other corner into one bin
        top = max(min(float(e.max()), 3 * float(np.percentile(e, 99))) if e.size else 1.0, 1e-6)
        n_over = int(np.sum(e > top))
        axes[1].hist(np.minimum(e, top), bins=50, range=(0, top), color="tab:blue",
                     label=f"{n_over} corners beyond {top:.2g} px (last bin)" if n_over else None)
        if n_over:
            axes[1].legend(fontsize=8)
        axes[1].set_xlabel("reprojection error (px)")
        axes[1].set_ylabel("corners")
        axes[1].set_title(f"{k}: RMS {np.sqrt(np.mean(np.sum(res[ok] ** 2, 1))):.3f} px")
        uv = (report.observed or {}).get(k)
        # vectors drawn 5 % of the image width long at the 95th-percentile residual, so that they are visible
        s = 0.05 * cam.width / max(float(np.percentile(np.linalg.norm(res[ok], axis=1), 95)) if ok.any() else 1.0,
                                   1e-9)
        if uv is not None:
            # image axes point down (v grows downwards, ylim inverted): draw (du, dv) as they are
            axes[0].quiver(uv[ok, 0], uv[ok, 1], s * res[ok, 0], s * res[ok, 1], angles="xy",
                           scale_units="xy", scale=1, width=0.003, color="tab:blue")
        axes[0].set_xlim(0, cam.width)
        axes[0].set_ylim(cam.height, 0)
        axes[0].set_aspect("equal")
        axes[0].set_xlabel("u (px)")
        axes[0].set_ylabel("v (px)")
        axes[0].set_title(f"{k}: residual vectors (projected - observed) x{s:.0f}")
        buf = io.BytesIO()
        fig.tight_layout()
        fig.savefig(buf, format="png", dpi=90)
        plt.close(fig)
        atomic_write_bytes(out / f"residuals_{k}.png", buf.getvalue())
        written.append(f"residuals_{k}.png")
    return written

