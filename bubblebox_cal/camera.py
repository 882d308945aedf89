"""A camera = an in-air lens model + an optional refractive housing (flat port or dome port).

Frames: everything here is in the camera frame (OpenCV axes, metres). The housing is a condition of the
camera; the outer medium's refractive index (water) can be changed at deployment with `with_outer_index`.

Housing protocol (implemented by `flat_port.FlatPort` and `dome_port.DomePort`):
- `trace_out(dirs)`: unit ray directions leaving the projection centre inside the housing (N,3) ->
  (origins on the last surface (N,3), unit directions in the outer medium (N,3), valid (N,)).
- `solve_in(points)`: points in the outer medium (N,3) -> (unit directions leaving the projection centre
  that reach them (N,3), valid (N,)).
- `with_outer_index(n)`, `to_dict()`, `from_dict(d)`, `kind` ("flat" or "dome").
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .lens_models import LensModel


@dataclasses.dataclass(frozen=True)
class Camera:
    """Lens model + housing. `project` and `backproject` work in the camera frame (m)."""
    lens: LensModel
    housing: Any = None  # FlatPort | DomePort | None

    @property
    def width(self) -> int:
        return self.lens.width

    @property
    def height(self) -> int:
        return self.lens.height

    @property
    def is_refractive(self) -> bool:
        return self.housing is not None

    def project_valid(self, points: np.ndarray, *, check_image: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) points (camera frame, m) -> (pixels (N,2), valid (N,)); NaN pixels where invalid.

        `check_image=False` keeps projections that fall off the imager (optimizers need them while iterating)."""
        P = np.asarray(points, float).reshape(-1, 3)
        if self.housing is None:
            return self.lens.project(P, check_image=check_image)
        dirs, ok = self.housing.solve_in(P)
        px, valid = self.lens.project(np.where(ok[:, None], dirs, np.nan), check_image=check_image)
        valid &= ok
        px[~valid] = np.nan
        return px, valid

    @property
    def param_names(self) -> list[str]:
        """Parameters of `project_jacobians` / `apply_update`: the lens's (COLMAP order), then the housing's."""
        names = list(self.lens.param_names)
        if self.housing is not None:
            names += list(self.housing.param_names)
        return names

    def apply_update(self, delta) -> "Camera":
        """The camera moved by `delta` (in `param_names` order; the housing's own update rule, e.g. a flat
        port's normal rotated by its tangent-plane angles)."""
        delta = np.asarray(delta, float).reshape(-1)
        if delta.size != len(self.param_names):
            raise ValueError(f"camera update needs {len(self.param_names)} values {self.param_names}, "
                             f"got {delta.size}")
        k = len(self.lens.param_names)
        lens = self.lens.with_params(self.lens.params + delta[:k])
        return Camera(lens, None if self.housing is None else self.housing.apply_update(delta[k:]))

    def project_jacobians(self, points: np.ndarray, *, check_image: bool = True):
        """Projection with exact derivatives.

        (N,3) points (camera frame, m) -> (pixels (N,2), valid (N,), d pixel/d point (N,2,3),
        d pixel/d params (N,2,P), names (P,) = `param_names`). All analytic: the lens model's own Jacobians
        composed with the housing's (implicit function theorem through its 1-D solve). NaN where invalid.
        `check_image=False` keeps projections that fall off the imager, as in `project_valid`.
        """
        P = np.asarray(points, float).reshape(-1, 3)
        if self.housing is None:
            dirs, ok = P, np.ones(len(P), bool)
            J_dP, J_dh = None, None
        else:
            dirs, ok, J_dP, J_dh = self.housing.solve_in_jacobian(P)
        px, valid, J_l, J_lens = self.lens.project_with_jacobian(np.where(ok[:, None], dirs, np.nan),
                                                                 wrt_params=True, check_image=check_image)
        valid &= ok
        if J_dP is None:
            J_point, J_par = J_l, J_lens
        else:
            J_point = np.einsum("nij,njk->nik", J_l, J_dP)
            J_par = np.concatenate([J_lens, np.einsum("nij,njk->nik", J_l, J_dh)], axis=2)
        px[~valid] = np.nan
        J_point[~valid] = np.nan
        J_par[~valid] = np.nan
        return px, valid, J_point, J_par, self.param_names

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N,3) points (camera frame, m) -> (N,2) pixels, NaN where no pixel sees the point."""
        return self.project_valid(points)[0]

    def backproject_valid(self, pixels: np.ndarray):
        """(N,2) pixels -> (origins (N,3), unit directions (N,3), valid (N,)) of the rays in the outer medium.

        Origins lie on the last refracting surface (the projection centre (0,0,0) without a housing).
        """
        dirs, valid = self.lens.unproject(pixels)
        if self.housing is None:
            origins = np.zeros_like(dirs)
            origins[~valid] = np.nan
            return origins, dirs, valid
        o, d, ok = self.housing.trace_out(dirs)
        valid = valid & ok
        o[~valid] = np.nan
        d[~valid] = np.nan
        return o, d, valid

    def backproject(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,2) pixels -> (origins (N,3), unit directions (N,3)) in the outer medium; NaN where invalid."""
        o, d, _ = self.backproject_valid(pixels)
        return o, d

    def with_outer_index(self, n_outer: float) -> "Camera":
        """The same camera with the outer medium's refractive index replaced (e.g. water at depth)."""
        if self.housing is None:
            return self
        return Camera(self.lens, self.housing.with_outer_index(n_outer))

    def to_dict(self) -> dict:
        d = {"lens": self.lens.to_dict()}
        if self.housing is not None:
            d["housing"] = self.housing.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "camera") -> "Camera":
        """Inverse of `to_dict`; `source` (a file name) is used in error messages."""
        if "lens" not in d:
            raise ValueError(f"{source}: missing field 'lens'")
        lens = LensModel.from_dict(d["lens"], source=f"{source}: lens")
        h = d.get("housing")
        if h is None:
            return cls(lens)
        kind = h.get("kind")
        if kind == "flat":
            from .flat_port import FlatPort

            return cls(lens, FlatPort.from_dict(h, source=f"{source}: housing"))
        if kind == "dome":
            from .dome_port import DomePort

            return cls(lens, DomePort.from_dict(h, source=f"{source}: housing"))
        raise ValueError(f"{source}: housing.kind is {kind!r}; expected 'flat' or 'dome'")


# ------------------------------------------------------------------------------------------------ camera files
CAMERA_FILE_FORMAT = "bubblebox-camera"
CAMERA_FILE_VERSION = 1


def camera_file_dict(camera: Camera) -> dict:
    """Our JSON camera file (`*.camera.json`): a format/version header, then `Camera.to_dict()`."""
    return {"format": CAMERA_FILE_FORMAT, "version": CAMERA_FILE_VERSION, **camera.to_dict()}


def load_camera(path) -> Camera:
    """Read a camera file: our `*.camera.json` or a calibmar `calibration.yaml` (chosen by content), or a
    mrcal `*.cameramodel` (no housing).

    Errors (`calibmar_io.CameraFileError`, a ValueError) name the file and the field.
    """
    import json
    from pathlib import Path

    from .calibmar_io import CameraFileError, _load_yaml_text, camera_from_calibmar_dict

    path = Path(path)
    if path.suffix == ".cameramodel":  # mrcal: a plain (single-viewpoint) camera
        from .mrcal_io import MrcalIOError, read_cameramodel

        try:
            return Camera(read_cameramodel(path)[0])
        except MrcalIOError as e:
            raise CameraFileError(str(e)) from None
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise CameraFileError(f"{path}: cannot read camera file ({e.strerror})") from None
    except UnicodeDecodeError:
        raise CameraFileError(f"{path}: not a text camera file (expected *.camera.json or calibration.yaml)") \
            from None
    stripped = text.lstrip()
    if stripped.startswith("{"):
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise CameraFileError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from None
        except RecursionError:
            raise CameraFileError(f"{path}: JSON nested too deeply to be a camera file") from None
        if not isinstance(d, dict):
            raise CameraFileError(f"{path}: a camera file is a JSON object, got {type(d).__name__}")
        fmt = d.get("format")
        if fmt != CAMERA_FILE_FORMAT:
            raise CameraFileError(f"{path}: field 'format' is {fmt!r}, expected {CAMERA_FILE_FORMAT!r} "
                                  "(a bubblebox camera file)")
        ver = d.get("version")
        if ver != CAMERA_FILE_VERSION:
            raise CameraFileError(f"{path}: field 'version' is {ver!r}; this bubblebox reads version "
                                  f"{CAMERA_FILE_VERSION}")
        try:
            return Camera.from_dict(d, source=str(path))
        except CameraFileError:
            raise
        except (ValueError, TypeError, KeyError, AttributeError) as e:
            msg = str(e)
            raise CameraFileError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
    d = _load_yaml_text(text, str(path))
    return camera_from_calibmar_dict(d, str(path))


def save_camera(camera: Camera, path):
    """Write `camera` atomically: calibmar YAML for *.yaml / *.yml, else our JSON (`*.camera.json`)."""
    from pathlib import Path

    from bubblebox_ctrl.atomic import atomic_write_json

    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml"):
        from .calibmar_io import write_calibmar

        return write_calibmar(camera, path)
    return atomic_write_json(path, camera_file_dict(camera))
