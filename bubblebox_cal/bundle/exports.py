"""Exports of a bundle for the ecosystem: calibmar `calibration.yaml` (calibmar_io), OpenCV FileStorage YAML
(K, D, R, T as `cv2.stereoCalibrate` returns them; opencv_io), mrcal `.cameramodel` (perspective cameras only;
mrcal_io).

Each returns the list of files written into `out_dir`.
"""
from __future__ import annotations

from pathlib import Path

from bubblebox_cal.bundle.errors import BundleError
from bubblebox_cal.geometry.poses import invert
from bubblebox_cal.io.calibmar import CameraFileError, write_calibmar
from bubblebox_cal.io.mrcal import MrcalIOError, write_cameramodel
from bubblebox_cal.io.opencv import OpenCVIOError, write_opencv_camera, write_opencv_stereo

FORMATS = ("calibmar", "opencv", "mrcal")


def _refuse_refractive(rig, fmt: str):
    bad = [n for n, c in rig.cameras.items() if c.housing is not None]
    if bad:
        raise BundleError(f"{fmt} cannot represent refraction: camera(s) {', '.join(bad)} have a "
                          f"{'/'.join(sorted({rig.cameras[n].housing.kind for n in bad}))} port housing. Export "
                          "--format calibmar (it holds the housing), or use a perspective (in-water) bundle")


def export_calibmar(rig, out_dir) -> list[Path]:
    """One `<name>.calibration.yaml` per camera; cameras after the first carry their pose in the first
    camera's frame (calibmar's cam_to_world_* fields)."""

    out = Path(out_dir)
    first = rig.names[0]
    files = []
    for i, (name, cam) in enumerate(rig.cameras.items()):
        c1_from_c = None if i == 0 else invert(rig.rig_from_camera[first]) @ rig.rig_from_camera[name]
        try:
            files.append(Path(write_calibmar(cam, out / f"{name}.calibration.yaml", c1_from_c)))
        except CameraFileError as e:
            raise BundleError(str(e)) from None
    return files


def export_opencv(rig, out_dir) -> list[Path]:
    """`stereo.yaml` (first two cameras): K1 D1 K2 D2 R T E F with x2 = R x1 + T (camera2_from_camera1, metres),
    as cv2.stereoCalibrate returns them; `<name>.yaml` per camera (camera_matrix, distortion_coefficients).
    Written by opencv_io."""

    _refuse_refractive(rig, "OpenCV's K, D")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    try:
        for name, cam in rig.cameras.items():
            files.append(Path(write_opencv_camera(out / f"{name}.yaml", cam.lens)))
        if len(rig.names) >= 2:
            a, b = rig.names[:2]
            T = invert(rig.rig_from_camera[b]) @ rig.rig_from_camera[a]  # camera2_from_camera1
            files.append(Path(write_opencv_stereo(out / "stereo.yaml", rig.cameras[a].lens, rig.cameras[b].lens, T)))
    except OpenCVIOError as e:
        raise BundleError(str(e)) from None
    return files


def export_mrcal(rig, out_dir) -> list[Path]:
    """One `<name>.cameramodel` per camera (mrcal_io), extrinsics = camera_from_rig (mrcal's reference = rig)."""

    _refuse_refractive(rig, "mrcal's .cameramodel")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, cam in rig.cameras.items():
        try:
            files.append(Path(write_cameramodel(out / f"{name}.cameramodel", cam.lens,
                                                invert(rig.rig_from_camera[name]),
                                                note=f"bubblebox bundle export, camera {name}; reference = rig")))
        except MrcalIOError as e:
            raise BundleError(f"camera {name}: {e}") from None
    return files


def export_bundle(rig, fmt: str, out_dir) -> list[Path]:
    if fmt not in FORMATS:
        raise BundleError(f"export format {fmt!r} unknown; use one of {', '.join(FORMATS)}")
    return {"calibmar": export_calibmar, "opencv": export_opencv, "mrcal": export_mrcal}[fmt](rig, out_dir)
