"""calibmar / COLMAP `calibration.yaml` camera files (units: metres; conventions in docs/housings.md).

    model: OPENCV
    parameters: [fx, fy, cx, cy, k1, k2, p1, p2]
    non_svp_model: FLATPORT            # or DOMEPORT; absent for a plain (single-viewpoint) camera
    non_svp_parameters: [Nx, Ny, Nz, int_dist, int_thick, na, ng, nw]      # FLATPORT
                        [Cx, Cy, Cz, int_radius, int_thick, na, ng, nw]    # DOMEPORT
    width: 1920
    height: 1200

Stereo reports also carry `cam_to_world_rotation_rowmajor` / `cam_to_world_translation`: the pose of this
camera in the first camera's frame (`camera1_from_camera`).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import yaml

from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.dome import DomePort
from bubblebox_cal.geometry.housings.flat import FlatPort
from bubblebox_cal.geometry.lenses.models import MODEL_NAMES, LensModel
from bubblebox_core.atomic import atomic_write_text
from bubblebox_core.errors import InputError

# calibmar prints the normal with a few decimals; within this tolerance it is renormalized on read.
NORMAL_READ_TOL = 1e-3


class CameraFileError(InputError):
    """A camera file that cannot be read or written; the message names the file, the field and the fix."""


def _load_yaml_text(text: str, source: str):
    lines = text.splitlines()
    if lines and lines[0].startswith("%YAML:"):  # OpenCV-style header PyYAML does not accept
        lines = lines[1:]
    try:
        return yaml.safe_load("\n".join(lines))
    except yaml.YAMLError as e:
        raise CameraFileError(f"{source}: not valid YAML ({e})") from None
    except RecursionError:
        raise CameraFileError(f"{source}: YAML nested too deeply to be a camera file") from None


def _numbers(d: dict, key: str, source: str, count: int | None = None) -> np.ndarray:
    if key not in d:
        raise CameraFileError(f"{source}: missing field {key!r}")
    v = d[key]
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        raise CameraFileError(f"{source}: field {key!r} must be a list of numbers, got {v!r}") from None
    if count is not None and a.size != count:
        raise CameraFileError(f"{source}: field {key!r} must have {count} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise CameraFileError(f"{source}: field {key!r} has non-finite values {a.tolist()}")
    return a


def _int(d: dict, key: str, source: str) -> int:
    if key not in d:
        raise CameraFileError(f"{source}: missing field {key!r} (image size in pixels)")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, float) and not np.isfinite(v)) \
            or v != int(v) or not 0 < v <= 1_000_000:
        raise CameraFileError(f"{source}: field {key!r} must be a positive integer (pixels), got {v!r}")
    return int(v)


def camera_from_calibmar_dict(d, source: str = "calibration.yaml") -> Camera:
    """A parsed calibmar mapping -> Camera. `source` names the file in error messages."""
    if not isinstance(d, dict):
        raise CameraFileError(f"{source}: expected a YAML mapping with 'model', 'parameters', 'width', 'height'")
    if "model" not in d:
        raise CameraFileError(f"{source}: missing field 'model' (one of {', '.join(MODEL_NAMES)})")
    model = str(d["model"])
    if model not in MODEL_NAMES:
        raise CameraFileError(f"{source}: field 'model' is {model!r}; supported: {', '.join(MODEL_NAMES)}")
    params = _numbers(d, "parameters", source)
    width, height = _int(d, "width", source), _int(d, "height", source)
    try:
        lens = LensModel(model, params, width, height)
    except ValueError as e:
        raise CameraFileError(f"{source}: fields 'model'/'parameters': {e}") from None
    kind = d.get("non_svp_model")
    if kind in (None, "", "NONE"):
        return Camera(lens)
    p = _numbers(d, "non_svp_parameters", source, 8)
    try:
        if kind == "FLATPORT":
            normal = p[:3]
            norm = float(np.linalg.norm(normal))
            if abs(norm - 1.0) > NORMAL_READ_TOL:
                raise CameraFileError(f"{source}: non_svp_parameters[0:3] (Nx, Ny, Nz) = {normal.tolist()} has "
                                      f"length {norm:.6g}; the FLATPORT normal must be a unit vector")
            housing = FlatPort(normal / norm, p[3], [(p[4], p[6])], p[7], inner_index=p[5])
        elif kind == "DOMEPORT":
            housing = DomePort(p[:3], p[3], p[4], p[6], p[7], inner_index=p[5])
        else:
            raise CameraFileError(f"{source}: field 'non_svp_model' is {kind!r}; supported: FLATPORT, DOMEPORT "
                                  "(or leave it out for a plain camera)")
    except CameraFileError:
        raise
    except ValueError as e:
        raise CameraFileError(f"{source}: field 'non_svp_parameters' ({kind}): {e}") from None
    return Camera(lens, housing)


def read_calibmar(path: str | os.PathLike) -> Camera:
    """Read a calibmar `calibration.yaml` -> Camera."""
    return read_calibmar_with_pose(path)[0]


def read_calibmar_with_pose(path: str | os.PathLike, text: str | None = None):
    """-> (Camera, camera1_from_camera 4x4 or None). The pose is present in calibmar stereo reports."""
    path = Path(path)
    if text is None:
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as e:
            raise CameraFileError(f"{path}: cannot read ({e.strerror})") from None
        except UnicodeDecodeError:
            raise CameraFileError(f"{path}: not a text file (expected a calibmar calibration.yaml)") from None
    d = _load_yaml_text(text, str(path))
    cam = camera_from_calibmar_dict(d, str(path))
    pose = None
    if isinstance(d, dict) and ("cam_to_world_rotation_rowmajor" in d or "cam_to_world_translation" in d):
        R = _numbers(d, "cam_to_world_rotation_rowmajor", str(path), 9).reshape(3, 3)
        t = _numbers(d, "cam_to_world_translation", str(path), 3)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
            raise CameraFileError(f"{path}: field 'cam_to_world_rotation_rowmajor' is not a rotation matrix")
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, t
    return cam, pose


def calibmar_dict(camera: Camera, source: str = "calibration.yaml") -> dict:
    """Camera -> calibmar mapping (an in-air camera: `non_svp_model: NONE`, `non_svp_parameters: []`, as
    calibmar writes it). A housing calibmar cannot hold (a flat stack of more than one layer) is refused with a
    CameraFileError."""
    lens = camera.lens
    if lens.name not in MODEL_NAMES:
        raise CameraFileError(f"{source}: calibmar/COLMAP has no lens model {lens.name!r} (it knows "
                              f"{', '.join(MODEL_NAMES)}); save it as a bubblebox camera file or a mrcal .cameramodel")
    d = {"model": lens.name, "parameters": [float(v) for v in lens.params]}
    h = camera.housing
    if h is None:
        d["non_svp_model"], d["non_svp_parameters"] = "NONE", []
    elif isinstance(h, FlatPort):
        if len(h.layers) > 1:
            raise CameraFileError(
                f"{source}: calibmar's FLATPORT holds a single glass layer (Nx, Ny, Nz, int_dist, int_thick, na, "
                f"ng, nw); this port has {len(h.layers)} layers {list(h.layers)}. Save it as a bubblebox camera "
                "file (*.camera.json) instead, or export its perspective approximation.")
        t, ng = h.layers[0] if h.layers else (0.0, h.outer_index)
        d["non_svp_model"] = "FLATPORT"
        d["non_svp_parameters"] = [*map(float, h.normal), h.distance, t, h.inner_index, ng, h.outer_index]
    elif isinstance(h, DomePort):
        d["non_svp_model"] = "DOMEPORT"
        d["non_svp_parameters"] = [*map(float, h.centre), h.inner_radius, h.thickness, h.inner_index,
                                   h.glass_index, h.outer_index]
    else:
        raise CameraFileError(f"{source}: housing kind {getattr(h, 'kind', type(h).__name__)!r} has no calibmar form")
    d["width"], d["height"] = lens.width, lens.height
    return d


def calibmar_holds(camera: Camera) -> bool:
    """True if calibmar's format holds `camera` exactly (a COLMAP lens; no housing, one flat layer, or a dome)."""
    h = camera.housing
    return camera.lens.name in MODEL_NAMES and (
        h is None or isinstance(h, DomePort) or (isinstance(h, FlatPort) and len(h.layers) <= 1))


def target_line(target) -> str | None:
    """calibmar's `# target:` text for a board: `chessboard, COLUMNS, ROWS, SQUARE_M` (inner corners), the
    form calibmar's Import reads; None when the board is not a chessboard calibmar knows."""
    if target is None:
        return None
    if getattr(target, "kind", None) not in ("checkerboard", "chessboard"):
        return None
    return f"chessboard, {int(target.inner_x)}, {int(target.inner_y)}, {float(target.square_size):f}"


def calibmar_text(camera: Camera, source: str = "calibration.yaml", camera1_from_camera=None, *,
                  header=(), overall_rms: float | str | None = None, target: str | None = None) -> str:
    """The calibmar YAML text in calibmar 1.1's order (report.cpp GenerateCalibrationYaml): model, parameters,
    non_svp_model, non_svp_parameters, width, height, `# overall_rms`, `# target`, then the stereo pose.

    Numbers carry full float64 precision (calibmar prints 6 significant digits). `header`: comment lines
    written first (provenance); `overall_rms`: px (a number, or a number with words after it); `target`: the
    text after `# target: ` (see `target_line`).
    """
    d = calibmar_dict(camera, source)
    out = [f"# {line}" for line in header]
    out.append(f"model: {d['model']}")
    out.append("# " + ", ".join(camera.lens.param_names))
    out.append(f"parameters: {_flow(d['parameters'])}")
    out.append(f"non_svp_model: {d['non_svp_model']}")
    if d["non_svp_model"] == "FLATPORT":
        out.append("# Nx, Ny, Nz, int_dist, int_thick, na, ng, nw")
    elif d["non_svp_model"] == "DOMEPORT":
        out.append("# Cx, Cy, Cz, int_radius, int_thick, na, ng, nw")
    out.append(f"non_svp_parameters: {_flow(d['non_svp_parameters'])}")
    out.append(f"width: {d['width']}")
    out.append(f"height: {d['height']}")
    out.append(f"# overall_rms: {overall_rms}" if overall_rms is not None else
               "# overall_rms: unknown (not recorded by bubblebox for this camera)")
    out.append(f"# target: {target}" if target else "# target: unknown")
    if camera1_from_camera is not None:
        T = np.asarray(camera1_from_camera, float)
        out += ["", "# stereo pose (camera to world, camera 3D point X_C can be transformed to 3D world point X_W by "
                "X_W = cam_to_world_rotation * X_C + cam_to_world_translation)",
                f"cam_to_world_rotation_rowmajor: {_flow(T[:3, :3].reshape(-1))}",
                f"cam_to_world_translation: {_flow(T[:3, 3])}",
                f"# (distance to origin: {float(np.linalg.norm(T[:3, 3]))!r})"]
    return "\n".join(out) + "\n"


def _flow(values) -> str:
    return "[" + ", ".join(repr(float(x)) for x in values) + "]"


def write_calibmar(camera: Camera, path: str | os.PathLike, camera1_from_camera=None, **text_options) -> Path:
    """Write a calibmar `calibration.yaml` atomically (`text_options`: see `calibmar_text`)."""

    path = Path(path)
    text = calibmar_text(camera, str(path), camera1_from_camera, **text_options)
    return atomic_write_text(path, text)
