"""A camera = an in-air lens model + an optional refractive housing (flat port or dome port).

Frames: everything here is in the camera frame (OpenCV axes, metres). The housing is a condition of the
camera; the outer medium's refractive index (water) can be changed at deployment with `with_outer_index`.

The housing is any registered kind (`bubblebox_cal.geometry.housings`, protocol `housings.base.Housing`).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from bubblebox_cal.geometry.housings import Housing, housing_from_dict
from bubblebox_cal.geometry.lenses import LensModel, lens_from_dict
from bubblebox_core.errors import InputError


@dataclasses.dataclass(frozen=True)
class Camera:
    """Lens model + housing. `project` and `backproject` work in the camera frame (m)."""
    lens: LensModel
    housing: Housing | None = None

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
        if not ok.all():
            dirs = np.where(ok[:, None], dirs, np.nan)
        px, valid = self.lens.project(dirs, check_image=check_image)
        valid &= ok
        if not valid.all():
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
            raise InputError(f"camera update needs {len(self.param_names)} values {self.param_names}, "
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
            raise InputError(f"{source}: missing field 'lens'")
        lens = lens_from_dict(d["lens"], source=f"{source}: lens")
        h = d.get("housing")
        if h is None:
            return cls(lens)
        return cls(lens, housing_from_dict(h, source=f"{source}: housing"))
