"""Camera files in and out: `load_camera` / `save_camera`, one registry of readers chosen by name and content.

| reader | files |
|---|---|
| `mrcal` | mrcal `*.cameramodel` (single-viewpoint, no housing) |
| `bubblebox` | our `*.camera.json`: a format/version header, then `Camera.to_dict()` |
| `calibmar` | calibmar / COLMAP `calibration.yaml` (flat and dome ports) |

A new format: docs/architecture.md, "Extending".
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.io.calibmar import CameraFileError, _load_yaml_text, camera_from_calibmar_dict, write_calibmar
from bubblebox_cal.io.mrcal import MrcalIOError, read_cameramodel
from bubblebox_core.atomic import atomic_write_json
from bubblebox_core.jsonio import check_header, parse_json_text

CAMERA_FILE_FORMAT = "bubblebox-camera"
CAMERA_FILE_VERSION = 1


def camera_file_dict(camera: Camera) -> dict:
    """Our JSON camera file (`*.camera.json`): a format/version header, then `Camera.to_dict()`."""
    return {"format": CAMERA_FILE_FORMAT, "version": CAMERA_FILE_VERSION, **camera.to_dict()}


def _read_mrcal(path: Path, text: str | None) -> Camera:

    try:
        return Camera(read_cameramodel(path)[0])
    except MrcalIOError as e:
        raise CameraFileError(str(e)) from None


def _read_bubblebox(path: Path, text: str) -> Camera:
    d = check_header(parse_json_text(text, str(path), error=CameraFileError), str(path), CAMERA_FILE_FORMAT,
                     CAMERA_FILE_VERSION, error=CameraFileError)
    try:
        return Camera.from_dict(d, source=str(path))
    except CameraFileError:
        raise
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        msg = str(e)
        raise CameraFileError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None


def _read_calibmar(path: Path, text: str) -> Camera:
    return camera_from_calibmar_dict(_load_yaml_text(text, str(path)), str(path))


# name -> (claims(path, text or None), read(path, text)); tried in order, `text` is None for binary-named files
CAMERA_READERS: dict[str, tuple[Callable, Callable]] = {
    "mrcal": (lambda path, text: path.suffix == ".cameramodel", _read_mrcal),
    "bubblebox": (lambda path, text: text is not None and text.lstrip().startswith("{"), _read_bubblebox),
    "calibmar": (lambda path, text: text is not None, _read_calibmar),
}
_BY_NAME_ONLY = {".cameramodel"}


def load_camera(path) -> Camera:
    """Read a camera file of any registered format (chosen by name, then content).

    Errors (`CameraFileError`, an InputError) name the file and the field.
    """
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


def save_camera(camera: Camera, path):
    """Write `camera` atomically: calibmar YAML for *.yaml / *.yml, else our JSON (`*.camera.json`)."""
    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml"):
        return write_calibmar(camera, path)
    return atomic_write_json(path, camera_file_dict(camera))


__all__ = ["CAMERA_FILE_FORMAT", "CAMERA_FILE_VERSION", "CAMERA_READERS", "camera_file_dict", "load_camera",
           "save_camera"]
