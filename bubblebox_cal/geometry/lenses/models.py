"""In-air (single-viewpoint) lens models, named as COLMAP and calibmar name them, with OpenCV's distortion.

Camera frame: x right, y down, z forward (metres). Pixels: OpenCV convention (top-left pixel centre = (0, 0)).

| name            | parameters (COLMAP order)                              |
|-----------------|--------------------------------------------------------|
| SIMPLE_PINHOLE  | f, cx, cy                                              |
| PINHOLE         | fx, fy, cx, cy                                         |
| SIMPLE_RADIAL   | f, cx, cy, k1                                          |
| RADIAL          | f, cx, cy, k1, k2                                      |
| OPENCV          | fx, fy, cx, cy, k1, k2, p1, p2                         |
| FULL_OPENCV     | fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 (rational) |
| OPENCV_FISHEYE  | fx, fy, cx, cy, k1, k2, k3, k4                         |

Distortion is OpenCV's: with (x, y) = (X/Z, Y/Z) and r² = x² + y²,
  rational:  x' = x·a/b + 2 p1 x y + p2 (r² + 2x²),  y' = y·a/b + p1 (r² + 2y²) + 2 p2 x y,
             a = 1 + k1 r² + k2 r⁴ + k3 r⁶,  b = 1 + k4 r² + k5 r⁴ + k6 r⁶;
  fisheye:   θ = atan(r),  θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸),  (x', y') = (x, y) θd / r;
and pixels u = fx x' + cx, v = fy y' + cy.

Validity: a point is projected only if it is in front of the camera (Z > 0), inside the radius where the
radial distortion is still monotonic (`fold_radius`; beyond it the model folds back and two radii share a
pixel), where the distortion map keeps its orientation (det > 0, relevant with tangential terms), and (by
default) on the imager. Everything else gives NaN and False.

All functions are vectorized over N points and use float64.
"""
from __future__ import annotations

import numpy as np

from bubblebox_cal.geometry._compiled import COMPILED_MIN_POINTS
from bubblebox_core.errors import InputError

PARAM_NAMES: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "OPENCV_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
}
MODEL_NAMES = tuple(PARAM_NAMES)

# name -> (index of fx, index of fy, index of cx, index of cy, slice of params holding distortion,
#          slice of the OpenCV distortion vector they fill)
_LAYOUT = {
    "SIMPLE_PINHOLE": (0, 0, 1, 2, slice(3, 3), slice(0, 0)),
    "PINHOLE": (0, 1, 2, 3, slice(4, 4), slice(0, 0)),
    "SIMPLE_RADIAL": (0, 0, 1, 2, slice(3, 4), slice(0, 1)),
    "RADIAL": (0, 0, 1, 2, slice(3, 5), slice(0, 2)),
    "OPENCV": (0, 1, 2, 3, slice(4, 8), slice(0, 4)),
    "FULL_OPENCV": (0, 1, 2, 3, slice(4, 12), slice(0, 8)),
    "OPENCV_FISHEYE": (0, 1, 2, 3, slice(4, 8), slice(0, 4)),
}

# Undistortion stops when a Newton step is below this (normalized units) and accepts a solution whose
# re-distorted residual is below _RESID_TOL * (1 + |x'|) (1e-12 normalized ~ 1e-9 px at f = 1000 px).
_STEP_TOL = 1e-15
_RESID_TOL = 1e-12
_R_CAP = 1e4  # largest normalized radius considered (89.994 degrees off-axis)


class FrozenLens:
    """Immutability, equality and hashing shared by every lens class (name, params, width, height)."""
    __slots__ = ()

    def __setattr__(self, key, value):
        raise AttributeError(f"{type(self).__name__} is immutable; use with_params()")

    def __eq__(self, other):
        if not isinstance(other, type(self)):
            return NotImplemented
        return (self.name == other.name and self.width == other.width and self.height == other.height
                and np.array_equal(self.params, other.params))

    def __hash__(self):
        return hash((self.name, self.params.tobytes(), self.width, self.height))


class LensModelError(InputError):
    """Invalid lens model name or parameters."""


class LensModel(FrozenLens):
    """An in-air lens model: `name` (see PARAM_NAMES), `params` in that order, image size in pixels.

    Immutable. `project*` take points (or directions) in the camera frame; `unproject*` return unit
    directions in the camera frame.
    """

    __slots__ = ("name", "params", "width", "height", "_fold_u")

    def __init__(self, name: str, params, width: int, height: int):
        if not isinstance(name, str) or name not in PARAM_NAMES:
            hint = ""
            if isinstance(name, str) and name.upper() in PARAM_NAMES:
                hint = f" (names are upper case: {name.upper()!r})"
            elif isinstance(name, str) and name.startswith("LENSMODEL_"):
                hint = " (mrcal lens models are handled by bubblebox_cal.geometry.lenses.mrcal_lens.MrcalLens)"
            raise LensModelError(f"lens model {name!r} unknown{hint}; use one of {', '.join(MODEL_NAMES)}")
        try:
            p = np.array(params, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError, OverflowError) as e:
            raise LensModelError(f"lens model {name}: parameters must be numbers, got {params!r}") from e
        names = PARAM_NAMES[name]
        if p.size != len(names):
            raise LensModelError(f"lens model {name} takes {len(names)} parameters ({', '.join(names)}), "
                                 f"got {p.size}")
        if not np.all(np.isfinite(p)):
            raise LensModelError(f"lens model {name}: parameters must be finite, got {p.tolist()}")
        p.flags.writeable = False
        w, h = _image_size(width, height, name)
        set_ = object.__setattr__
        set_(self, "name", name)
        set_(self, "params", p)
        set_(self, "width", w)
        set_(self, "height", h)
        fx, fy = self.intrinsics()[:2]
        if fx <= 0 or fy <= 0:
            raise LensModelError(f"lens model {name}: focal lengths must be > 0 px, got fx={fx}, fy={fy}")
        set_(self, "_fold_u", _fold_u(self))

    def __repr__(self):
        return f"LensModel({self.name!r}, {self.params.tolist()}, {self.width}, {self.height})"

    def __reduce__(self):
        return (LensModel, (self.name, self.params.copy(), self.width, self.height))

    # -- parameter views
    @property
    def param_names(self) -> tuple[str, ...]:
        return PARAM_NAMES[self.name]

    @property
    def n_params(self) -> int:
        return len(PARAM_NAMES[self.name])

    @property
    def is_fisheye(self) -> bool:
        return self.name == "OPENCV_FISHEYE"

    @property
    def has_distortion(self) -> bool:
        return self.name not in ("SIMPLE_PINHOLE", "PINHOLE")

    @property
    def fold_radius(self) -> float:
        """Largest normalized radius r = |(X, Y)|/Z that projects one-to-one (inf if the model never folds).

        For the fisheye model this is tan of the largest valid off-axis angle (inf: up to 90 degrees).
        """
        if self.is_fisheye:
            t = self._fold_u  # in theta^2
            return float(np.tan(np.sqrt(t))) if t < (np.pi / 2) ** 2 else float("inf")
        return float(np.sqrt(self._fold_u))

    def intrinsics(self) -> np.ndarray:
        """(fx, fy, cx, cy) in pixels."""
        ifx, ify, icx, icy = _LAYOUT[self.name][:4]
        p = self.params
        return np.array([p[ifx], p[ify], p[icx], p[icy]])

    def camera_matrix(self) -> np.ndarray:
        fx, fy, cx, cy = self.intrinsics()
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def distortion(self) -> np.ndarray:
        """OpenCV distortion vector: (k1, k2, p1, p2, k3, k4, k5, k6) or, for fisheye, (k1, k2, k3, k4)."""
        sp, sd = _LAYOUT[self.name][4:]
        d = np.zeros(4 if self.is_fisheye else 8)
        d[sd] = self.params[sp]
        return d

    def opencv_distortion(self) -> np.ndarray:
        """The shortest OpenCV distortion vector for cv2 functions (4 for OPENCV/fisheye, 5 or 8 otherwise)."""
        d = self.distortion()
        if self.is_fisheye:
            return d
        if np.any(d[5:] != 0):
            return d
        return d[:5] if d[4] != 0 else d[:4]

    @classmethod
    def from_opencv(cls, K, dist, width: int, height: int, fisheye: bool = False) -> "LensModel":
        """The smallest COLMAP-named model holding OpenCV's K and distortion vector (4, 5, 8 coefficients)."""
        K = np.asarray(K, float)
        if K.shape != (3, 3):
            raise LensModelError(f"camera matrix must be 3x3, got shape {K.shape}")
        if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise LensModelError(f"camera matrix must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew), got "
                                 f"{K.tolist()}")
        d = np.zeros(8)
        dist = np.asarray(dist, float).reshape(-1)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        if fisheye:
            if dist.size != 4:
                raise LensModelError(f"fisheye distortion needs 4 coefficients (k1..k4), got {dist.size}")
            return cls("OPENCV_FISHEYE", np.r_[fx, fy, cx, cy, dist], width, height)
        if dist.size not in (0, 4, 5, 8) and not (dist.size in (12, 14) and np.all(dist[8:] == 0)):
            raise LensModelError(f"OpenCV distortion must have 4, 5 or 8 coefficients, got {dist.size} "
                                 "(thin-prism s1..s4 and tilt tauX, tauY terms are not supported)")
        d[:min(dist.size, 8)] = dist[:8]
        if np.any(d[4:] != 0):
            return cls("FULL_OPENCV", np.r_[fx, fy, cx, cy, d], width, height)
        if np.any(d[:4] != 0):
            return cls("OPENCV", np.r_[fx, fy, cx, cy, d[:4]], width, height)
        return cls("PINHOLE", np.r_[fx, fy, cx, cy], width, height)

    # -- geometry
    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Normalized image coordinates (x/z, y/z), shape (N,2) -> pixels (N,2). No validity check."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        xd, _, _ = _distort(self, xy, want_jacobian=False)
        return self._to_pixels(xd)

    def distort_with_jacobian(self, xy: np.ndarray, *, wrt_params: bool = False):
        """Normalized (N,2) -> (pixels (N,2), d pixel/d xy (N,2,2)[, d pixel/d params (N,2,P)]).

        No validity check (see `valid_normalized`).
        """
        xy = np.asarray(xy, float).reshape(-1, 2)
        xd, Jxy, Jd = _distort(self, xy, want_jacobian=True, want_dist_jacobian=wrt_params)
        fx, fy = self.intrinsics()[:2]
        Jpx = Jxy * np.array([fx, fy])[None, :, None]
        if not wrt_params:
            return self._to_pixels(xd), Jpx
        return self._to_pixels(xd), Jpx, self._param_jacobian(xd, Jd)

    def valid_normalized(self, xy: np.ndarray, _J=None) -> np.ndarray:
        """True where normalized coordinates lie in the one-to-one part of the model (no image check)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        with np.errstate(invalid="ignore", over="ignore"):
            ok = _finite2(xy)
            r2 = xy[:, 0] ** 2 + xy[:, 1] ** 2
            if self.is_fisheye:
                th = np.arctan(np.sqrt(r2))
                ok &= th * th < self._fold_u
            elif self.has_distortion:
                ok &= r2 < self._fold_u
                d = self.distortion()
                if d[2] != 0 or d[3] != 0:
                    J = _J if _J is not None else _distort(self, xy, want_jacobian=True)[1]
                    ok &= (J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]) > 0
        return ok

    def project(self, points: np.ndarray, *, check_image: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) points in the camera frame (m) -> (pixels (N,2), valid (N,)).

        Invalid (NaN pixels, False): behind the camera, in the folded-back part of the distortion, or (with
        `check_image`) outside the image.
        """
        px, valid, _ = self.project_with_jacobian(points, check_image=check_image, want_jacobian=False)
        return px, valid

    def project_valid(self, points: np.ndarray, *, check_image: bool = True):
        """Same as `project` (the name Camera uses)."""
        return self.project(points, check_image=check_image)

    def project_with_jacobian(self, points, *, check_image: bool = True, want_jacobian: bool = True,
                              wrt_params: bool = False):
        """Projection and its Jacobians; NaN rows where invalid.

        Returns (pixels (N,2), valid (N,), d pixel/d point (N,2,3) or None) and, with `wrt_params=True`,
        a fourth item d pixel/d params (N,2,P) in the model's COLMAP parameter order (`param_names`).
        """
        P = np.asarray(points, float).reshape(-1, 3)
        z = P[:, 2]
        need_j = want_jacobian or wrt_params
        if not need_j and not self.has_distortion:
            return self._project_pinhole(P, check_image) + (None,)
        with np.errstate(divide="ignore", invalid="ignore"):
            valid = z > 0
            xy = P[:, :2] / z[:, None]
        xd, J, Jd = _distort(self, xy, want_jacobian=need_j, want_dist_jacobian=wrt_params)
        valid &= self.valid_normalized(xy, J)
        px = self._to_pixels(xd)
        if check_image:
            valid &= self.in_image(px)
        valid &= _finite2(px)
        px[~valid] = np.nan
        Jp = None
        if want_jacobian:
            fx, fy = self.intrinsics()[:2]
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                # d xy/d P = [[1/z, 0, -x/z], [0, 1/z, -y/z]] (x, y normalized)
                iz = (1.0 / z)[:, None] * np.array([fx, fy])[None, :]
                Jp = np.empty((P.shape[0], 2, 3))
                Jp[:, :, 0] = J[:, :, 0] * iz
                Jp[:, :, 1] = J[:, :, 1] * iz
                Jp[:, :, 2] = -(J[:, :, 0] * xy[:, 0:1] + J[:, :, 1] * xy[:, 1:2]) * iz
            Jp[~valid] = np.nan
        if not wrt_params:
            return px, valid, Jp
        Jpar = self._param_jacobian(xd, Jd)
        Jpar[~valid] = np.nan
        return px, valid, Jp, Jpar

    def unproject(self, pixels: np.ndarray, *, check_image: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(N,2) pixels -> (unit directions (N,3) in the camera frame, valid (N,)). NaN where it fails.

        Fails where no direction in the one-to-one part of the model reaches the pixel (or, with
        `check_image`, where the pixel is off the imager).
        """
        xy, valid = self._undistort_pixels(pixels, check_image)
        return _unit_dirs(xy, valid), valid

    def unproject_with_jacobian(self, pixels: np.ndarray, *, wrt_params: bool = False,
                                check_image: bool = False):
        """Unprojection and its Jacobians (implicit function theorem on the distortion map).

        Returns (unit directions (N,3), valid (N,), d direction/d pixel (N,3,2)) and, with `wrt_params=True`,
        d direction/d params (N,3,P). NaN rows where invalid.
        """
        xy, valid = self._undistort_pixels(pixels, check_image)
        dirs = _unit_dirs(xy, valid)
        n = xy.shape[0]
        if wrt_params:
            _, Jxy, Jpar = self.distort_with_jacobian(xy, wrt_params=True)
        else:
            _, Jxy = self.distort_with_jacobian(xy)
        with np.errstate(invalid="ignore", divide="ignore"):
            det = Jxy[:, 0, 0] * Jxy[:, 1, 1] - Jxy[:, 0, 1] * Jxy[:, 1, 0]
            inv = np.empty_like(Jxy)
            inv[:, 0, 0] = Jxy[:, 1, 1] / det
            inv[:, 1, 1] = Jxy[:, 0, 0] / det
            inv[:, 0, 1] = -Jxy[:, 0, 1] / det
            inv[:, 1, 0] = -Jxy[:, 1, 0] / det
            v = np.concatenate([xy, np.ones((n, 1))], axis=1)
            nv = np.linalg.norm(v, axis=1)
            # d(v/|v|)/dv = (I - d d^T)/|v|; v depends on xy through its first two components
            dd_dv = (np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]) / nv[:, None, None]
            dd_dxy = dd_dv[:, :, :2]
            Jpx = np.einsum("nij,njk->nik", dd_dxy, inv)
        Jpx[~valid] = np.nan
        if not wrt_params:
            return dirs, valid, Jpx
        with np.errstate(invalid="ignore"):
            Jp = -np.einsum("nij,njk->nik", Jpx, Jpar)
        Jp[~valid] = np.nan
        return dirs, valid, Jpx, Jp

    def in_image(self, px: np.ndarray) -> np.ndarray:
        """True where pixels fall on the imager ([-0.5, width-0.5] x [-0.5, height-0.5])."""
        px = np.asarray(px, float).reshape(-1, 2)
        with np.errstate(invalid="ignore"):
            return ((px[:, 0] >= -0.5) & (px[:, 0] <= self.width - 0.5)
                    & (px[:, 1] >= -0.5) & (px[:, 1] <= self.height - 0.5))

    def valid_image_fraction(self, grid: tuple[int, int] = (65, 49)) -> float:
        """Fraction of a regular grid over the imager whose pixels some valid direction reaches.

        1.0 for a healthy model; less where the distortion folds back inside the image (an over-fitted or
        wrongly converged calibration: the corners then have no ray).
        """
        gx, gy = np.meshgrid(np.linspace(-0.5, self.width - 0.5, grid[0]),
                             np.linspace(-0.5, self.height - 0.5, grid[1]))
        _, ok = self.unproject(np.c_[gx.ravel(), gy.ravel()])
        return float(ok.mean())

    def with_params(self, params) -> "LensModel":
        return LensModel(self.name, np.asarray(params, float), self.width, self.height)

    def to_dict(self) -> dict:
        return {"model": self.name, "parameters": self.params.tolist(), "width": self.width,
                "height": self.height}

    @classmethod
    def from_dict(cls, d: dict, source: str = "lens model") -> "LensModel":
        """Inverse of `to_dict` (COLMAP names; `bubblebox_cal.geometry.lenses.lens_from_dict` takes any)."""
        _check_lens_dict(d, source)
        try:
            return cls(str(d["model"]), d["parameters"], d["width"], d["height"])
        except LensModelError as e:
            raise LensModelError(f"{source}: {e}") from None

    # -- internals
    def _project_pinhole(self, P, check_image):
        """`project` without distortion, in few whole-array operations (same arithmetic: bit-identical)."""
        fx, fy, cx, cy = self.intrinsics()
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            u = P[:, 0] / z         # column by column: numpy is slow on (N, 2) x (2,) broadcasts
            u *= fx
            u += cx
            v = P[:, 1] / z
            v *= fy
            v += cy
            px = np.stack([u, v], axis=1)
            valid = z > 0
            if check_image:
                valid &= (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)
            else:
                valid &= np.isfinite(px).all(1)
        if not valid.all():
            px[~valid] = np.nan
        return px, valid

    def _to_pixels(self, xd: np.ndarray) -> np.ndarray:
        fx, fy, cx, cy = self.intrinsics()
        return np.stack([fx * xd[:, 0] + cx, fy * xd[:, 1] + cy], axis=1)

    def _param_jacobian(self, xd: np.ndarray, Jd) -> np.ndarray:
        """d pixel/d params (N,2,P) from distorted normalized coordinates and d xd/d distortion (N,2,D)."""
        ifx, ify, icx, icy, sp, sd = _LAYOUT[self.name]
        n = xd.shape[0]
        J = np.zeros((n, 2, self.n_params))
        J[:, 0, ifx] += xd[:, 0]
        J[:, 1, ify] += xd[:, 1]
        J[:, 0, icx] = 1.0
        J[:, 1, icy] = 1.0
        if sp.stop > sp.start:
            fx, fy = self.intrinsics()[:2]
            J[:, 0, sp] = fx * Jd[:, 0, sd]
            J[:, 1, sp] = fy * Jd[:, 1, sd]
        return J

    def _undistort_pixels(self, pixels, check_image: bool):
        px = np.asarray(pixels, float).reshape(-1, 2)
        fx, fy, cx, cy = self.intrinsics()
        xd = np.stack([(px[:, 0] - cx) / fx, (px[:, 1] - cy) / fy], axis=1)
        xy, valid = _undistort(self, xd)
        if check_image:
            valid &= self.in_image(px)
        xy[~valid] = np.nan
        return xy, valid


def _check_lens_dict(d, source: str) -> None:
    if not isinstance(d, dict):
        raise LensModelError(f"{source}: expected a mapping with model, parameters, width, height; got "
                             f"{type(d).__name__}")
    for k in ("model", "parameters", "width", "height"):
        if k not in d:
            raise LensModelError(f"{source}: missing field {k!r} (a lens needs model, parameters, width, "
                                 "height)")


def _image_size(width, height, name) -> tuple[int, int]:
    out = []
    for label, v in (("width", width), ("height", height)):
        try:
            f = float(v)
        except (TypeError, ValueError, OverflowError):
            raise LensModelError(f"lens model {name}: image {label} must be a positive integer, got {v!r}") \
                from None
        if isinstance(v, bool) or not np.isfinite(f) or f != int(f) or f <= 0 or f > 1_000_000:
            raise LensModelError(f"lens model {name}: image {label} must be a positive integer (pixels), "
                                 f"got {v!r}")
        out.append(int(f))
    return out[0], out[1]


def _finite2(a: np.ndarray) -> np.ndarray:
    """Rows of an (N, 2) array with both entries finite (column-wise: numpy's axis=1 reductions over two
    columns cost more than the arithmetic they check)."""
    return np.isfinite(a[:, 0]) & np.isfinite(a[:, 1])


def _abs_sum2(a: np.ndarray) -> np.ndarray:
    return np.abs(a[:, 0]) + np.abs(a[:, 1])


def _unit_dirs(xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    v = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    with np.errstate(invalid="ignore"):
        v /= np.sqrt(xy[:, 0] * xy[:, 0] + xy[:, 1] * xy[:, 1] + 1.0)[:, None]
    v[~valid] = np.nan
    return v


# ---------------------------------------------------------------------------------------------- distortion
def _smallest_positive_root(coeffs_low_first) -> float:
    """Smallest positive real root of a polynomial given lowest power first (inf if none)."""
    c = np.trim_zeros(np.asarray(coeffs_low_first, float), "b")
    if c.size <= 1:
        return float("inf")
    roots = np.polynomial.polynomial.polyroots(c)
    real = roots[np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))].real
    real = real[real > 0]
    return float(real.min()) if real.size else float("inf")


def _fold_u(m: LensModel) -> float:
    """r² (theta² for fisheye) where the radial map first stops increasing (or the denominator vanishes)."""
    if not m.has_distortion:
        return float("inf")
    d = m.distortion()
    if m.is_fisheye:
        k1, k2, k3, k4 = d
        # d theta_d / d theta = 1 + 3k1 t + 5k2 t² + 7k3 t³ + 9k4 t⁴, t = theta²
        t = _smallest_positive_root([1.0, 3 * k1, 5 * k2, 7 * k3, 9 * k4])
        return min(t, (np.pi / 2) ** 2)
    k1, k2, p1, p2, k3, k4, k5, k6 = d
    P = np.polynomial.polynomial
    a = np.array([1.0, k1, k2, k3])
    b = np.array([1.0, k4, k5, k6])
    u = np.array([0.0, 1.0])
    # d(r a/b)/dr * b² = (a + 2u a') b - 2u a b'  (polynomial in u = r²)
    num = P.polysub(P.polymul(P.polyadd(a, 2 * P.polymul(u, P.polyder(a))), b),
                    2 * P.polymul(u, P.polymul(a, P.polyder(b))))
    return min(_smallest_positive_root(num), _smallest_positive_root(b))


def _distort(m: LensModel, xy: np.ndarray, want_jacobian: bool, want_dist_jacobian: bool = False):
    """Normalized (N,2) -> distorted normalized (N,2), d(distorted)/d(xy) (N,2,2) or None, and
    d(distorted)/d(OpenCV distortion vector) (N,2,D) or None."""
    x, y = xy[:, 0], xy[:, 1]
    n = xy.shape[0]
    J = Jd = None
    if not m.has_distortion:
        if want_jacobian:
            J = np.zeros((n, 2, 2))
            J[:, 0, 0] = 1.0
            J[:, 1, 1] = 1.0
        if want_dist_jacobian:
            Jd = np.zeros((n, 2, 0))
        return xy.copy(), J, Jd
    d = m.distortion()
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if m.is_fisheye:
            return _distort_fisheye(d, xy, want_jacobian, want_dist_jacobian)
        k1, k2, p1, p2, k3, k4, k5, k6 = (float(v) for v in d)
        if not want_dist_jacobian and n >= COMPILED_MIN_POINTS:
            from bubblebox_cal.geometry.lenses import _distort_kernel  # lazy: numba's import is ~0.3 s

            out = np.empty((n, 2))
            J = np.empty((n, 2, 2)) if want_jacobian else np.empty((0, 2, 2))
            _distort_kernel.distort(np.ascontiguousarray(xy, dtype=float), k1, k2, p1, p2, k3, k4, k5, k6,
                                    want_jacobian, out, J)
            return out, (J if want_jacobian else None), None
        r2 = x * x + y * y
        a = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        b = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        rad = a / b
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        if want_jacobian:
            da = k1 + r2 * (2 * k2 + 3 * k3 * r2)
            db = k4 + r2 * (2 * k5 + 3 * k6 * r2)
            drad = (da * b - a * db) / (b * b)  # d rad / d r2
            J = np.empty((n, 2, 2))
            J[:, 0, 0] = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
            J[:, 0, 1] = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
            J[:, 1, 0] = J[:, 0, 1]
            J[:, 1, 1] = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
        if want_dist_jacobian:
            r4 = r2 * r2
            r6 = r4 * r2
            ib = 1.0 / b
            arb = -a * ib * ib
            # d rad / d (k1, k2, k3, k4, k5, k6)
            drk = np.stack([r2 * ib, r4 * ib, r6 * ib, r2 * arb, r4 * arb, r6 * arb], axis=1)
            Jd = np.zeros((n, 2, 8))
            for col, j in zip((0, 1, 4, 5, 6, 7), range(6)):
                Jd[:, 0, col] = x * drk[:, j]
                Jd[:, 1, col] = y * drk[:, j]
            Jd[:, 0, 2] = 2 * x * y
            Jd[:, 1, 2] = r2 + 2 * y * y
            Jd[:, 0, 3] = r2 + 2 * x * x
            Jd[:, 1, 3] = 2 * x * y
    return np.stack([xd, yd], axis=1), J, Jd


def _distort_fisheye(d, xy, want_jacobian, want_dist_jacobian):
    k1, k2, k3, k4 = d
    x, y = xy[:, 0], xy[:, 1]
    n = xy.shape[0]
    r2 = x * x + y * y
    r = np.sqrt(r2)
    th = np.arctan(r)
    th2 = th * th
    thd = th * (1 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4))))
    # s = theta_d / r and (ds/dr)/r; a series near the axis avoids the cancellation in the closed form
    small = r < 1e-4
    c1 = k1 - 1.0 / 3.0
    c2 = 0.2 - k1 + k2
    s = np.where(small, 1 + r2 * (c1 + r2 * c2), thd / np.where(small, 1.0, r))
    out = xy * s[:, None]
    J = Jd = None
    if want_jacobian:
        dthd = 1 + th2 * (3 * k1 + th2 * (5 * k2 + th2 * (7 * k3 + th2 * 9 * k4)))
        rs = np.where(small, 1.0, r)
        ds_dr_over_r = np.where(small, 2 * c1 + 4 * c2 * r2, (dthd / (1 + r2) * rs - thd) / rs**3)
        J = np.empty((n, 2, 2))
        J[:, 0, 0] = s + x * x * ds_dr_over_r
        J[:, 0, 1] = x * y * ds_dr_over_r
        J[:, 1, 0] = J[:, 0, 1]
        J[:, 1, 1] = s + y * y * ds_dr_over_r
    if want_dist_jacobian:
        th_over_r = np.where(small, 1 - r2 / 3.0, th / np.where(small, 1.0, r))
        Jd = np.empty((n, 2, 4))
        t = th_over_r
        for j in range(4):
            t = t * th2  # theta^(2j+2) * theta/r = theta^(2j+3)/r
            Jd[:, 0, j] = x * t
            Jd[:, 1, j] = y * t
    return out, J, Jd


def _radial_map(m: LensModel, r: np.ndarray):
    """1-D radial map and its derivative: rational r -> r a/b; fisheye theta -> theta_d."""
    d = m.distortion()
    if m.is_fisheye:
        k1, k2, k3, k4 = d
        t2 = r * r
        g = r * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        dg = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        return g, dg
    k1, k2, _, _, k3, k4, k5, k6 = d
    u = r * r
    a = 1 + u * (k1 + u * (k2 + u * k3))
    b = 1 + u * (k4 + u * (k5 + u * k6))
    da = k1 + u * (2 * k2 + 3 * k3 * u)
    db = k4 + u * (2 * k5 + 3 * k6 * u)
    g = r * a / b
    dg = a / b + 2 * u * (da * b - a * db) / (b * b)
    return g, dg


def _solve_radial(m: LensModel, target: np.ndarray, hi: float, iterations: int = 100):
    """Solve g(r) = target on [0, hi] where g is increasing: Newton safeguarded by bisection. NaN if none."""
    target = np.asarray(target, float)
    ok = np.isfinite(target) & (target >= 0)
    g_hi, _ = _radial_map(m, np.array([hi]))
    ok &= target <= g_hi[0]
    lo_b = np.zeros_like(target)
    hi_b = np.full_like(target, hi)
    r = np.where(ok, np.minimum(target, hi), 0.0)
    dx = np.full_like(target, hi)      # last step
    dx_old = np.full_like(target, hi)  # the step before
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for _ in range(iterations):
            g, dg = _radial_map(m, r)
            f = g - target
            lo_b = np.where(f < 0, r, lo_b)
            hi_b = np.where(f > 0, r, hi_b)
            rn = r - f / dg
            # bisect when Newton leaves the bracket or would not shrink faster than bisection did two steps
            # ago (Numerical Recipes' rtsafe rule; stops Newton's two-cycles on strongly curved maps)
            bis = ~((rn >= lo_b) & (rn <= hi_b)) | (np.abs(2 * f) > np.abs(dx_old * dg))
            rn = np.where(bis, 0.5 * (lo_b + hi_b), rn)
            step = np.abs(rn - r)
            dx_old, dx = dx, np.where(step > 0, step, dx)
            r = rn
            if not np.any(ok & (step > _STEP_TOL * (1 + r))):
                break
        g, _ = _radial_map(m, r)
        ok &= np.abs(g - target) <= _RESID_TOL * (1 + target)
    return np.where(ok, r, np.nan), ok


def _undistort(m: LensModel, xd: np.ndarray, iterations: int = 50):
    """Distorted normalized (N,2) -> normalized (N,2), valid (N,).

    The radial part is inverted by safeguarded 1-D Newton inside the one-to-one radius; tangential terms
    are then removed by 2-D Newton with the analytic Jacobian, started from the radial solution.
    """
    ok_in = _finite2(xd)
    if not m.has_distortion:
        xy = xd.copy()
        xy[~ok_in] = np.nan
        return xy, ok_in
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        rd = np.hypot(xd[:, 0], xd[:, 1])
        if m.is_fisheye:
            th_hi = np.sqrt(m._fold_u)
            # stay strictly below 90 degrees: theta = pi/2 is a point at infinity in the image plane
            th_hi = min(th_hi, np.pi / 2 * (1 - 1e-12))
            th, ok = _solve_radial(m, rd, th_hi)
            r = np.tan(th)
        else:
            r_hi = min(np.sqrt(m._fold_u), _R_CAP)
            r, ok = _solve_radial(m, rd, r_hi * (1 - 1e-12) if np.isfinite(m._fold_u) else r_hi)
        small = rd < 1e-300
        scale = np.where(small, 1.0, r / np.where(small, 1.0, rd))
        if m.is_fisheye:
            # near the axis r/rd -> 1 (theta_d ~ theta ~ r)
            scale = np.where(rd < 1e-8, 1.0, scale)
        xy = xd * scale[:, None]
        ok &= ok_in
        d = m.distortion()
        if not m.is_fisheye and (d[2] != 0 or d[3] != 0):
            u_lim = m._fold_u * (1 - 1e-9)
            if np.isfinite(u_lim):
                # the radial solve fails where tangential terms push the pixel past the radial maximum:
                # start those just inside the fold radius, along the pixel's direction
                start = xd * (np.sqrt(u_lim) * 0.999 / np.where(small, 1.0, rd))[:, None]
                xy = np.where(ok[:, None], xy, np.where((rd > 0)[:, None], start, xd))
            else:
                xy = np.where(ok[:, None], xy, xd)
            act = np.nonzero(_finite2(xy))[0]  # points still iterating
            for _ in range(iterations):
                if act.size == 0:
                    break
                xa = xy[act]
                f, J, _ = _distort(m, xa, want_jacobian=True)
                res = f - xd[act]
                det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
                step = np.stack([(J[:, 1, 1] * res[:, 0] - J[:, 0, 1] * res[:, 1]) / det,
                                 (-J[:, 1, 0] * res[:, 0] + J[:, 0, 0] * res[:, 1]) / det], axis=1)
                stuck = np.zeros(act.size, bool)
                if np.isfinite(u_lim):
                    # damped: a step that would leave the one-to-one disc goes half way to its edge
                    new = xa - step
                    out = (new[:, 0] ** 2 + new[:, 1] ** 2) >= u_lim
                    if out.any():
                        so, xo = step[out], xa[out]
                        a = (so * so).sum(axis=1)
                        b = -2 * (xo * so).sum(axis=1)
                        c = (xo * xo).sum(axis=1) - u_lim
                        t = 0.5 * (-b + np.sqrt(np.maximum(b * b - 4 * a * c, 0.0))) / (2 * a)
                        step[out] *= t[:, None]
                        # pinned at the edge (no preimage inside): stop iterating those
                        stuck[np.nonzero(out)[0][(t < 1e-9) | (c > -1e-10 * u_lim)]] = True
                xa = xa - step
                xy[act] = xa
                # done when the step is at rounding level (near the fold the Jacobian is ill-conditioned
                # and steps plateau at ~1e-15) or the residual already is
                moving = ((_abs_sum2(step) > 10 * _STEP_TOL * (1 + _abs_sum2(xa)))
                          & (_abs_sum2(res) > _STEP_TOL * (1 + _abs_sum2(xd[act]))))
                act = act[moving & ~stuck & _finite2(step)]
            ok = ok_in.copy()
        f, _, _ = _distort(m, xy, want_jacobian=False)
        ok &= _finite2(xy)
        e = np.abs(f - xd)
        ok &= np.maximum(e[:, 0], e[:, 1]) <= _RESID_TOL * (1 + rd)
        ok &= m.valid_normalized(xy)
    xy[~ok] = np.nan
    return xy, ok
