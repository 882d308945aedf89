"""Write a calibration run into its output folder: cam<k>.yaml (calibmar), cam<k>.camera.json, result.json,
residual plots. All files atomic."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bubblebox_cal.calibration.workflows import CalibrationReport
from bubblebox_cal.geometry import poses
from bubblebox_cal.io.camera_files import save_camera
from bubblebox_core.atomic import atomic_write_bytes, atomic_write_json


def write_outputs(report: CalibrationReport, out_dir, *, plots: bool = True, extra: dict | None = None) -> dict:
    """Returns the result document (also written as result.json)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = report.to_json()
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
    return doc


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
        axes[1].hist(np.linalg.norm(res[ok], axis=1), bins=50, color="tab:blue")
        axes[1].set_xlabel("reprojection error (px)")
        axes[1].set_ylabel("corners")
        axes[1].set_title(f"{k}: RMS {np.sqrt(np.mean(np.sum(res[ok] ** 2, 1))):.3f} px")
        uv = (report.observed or {}).get(k)
        if uv is not None:
            s = 50.0
            axes[0].quiver(uv[ok, 0], uv[ok, 1], s * res[ok, 0], -s * res[ok, 1], angles="xy",
                           scale_units="xy", scale=1, width=0.002)
        axes[0].set_xlim(0, cam.width)
        axes[0].set_ylim(cam.height, 0)
        axes[0].set_aspect("equal")
        axes[0].set_title(f"{k}: residual vectors x50")
        buf = io.BytesIO()
        fig.tight_layout()
        fig.savefig(buf, format="png", dpi=90)
        plt.close(fig)
        atomic_write_bytes(out / f"residuals_{k}.png", buf.getvalue())
        written.append(f"residuals_{k}.png")
    return written

