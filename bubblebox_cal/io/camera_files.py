"""Camera files in and out: `load_camera` / `save_camera`, one registry of readers chosen by name and content.

| reader | files | pose (`ref_from_camera`) |
|---|---|---|
| `mrcal` | mrcal `*.cameramodel` (single-viewpoint, no housing) | `rt_cam_ref`, inverted |
| `opencv` | cv2.FileStorage YAML/XML/JSON (any file with an `opencv-matrix`): `camera_matrix`/`K`, distortion | `R`, `T` (x_cam = R x_ref + T), inverted |
| `ros` | ROS `camera_info` YAML (camera_calibration_parsers): `camera_matrix`, `distortion_model`, `distortion_coefficients` | none |
| `bubblebox` | our `*.camera.json`: a format/version header, then `Camera.to_dict()` | none |
| `calibmar` | calibmar / COLMAP `calibration.yaml` (flat and dome ports) | `cam_to_world_*` (ref = the first camera) |

Each reader returns `(Camera, ref_from_camera 4x4 or None)`; `load_camera` keeps the camera,
`load_camera_with_pose` both.

A new format: docs/architecture.md, "Extending".
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel, LensModelError
from bubblebox_cal.geometry.poses import invert
from bubblebox_cal.io.calibmar import CameraFileError, _load_yaml_text, read_calibmar_with_pose, write_calibmar
from bubblebox_cal.io.mrcal import MrcalIOError, read_cameramodel, write_cameramodel
from bubblebox_cal.io.opencv import OpenCVIOError, read_opencv_camera_with_pose, write_opencv_camera
from bubblebox_cal.io.openptv import read_openptv
from bubblebox_core.atomic import atomic_write_json
from bubblebox_core.jsonio import check_header, parse_json_text

CAMERA_FILE_FORMAT = "bubblebox-camera"
CAMERA_FILE_VERSION = 1


def camera_file_dict(camera: Camera) -> dict:
    """Our JSON camera file (`*.camera.json`): a format/version header, then `Camera.to_dict()`."""
    return {"format": CAMERA_FILE_FORMAT, "version": CAMERA_FILE_VERSION, **camera.to_dict()}


def _inverse(T):
    return None if T is None else invert(T)


def _read_mrcal(path: Path, text: str | None):
    try:
        lens, camera_from_ref = read_cameramodel(path)
    except MrcalIOError as e:
        raise CameraFileError(str(e)) from None
    return Camera(lens), _inverse(camera_from_ref)


def _read_opencv(path: Path, text: str):
    try:
        lens, camera_from_ref = read_opencv_camera_with_pose(path)
    except OpenCVIOError as e:
        raise CameraFileError(str(e)) from None
    return Camera(lens), _inverse(camera_from_ref)


_ROS_DISTORTION = {"plumb_bob": (False, (4, 5)), "rational_polynomial": (False, (8,)),
                   "equidistant": (True, (4,)), "fisheye": (True, (4,))}


def _ros_matrix(d: dict, key: str, source: str, shape: tuple) -> np.ndarray:
    m = d.get(key)
    if not isinstance(m, dict) or "data" not in m:
        raise CameraFileError(f"{source}: field {key!r} must be a mapping with rows, cols and data (ROS "
                              "camera_info YAML)")
    try:
        a = np.asarray(m["data"], float).reshape(-1)
    except (TypeError, ValueError):
        raise CameraFileError(f"{source}: field {key}.data must be a list of numbers") from None
    if shape is not None and a.size != int(np.prod(shape)):
        raise CameraFileError(f"{source}: field {key}.data has {a.size} numbers, expected {int(np.prod(shape))}")
    if not np.all(np.isfinite(a)):
        raise CameraFileError(f"{source}: field {key}.data has non-finite values")
    return a if shape is None else a.reshape(shape)


def _read_ros(path: Path, text: str):
    """ROS camera_info YAML (camera_calibration_parsers); K and D describe the raw image."""
    source = str(path)
    d = _load_yaml_text(text, source)
    if not isinstance(d, dict):
        raise CameraFileError(f"{source}: expected a ROS camera_info mapping")
    size = []
    for k in ("image_width", "image_height"):
        v = d.get(k)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise CameraFileError(f"{source}: field {k!r} must be a positive integer (pixels), got {v!r}")
        size.append(v)
    K = _ros_matrix(d, "camera_matrix", source, (3, 3))
    model = d.get("distortion_model", "plumb_bob")
    if model not in _ROS_DISTORTION:
        raise CameraFileError(f"{source}: field 'distortion_model' is {model!r}; supported: "
                              f"{', '.join(_ROS_DISTORTION)}")
    fisheye, counts = _ROS_DISTORTION[model]
    D = _ros_matrix(d, "distortion_coefficients", source, None)
    if D.size not in counts:
        raise CameraFileError(f"{source}: distortion_model {model} takes {' or '.join(map(str, counts))} "
                              f"distortion_coefficients, got {D.size}")
    try:
        return Camera(LensModel.from_opencv(K, D, size[0], size[1], fisheye=fisheye)), None
    except LensModelError as e:
        raise CameraFileError(f"{source}: camera_matrix / distortion_coefficients: {e}") from None


def _read_bubblebox(path: Path, text: str):
    d = check_header(parse_json_text(text, str(path), error=CameraFileError), str(path), CAMERA_FILE_FORMAT,
                     CAMERA_FILE_VERSION, error=CameraFileError)
    try:
        return Camera.from_dict(d, source=str(path)), None
    except CameraFileError:
        raise
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        msg = str(e)
        raise CameraFileError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None


def _read_calibmar(path: Path, text: str):
    return read_calibmar_with_pose(path, text)


def _claims_ros(path: Path, text: str | None) -> bool:
    return text is not None and "camera_matrix:" in text and "distortion_model:" in text and "!!opencv" not in text


# name -> (claims(path, text or None), read(path, text) -> (Camera, ref_from_camera or None)); tried in order,
# `text` is None for binary-named files
def _read_openptv(path):
    """OpenPTV `cam.ori` (+ `cam.addpar` beside it, `ptv.par` beside it or in parameters/): (Camera,
    world_from_camera)."""
    return read_openptv(path)


CAMERA_READERS: dict[str, tuple[Callable, Callable]] = {
    "mrcal": (lambda path, text: path.suffix == ".cameramodel", _read_mrcal),
    "opencv": (lambda path, text: text is not None and "opencv-matrix" in text, _read_opencv),
    "ros": (_claims_ros, _read_ros),
    "bubblebox": (lambda path, text: text is not None and text.lstrip().startswith("{"), _read_bubblebox),
    "openptv": (lambda path, text: path.suffix == ".ori", lambda path, text: _read_openptv(path)),
    "calibmar": (lambda path, text: text is not None, _read_calibmar),
}
_BY_NAME_ONLY = {".cameramodel"}


def load_camera(path) -> Camera:
    """Read a camera file of any registered format (chosen by name, then content).

    Errors (`CameraFileError`, an InputError) name the file and the field.
    """
    return load_camera_with_pose(path)[0]


def load_camera_with_pose(path) -> tuple[Camera, np.ndarray | None]:
    """(Camera, ref_from_camera 4x4 or None) from a camera file of any registered format (see the table)."""
    path = Path(path)
    text = None
    if path.suffix not in _BY_NAME_ONLY:
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as e:
            raise CameraFileError(f"{path}: cannot read camera file ({e.strerror})") from None
        except UnicodeDecodeError:
            raise CameraFileError(f"{path}: not a text camera file (expected *.camera.json or "
                                  "calibration.yaml)") from None
    for claims, read in CAMERA_READERS.values():
        if claims(path, text):
            return read(path, text)
    raise CameraFileError(f"{path}: not a camera file bubblebox reads ({', '.join(CAMERA_READERS)})")


WRITE_FORMATS = ("bubblebox", "calibmar", "opencv", "mrcal")
_WRITE_SUFFIX = {".cameramodel": "mrcal", ".yml": "opencv", ".yaml": "opencv", ".xml": "opencv",
                 ".json": "bubblebox"}


def write_format_for(path, given: str | None = None) -> str:
    """The output format for `path`: `given`, else by suffix (.cameramodel mrcal; .yaml/.yml/.xml OpenCV
    FileStorage; .json bubblebox). CameraFileError when neither tells."""
    fmt = given or _WRITE_SUFFIX.get(Path(path).suffix.lower())
    if fmt not in WRITE_FORMATS:
        raise CameraFileError(f"{path}: cannot tell the output format from the suffix; choose one of "
                              f"{', '.join(WRITE_FORMATS)}")
    return fmt


def write_camera_file(path, camera: Camera, fmt: str, camera_from_ref=None, header=(), **mrcal_extras) -> list[str]:
    """Write `camera` as `fmt` (one of WRITE_FORMATS), atomically; `camera_from_ref` (4x4, m) where the format
    holds a pose (mrcal rt_cam_ref, OpenCV R/T), `header` comment lines where it holds comments. Returns notes
    on what the format could not hold."""

    notes = []
    has_pose = camera_from_ref is not None and not np.allclose(camera_from_ref, np.eye(4), atol=0)
    if fmt in ("mrcal", "opencv") and camera.housing is not None:
        raise CameraFileError(f"{path}: {fmt} cannot hold a {camera.housing.kind} port housing; write a "
                              "calibmar .yaml or *.camera.json, or its perspective approximation "
                              "(caustic-check --export-perspective)")
    if fmt == "mrcal":
        try:
            write_cameramodel(path, camera.lens, camera_from_ref, note="\n".join(header) or None, **mrcal_extras)
        except MrcalIOError as e:
            raise CameraFileError(f"{path}: {e}") from None
        return notes
    if fmt == "opencv":
        if not isinstance(camera.lens, LensModel):
            raise CameraFileError(f"{path}: OpenCV has no lens model {camera.lens.name} (mrcal-only); keep it "
                                  "as a .cameramodel")
        try:
            write_opencv_camera(path, camera.lens, camera_from_ref if has_pose else None, comments=header)
        except OpenCVIOError as e:
            raise CameraFileError(str(e)) from None
    elif fmt == "calibmar":
        write_calibmar(camera, path, header=header)
        if has_pose:
            notes.append("calibmar's single-camera file holds no pose: the pose was dropped")
    elif fmt == "bubblebox":
        atomic_write_json(path, camera_file_dict(camera))
        if has_pose:
            notes.append("a bubblebox camera file holds no pose: the pose was dropped")
        if header:
            notes.append("a bubblebox camera file (JSON) holds no comments: the header was not written")
    else:
        raise CameraFileError(f"{path}: output format {fmt!r} unknown; use one of {', '.join(WRITE_FORMATS)}")
    if fmt != "mrcal" and mrcal_extras.get("optimization_inputs") is not None:
        notes.append("mrcal's optimization_inputs were dropped (mrcal-show-projection-uncertainty needs them): "
                     "convert to a .cameramodel to keep them")
    if fmt != "mrcal" and mrcal_extras.get("valid_intrinsics_region") is not None:
        notes.append(f"mrcal's valid_intrinsics_region was dropped ({fmt} has no such field)")
    return notes


def save_camera(camera: Camera, path):
    """Write `camera` atomically: calibmar YAML for *.yaml / *.yml, else our JSON (`*.camera.json`)."""
    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml"):
        return write_calibmar(camera, path)
    return atomic_write_json(path, camera_file_dict(camera))


__all__ = ["CAMERA_FILE_FORMAT", "CAMERA_FILE_VERSION", "CAMERA_READERS", "camera_file_dict", "load_camera",
           "load_camera_with_pose", "save_camera", "WRITE_FORMATS", "write_camera_file", "write_format_for"]
