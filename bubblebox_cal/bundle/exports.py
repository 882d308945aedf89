"""Exports of a bundle for the ecosystem: calibmar `calibration.yaml`, OpenCV FileStorage YAML, mrcal
`.cameramodel` (docs/bundle-format.md, "Exports").

Each camera is written exactly where the format can hold it (calibmar: no housing, a single-layer flat port or a
dome; OpenCV and mrcal: no housing). Otherwise its best perspective approximation over the working range is
written: the caustic check's fit (`analysis.caustic`: pinhole + distortion with a shifted, rotated virtual
centre), posed at that virtual centre in the rig, with its error figures in the file header. A camera whose
approximation fails the caustic-check threshold is refused unless `approximate=True`. Nothing is written when
any camera is refused.

Every file starts with the provenance: bundle id, content SHA-256, verdict, software version, and the bundle's
world frame (`world_from_rig`, +z up): as matrices in OpenCV's files (`world_from_rig` in each camera's,
`world_from_camera1` in each stereo file), as a header comment in calibmar's and mrcal's (their reference
frames are fixed by their own conventions: the first camera, the rig).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from bubblebox_cal.analysis import caustic
from bubblebox_cal.bundle.errors import BundleError
from bubblebox_cal.bundle.format import rig_of
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.geometry.poses import invert
from bubblebox_cal.io.calibmar import calibmar_holds, calibmar_text
from bubblebox_cal.io.mrcal import MrcalIOError, format_cameramodel
from bubblebox_cal.io.opencv import OpenCVIOError, write_opencv_camera, write_opencv_stereo
from bubblebox_core import __version__
from bubblebox_core.atomic import atomic_write_text
from bubblebox_core.errors import require_mrcal

FORMATS = ("calibmar", "opencv", "mrcal")
# camera-frame depths (m) of the Bubble Box corridor: the inner face of the front wall to the back plate
DEFAULT_RANGE_M = (0.110, 0.306)


@dataclasses.dataclass
class CameraExport:
    """One camera as written: `camera` (lens, housing or none) at `rig_from_camera` (4x4, metres)."""
    name: str
    camera: object
    rig_from_camera: np.ndarray
    exact: bool
    approximation: dict | None = None  # the caustic check's figures when not exact

    def describe(self) -> str:
        if self.exact:
            return f"camera {self.name}: exact"
        a = self.approximation
        return (f"camera {self.name}: perspective approximation ({a['model']}) of its {a['housing']} over "
                f"z = {a['range_m'][0]:.3f}...{a['range_m'][1]:.3f} m: reprojection error max "
                f"{a['max_reprojection_error_px']:.3g} px, RMS {a['rms_reprojection_error_px']:.3g} px; 3D error max "
                f"{a['max_3d_error_m'] * 1e3:.3g} mm, RMS {a['rms_3d_error_m'] * 1e3:.3g} mm; caustic check "
                f"{a['verdict']} (threshold {a['threshold_px']:g} px); virtual centre "
                f"{np.round(np.asarray(a['virtual_centre_m']) * 1e3, 3).tolist()} mm in the camera frame")


@dataclasses.dataclass
class ExportResult:
    format: str
    files: list
    cameras: list
    provenance: dict
    warnings: list

    def to_dict(self) -> dict:
        return {"format": self.format, "files": [str(f) for f in self.files], "provenance": self.provenance,
                "warnings": list(self.warnings),
                "cameras": {c.name: {"exact": c.exact, "approximation": c.approximation} for c in self.cameras}}


def provenance_of(doc: dict) -> dict:
    """What an export says about its source: bundle id, content SHA-256, verdict, the exporting software."""
    world = doc.get("world") or {}
    return {"bundle_id": doc["bundle_id"], "sha256": doc["checksum"]["sha256"],
            "verdict": doc["validation"]["verdict"], "software": f"bubblebox {__version__}",
            "world_from_rig": world.get("world_from_rig"), "world_source": world.get("source", "unknown")}


def world_line(prov: dict) -> str:
    """The world frame as one comment line (row-major 4x4, metres), or why there is none."""
    T = prov.get("world_from_rig")
    if T is None:
        return "world frame: none recorded in the bundle"
    flat = ", ".join(repr(float(v)) for row in T for v in row)
    return (f"world frame ({prov['world_source']}, +z up): x_world = world_from_rig x_rig, world_from_rig "
            f"(4x4 row-major, m) = [{flat}]")


def header_lines(prov: dict, fmt: str, cam: CameraExport | None = None, extra=()) -> list[str]:
    lines = [f"exported by {prov['software']} (bundle export --format {fmt}) from bundle {prov['bundle_id']}",
             f"bundle content sha256 {prov['sha256']}, verdict {prov['verdict']}"]
    if prov["verdict"] == "NOT_VALIDATED":
        lines.append("WARNING: this bundle was never validated against a session (bubblebox-cal validate)")
    lines.append(world_line(prov))
    if cam is not None:
        lines.append(cam.describe())
    return lines + list(extra)


def _holds(fmt: str, camera) -> bool:
    if fmt == "calibmar":
        return calibmar_holds(camera)
    if camera.housing is not None:
        return False
    if fmt == "opencv":
        return isinstance(camera.lens, LensModel)
    return not (isinstance(camera.lens, LensModel) and camera.lens.is_fisheye)  # mrcal: no Kannala-Brandt


def perspective_approximation(camera, z_range=DEFAULT_RANGE_M, threshold_px: float | None = None,
                              model: str = "OPENCV"):
    """(perspective Camera, virtual_from_camera 4x4, figures dict) from the caustic check of `camera` over
    camera-frame depths `z_range` (m)."""
    if threshold_px is None:
        threshold_px = caustic.DEFAULT_THRESHOLD_PX
    r = caustic.check(camera, z_range, threshold_px=threshold_px, model=model)
    return Camera(r.fit.lens), np.array(r.fit.virtual_from_camera, float), approximation_figures(camera, r)


def approximation_figures(camera, r) -> dict:
    """The figures of a perspective approximation from its caustic check `r` (lengths m, errors px)."""
    h = camera.housing
    what = "lens" if h is None else (f"{h.kind} port" + (f" ({len(h.layers)} layers)" if getattr(h, "layers", None)
                                                         and len(h.layers) > 1 else ""))
    fig = {"model": r.model, "housing": what, "range_m": [float(v) for v in r.z_range], "verdict": r.verdict,
           "threshold_px": r.threshold_px, "max_reprojection_error_px": r.max_reprojection_error_px,
           "rms_reprojection_error_px": r.rms_reprojection_error_px, "max_3d_error_m": r.max_3d_error_m,
           "rms_3d_error_m": r.rms_3d_error_m, "invalid_samples": r.invalid_samples,
           "virtual_centre_m": r.fit.virtual_centre.tolist()}
    return fig


def plan_export(rig, fmt: str, *, z_range=DEFAULT_RANGE_M, threshold_px: float | None = None,
                approximate: bool = False, model: str = "OPENCV") -> list[CameraExport]:
    """What each camera becomes in `fmt`; BundleError (nothing written) for a camera that fails the threshold
    without `approximate`."""
    out, refused = [], []
    for name, cam in rig.cameras.items():
        T = rig.rig_from_camera[name]
        if _holds(fmt, cam):
            out.append(CameraExport(name, cam, T, True))
            continue
        try:
            pcam, virtual_from_camera, fig = perspective_approximation(cam, z_range, threshold_px, model)
        except ValueError as e:
            raise BundleError(f"camera {name}: no perspective approximation over z = {z_range[0]}...{z_range[1]} "
                              f"m ({e}); give --range NEAR:FAR (camera-frame depths, m)") from None
        ce = CameraExport(name, pcam, T @ invert(virtual_from_camera), False, fig)
        if fig["verdict"] != "perspective-ok" and not approximate:
            refused.append(ce)
        out.append(ce)
    if refused:
        raise BundleError(
            f"{fmt} cannot hold the refraction of {', '.join(c.name for c in refused)}, and the best perspective "
            f"approximation fails the caustic-check threshold: " + "; ".join(c.describe() for c in refused)
            + ". Pass --approximate to export it anyway, export --format calibmar where it holds the housing, "
            "or keep the refractive bundle")
    return out


def export_calibmar(plan, prov, out_dir, target: str | None = None, rms: dict | None = None) -> list[Path]:
    """`calibration.yaml` for one camera; for a rig `<name>/calibration_stereo.yaml` per camera, each with its
    pose in the first camera's frame (`cam_to_world_*`, identity for the first), as calibmar's stereo
    calibration writes them."""
    out = Path(out_dir)
    first = plan[0].rig_from_camera
    texts = []
    for c in plan:
        if len(plan) == 1:
            path, pose = out / "calibration.yaml", None
        else:
            path = out / c.name / "calibration_stereo.yaml"
            pose = np.eye(4) if c is plan[0] else invert(first) @ c.rig_from_camera
        r = (rms or {}).get(c.name) if c.exact else None
        texts.append((path, calibmar_text(c.camera, str(path), pose, header=header_lines(prov, "calibmar", c),
                                          target=target, overall_rms=None if r is None else
                                          f"{r!r} (px; bubblebox validation: reprojection RMS on the validation "
                                          "session)")))
    return _write_texts(texts)


def export_opencv(plan, prov, out_dir) -> list[Path]:
    """`<name>.yaml` per camera (camera_matrix, distortion_coefficients, and its pose R, T: x_camera = R x_rig +
    T); `stereo.yaml` for two cameras, `stereo_<a>_<b>.yaml` for every pair of more: K1 D1 K2 D2 R T E F with
    x2 = R x1 + T (camera2_from_camera1, metres) as cv2.stereoCalibrate returns them, and R1 R2 P1 P2 Q as
    cv2.stereoRectify returns them where rectification means something."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    W = None if prov.get("world_from_rig") is None else np.asarray(prov["world_from_rig"], float)
    try:
        for c in plan:
            files.append(Path(write_opencv_camera(out / f"{c.name}.yaml", c.camera.lens, invert(c.rig_from_camera),
                                                  comments=header_lines(prov, "opencv", c, [
                                                      "R, T: the camera's pose, x_camera = R x_rig + T (m)"]),
                                                  extra=[] if W is None else [("world_from_rig", W)])))
        pairs = [(a, b) for i, a in enumerate(plan) for b in plan[i + 1:]]
        for a, b in pairs:
            name = "stereo.yaml" if len(plan) == 2 else f"stereo_{a.name}_{b.name}.yaml"
            T = invert(b.rig_from_camera) @ a.rig_from_camera  # camera2_from_camera1
            extra = [a.describe(), b.describe(), f"camera 1 = {a.name}, camera 2 = {b.name}; x2 = R x1 + T (m)"]
            if W is not None:
                extra.append("world_from_camera1: x_world = world_from_camera1 x_camera1 (4x4, m)")
            files.append(Path(write_opencv_stereo(out / name, a.camera.lens, b.camera.lens, T,
                                                  comments=header_lines(prov, "opencv", None, extra),
                                                  extra=[] if W is None else
                                                  [("world_from_camera1", W @ a.rig_from_camera)])))
    except OpenCVIOError as e:
        raise BundleError(str(e)) from None
    return files


def export_mrcal(plan, prov, out_dir) -> list[Path]:
    """One `<name>.cameramodel` per camera, extrinsics = camera_from_rig (mrcal's reference = the rig)."""

    texts = []
    for c in plan:
        try:
            text = format_cameramodel(c.camera.lens, invert(c.rig_from_camera),
                                      note="\n".join(header_lines(prov, "mrcal", c, ["reference frame = rig"])))
        except MrcalIOError as e:
            raise BundleError(f"camera {c.name}: {e}") from None
        texts.append((Path(out_dir) / f"{c.name}.cameramodel", text))
    return _write_texts(texts)


def _write_texts(texts) -> list[Path]:
    return [Path(atomic_write_text(p, t)) for p, t in texts]


def export_bundle(doc: dict, fmt: str, out_dir, *, z_range=DEFAULT_RANGE_M, threshold_px: float | None = None,
                  approximate: bool = False, model: str = "OPENCV", target: str | None = None,
                  source: str = "bundle") -> ExportResult:
    """Export a checked bundle document to `fmt` in `out_dir` (see the module docstring)."""
    if fmt not in FORMATS:
        raise BundleError(f"export format {fmt!r} unknown; use one of {', '.join(FORMATS)}")
    if fmt == "mrcal":
        require_mrcal("bundle export --format mrcal")
    rig = rig_of(doc, source)
    plan = plan_export(rig, fmt, z_range=z_range, threshold_px=threshold_px, approximate=approximate, model=model)
    prov = provenance_of(doc)
    if fmt == "calibmar":
        rms = {c.get("camera"): c.get("value") for c in doc["validation"].get("checks", [])
               if c.get("name") == "reprojection_rms_px" and c.get("value") is not None}
        files = export_calibmar(plan, prov, out_dir, target, rms)
    elif fmt == "opencv":
        files = export_opencv(plan, prov, out_dir)
    else:
        files = export_mrcal(plan, prov, out_dir)
    warnings = []
    if prov["verdict"] == "NOT_VALIDATED":
        warnings.append(f"bundle {prov['bundle_id']} is NOT_VALIDATED: validate it against a session "
                        "(bubblebox-cal validate) before trusting the export")
    elif prov["verdict"] == "FAIL":
        warnings.append(f"bundle {prov['bundle_id']} FAILED validation; the export carries that calibration")
    warnings += [f"{c.name}: exported with --approximate although its approximation fails the threshold"
                 for c in plan if not c.exact and c.approximation["verdict"] != "perspective-ok"]
    return ExportResult(fmt, files, plan, prov, warnings)
