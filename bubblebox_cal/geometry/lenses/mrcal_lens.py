"""mrcal-only lens models (splined stereographic, CAHVOR, stereographic, LATLON, OPENCV12 …) evaluated by mrcal
itself, with LensModel's interface. mrcal is imported lazily (it is heavy and optional)."""
from __future__ import annotations

import numpy as np

from bubblebox_cal.geometry.lenses.models import FrozenLens, LensModelError, _image_size
from bubblebox_core.errors import require_mrcal


def _mrcal(purpose: str = "a mrcal lens model (splined, CAHVOR, ...) or a .cameramodel file"):
    return require_mrcal(purpose)


# ------------------------------------------------------------------------------------------ MrcalLens
class MrcalLens(FrozenLens):
    """A lens model evaluated by mrcal (any LENSMODEL_... mrcal supports), with LensModel's interface.

    `name` is the mrcal lens-model string, `params` mrcal's intrinsics vector, `width`/`height` the imager
    size in pixels. `valid_intrinsics_region` (optional, (M,2) pixel polygon) is kept from the
    `.cameramodel` file; `in_valid_intrinsics_region` tests against it.

    Validity in `project`: finite result, in front of the camera for models that cannot project behind it,
    inside the spline's knot domain for splined models (mrcal extrapolates there), and on the imager.
    """

    __slots__ = ("name", "params", "width", "height", "valid_intrinsics_region", "_meta", "_domain")

    def __init__(self, name: str, params, width: int, height: int, valid_intrinsics_region=None):
        mrcal = _mrcal()
        name = str(name)
        try:
            meta = mrcal.lensmodel_metadata_and_config(name)
            n = mrcal.lensmodel_num_params(name)
        except Exception as e:  # noqa: BLE001 - mrcal raises ValueError/RuntimeError with its own wording
            raise LensModelError(f"mrcal lens model {name!r} not understood by mrcal ({e}); supported: "
                                 f"{', '.join(mrcal.supported_lensmodels())}") from None
        if meta.get("noncentral"):
            raise LensModelError(f"mrcal lens model {name} is noncentral; only central models are supported")
        try:
            p = np.array(params, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise LensModelError(f"lens model {name}: parameters must be numbers") from None
        if p.size != n:
            raise LensModelError(f"lens model {name} takes {n} parameters, got {p.size}")
        if not np.all(np.isfinite(p)):
            raise LensModelError(f"lens model {name}: parameters must be finite")
        if meta.get("has_core") and (p[0] <= 0 or p[1] <= 0):
            raise LensModelError(f"lens model {name}: focal lengths must be > 0 px, got fx={p[0]}, fy={p[1]}")
        w, h = _image_size(width, height, name)
        p.flags.writeable = False
        vir = None
        if valid_intrinsics_region is not None:
            vir = np.array(valid_intrinsics_region, float).reshape(-1, 2)
            vir.flags.writeable = False
        s = object.__setattr__
        s(self, "name", name)
        s(self, "params", p)
        s(self, "width", w)
        s(self, "height", h)
        s(self, "valid_intrinsics_region", vir)
        s(self, "_meta", meta)
        dom = None
        if name.startswith("LENSMODEL_SPLINED_STEREOGRAPHIC"):
            ux, uy = mrcal.knots_for_splined_models(name)
            # a spline segment needs control points on both sides: the interior knots bound the domain
            dom = (ux[1], ux[-2], uy[1], uy[-2])
        s(self, "_domain", dom)

    def __repr__(self):
        return f"MrcalLens({self.name!r}, <{self.params.size} params>, {self.width}, {self.height})"

    def __reduce__(self):
        return (MrcalLens, (self.name, self.params.copy(), self.width, self.height,
                            None if self.valid_intrinsics_region is None else self.valid_intrinsics_region.copy()))

    # -- parameter views
    @property
    def is_fisheye(self) -> bool:
        return False

    @property
    def n_params(self) -> int:
        return self.params.size

    @property
    def param_names(self) -> tuple[str, ...]:
        return mrcal_param_names(self.name)

    def intrinsics(self) -> np.ndarray:
        """(fx, fy, cx, cy) in pixels (models with a pinhole core)."""
        if not self._meta.get("has_core"):
            raise LensModelError(f"lens model {self.name} has no (fx, fy, cx, cy) core")
        return self.params[:4].copy()

    def camera_matrix(self) -> np.ndarray:
        fx, fy, cx, cy = self.intrinsics()
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def with_params(self, params) -> "MrcalLens":
        return MrcalLens(self.name, params, self.width, self.height, self.valid_intrinsics_region)

    def to_dict(self) -> dict:
        d = {"model": self.name, "parameters": self.params.tolist(), "width": self.width,
             "height": self.height}
        if self.valid_intrinsics_region is not None:
            d["valid_intrinsics_region"] = self.valid_intrinsics_region.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "lens model") -> "MrcalLens":
        for k in ("model", "parameters", "width", "height"):
            if k not in d:
                raise LensModelError(f"{source}: missing field {k!r}")
        try:
            return cls(d["model"], d["parameters"], d["width"], d["height"], d.get("valid_intrinsics_region"))
        except LensModelError as e:
            raise LensModelError(f"{source}: {e}") from None

    # -- geometry
    def _valid_dirs(self, P: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            ok = np.all(np.isfinite(P), axis=1) & (np.linalg.norm(P, axis=1) > 0)
            if not self._meta.get("can_project_behind_camera"):
                ok &= P[:, 2] > 0
            if self._domain is not None:
                n = np.linalg.norm(P, axis=1)
                u = 2 * P[:, :2] / (n + P[:, 2])[:, None]  # normalized stereographic coordinates
                x0, x1, y0, y1 = self._domain
                ok &= (u[:, 0] >= x0) & (u[:, 0] <= x1) & (u[:, 1] >= y0) & (u[:, 1] <= y1)
        return ok

    def project(self, points, *, check_image: bool = True):
        """(N,3) points in the camera frame -> (pixels (N,2), valid (N,)); NaN where invalid."""
        px, valid, _ = self.project_with_jacobian(points, check_image=check_image, want_jacobian=False)
        return px, valid

    def project_valid(self, points, *, check_image: bool = True):
        return self.project(points, check_image=check_image)

    def project_with_jacobian(self, points, *, check_image: bool = True, want_jacobian: bool = True,
                              wrt_params: bool = False):
        """As LensModel.project_with_jacobian, with mrcal's analytic gradients."""
        mrcal = _mrcal()
        P = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
        ok = self._valid_dirs(P)
        Psafe = np.where(ok[:, None], P, np.array([0.0, 0.0, 1.0]))
        need = want_jacobian or wrt_params
        if need and not self._meta.get("has_gradients"):
            raise LensModelError(f"mrcal gives no gradients for {self.name}; project without Jacobians "
                                 "(want_jacobian=False) or use a model with gradients")
        if need:
            q, dq_dp, dq_di = mrcal.project(Psafe, self.name, self.params, get_gradients=True)
        else:
            q = mrcal.project(Psafe, self.name, self.params)
        q = np.array(q, float).reshape(-1, 2)
        ok &= np.all(np.isfinite(q), axis=1)
        if check_image:
            ok &= self.in_image(q)
        q[~ok] = np.nan
        Jp = None
        if want_jacobian:
            Jp = np.array(dq_dp, float).reshape(-1, 2, 3)
            Jp[~ok] = np.nan
        if not wrt_params:
            return q, ok, Jp
        Ji = np.array(dq_di, float).reshape(-1, 2, self.params.size)
        Ji[~ok] = np.nan
        return q, ok, Jp, Ji

    def unproject(self, pixels, *, check_image: bool = False):
        """(N,2) pixels -> (unit directions (N,3), valid (N,)); valid where mrcal's solution re-projects to
        the pixel (1e-6 px) inside the model's domain."""
        d, ok, _ = self._unproject(pixels, check_image, want_gradients=False)
        return d, ok

    def unproject_with_jacobian(self, pixels, *, wrt_params: bool = False, check_image: bool = False):
        """(dirs (N,3), valid, d dir/d pixel (N,3,2)[, d dir/d params (N,3,P)]) from mrcal's gradients."""
        d, ok, (dv_dq, dv_di) = self._unproject(pixels, check_image, want_gradients=True)
        dv_dq[~ok] = np.nan
        if not wrt_params:
            return d, ok, dv_dq
        dv_di[~ok] = np.nan
        return d, ok, dv_dq, dv_di

    def _unproject(self, pixels, check_image, want_gradients):
        mrcal = _mrcal()
        q = np.ascontiguousarray(np.asarray(pixels, float).reshape(-1, 2))
        fin = np.all(np.isfinite(q), axis=1)
        qs = np.where(fin[:, None], q, np.array([self.width / 2, self.height / 2]))
        if want_gradients and not self._meta.get("has_gradients"):
            raise LensModelError(f"mrcal gives no gradients for {self.name}; use unproject()")
        if want_gradients:
            v, dv_dq, dv_di = mrcal.unproject(qs, self.name, self.params, normalize=True, get_gradients=True)
            grads = (np.array(dv_dq, float).reshape(-1, 3, 2),
                     np.array(dv_di, float).reshape(-1, 3, self.params.size))
        else:
            v = mrcal.unproject(qs, self.name, self.params, normalize=True)
            grads = None
        v = np.array(v, float).reshape(-1, 3)
        ok = fin & self._valid_dirs(v)
        with np.errstate(invalid="ignore"):
            back = mrcal.project(np.where(ok[:, None], v, np.array([0.0, 0.0, 1.0])), self.name, self.params)
            ok &= np.max(np.abs(np.asarray(back).reshape(-1, 2) - q), axis=1) < 1e-6
        if check_image:
            ok &= self.in_image(q)
        v[~ok] = np.nan
        return v, ok, grads

    def in_image(self, px) -> np.ndarray:
        """True where pixels fall on the imager ([-0.5, width-0.5] x [-0.5, height-0.5])."""
        px = np.asarray(px, float).reshape(-1, 2)
        with np.errstate(invalid="ignore"):
            return ((px[:, 0] >= -0.5) & (px[:, 0] <= self.width - 0.5)
                    & (px[:, 1] >= -0.5) & (px[:, 1] <= self.height - 0.5))

    def in_valid_intrinsics_region(self, px) -> np.ndarray:
        """True where pixels lie inside mrcal's valid-intrinsics region (all True if the model has none)."""
        px = np.asarray(px, float).reshape(-1, 2)
        if self.valid_intrinsics_region is None:
            return np.all(np.isfinite(px), axis=1)
        from matplotlib.path import Path as MplPath

        return MplPath(self.valid_intrinsics_region).contains_points(px) & np.all(np.isfinite(px), axis=1)


def mrcal_param_names(lensmodel: str) -> tuple[str, ...]:
    """Names of mrcal's intrinsics for `lensmodel` (splined: du_x/du_y per knot [iy, ix], row-major)."""
    mrcal = _mrcal()
    n = mrcal.lensmodel_num_params(lensmodel)
    meta = mrcal.lensmodel_metadata_and_config(lensmodel)
    core = ("fx", "fy", "cx", "cy") if meta.get("has_core") else ()
    if lensmodel.startswith("LENSMODEL_OPENCV"):
        rest = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4")[:n - 4]
    elif lensmodel.startswith("LENSMODEL_SPLINED_STEREOGRAPHIC"):
        rest = tuple(f"du_{c}[{iy},{ix}]" for iy in range(meta["Ny"]) for ix in range(meta["Nx"]) for c in "xy")
    else:
        rest = tuple(f"p{i}" for i in range(n - len(core)))
    return core + rest
