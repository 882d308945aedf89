"""A rig: named cameras and their poses `rig_from_camera` (4x4, metres). Projection in the rig frame."""
from __future__ import annotations

import dataclasses

import numpy as np

from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_core.errors import InputError


@dataclasses.dataclass(frozen=True)
class Rig:
    """`cameras` and `rig_from_camera` are keyed by camera name (cam0, cam1, ...), in rig order."""
    cameras: dict[str, Camera]
    rig_from_camera: dict[str, np.ndarray]

    def __post_init__(self):
        if list(self.cameras) != list(self.rig_from_camera):
            raise InputError(f"rig: cameras {list(self.cameras)} and poses {list(self.rig_from_camera)} differ")
        fixed = {k: poses.check_pose(T, f"rig_from_camera[{k}]") for k, T in self.rig_from_camera.items()}
        object.__setattr__(self, "rig_from_camera", fixed)

    @property
    def names(self) -> list[str]:
        return list(self.cameras)

    def camera_from_rig(self, name: str) -> np.ndarray:
        return poses.invert(self.rig_from_camera[name])

    def project_valid(self, name: str, points_rig: np.ndarray):
        """(N,3) points in the rig frame -> (pixels (N,2), valid (N,)) in camera `name`."""
        return self.cameras[name].project_valid(poses.transform(self.camera_from_rig(name), points_rig))

    def project(self, name: str, points_rig: np.ndarray) -> np.ndarray:
        return self.project_valid(name, points_rig)[0]

    def backproject(self, name: str, pixels: np.ndarray):
        """(N,2) pixels of camera `name` -> (origins (N,3), unit directions (N,3)) in the rig frame."""
        o, d = self.cameras[name].backproject(pixels)
        T = self.rig_from_camera[name]
        return poses.transform(T, o), poses.rotate(T, d)

    def with_outer_index(self, n_outer: float) -> "Rig":
        return Rig({k: c.with_outer_index(n_outer) for k, c in self.cameras.items()}, dict(self.rig_from_camera))

    def to_dict(self) -> dict:
        return {"cameras": [{"name": k, **c.to_dict(), "rig_from_camera": self.rig_from_camera[k].tolist()}
                            for k, c in self.cameras.items()]}

    @classmethod
    def from_dict(cls, d: dict, source: str = "rig") -> "Rig":
        cams, T = {}, {}
        for i, c in enumerate(d.get("cameras", [])):
            name = c.get("name", f"cam{i}")
            if name in cams:
                raise ValueError(f"{source}: cameras[{i}].name {name!r} is used twice; each camera needs its "
                                 "own name (rebuild the bundle, or fix the names and re-seal it)")
            cams[name] = Camera.from_dict(c, source=f"{source}: cameras[{i}]")
            T[name] = np.asarray(c["rig_from_camera"], float)
        if not cams:
            raise InputError(f"{source}: field 'cameras' is empty")
        return cls(cams, T)
