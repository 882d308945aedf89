"""Caustic-size check: is a refractive camera close enough to a perspective one? (paper §2.2.2)

Three plain functions over a `Camera` (camera frame, OpenCV axes, metres):

- `caustic(camera)`: the caustic of the camera's ray family over the image — the envelope of the rays in
  water. For a ray family X(u, v, t) = o(u, v) + t d(u, v) over the pixels (u, v) the envelope is where
  det[dX/du, dX/dv, d] = 0, a quadratic a t² + b t + c = 0 per ray (a = det[d_u, d_v, d],
  b = det[o_u, d_v, d] + det[d_u, o_v, d], c = det[o_u, o_v, d]); its two roots are the two caustic sheets.
  For an axial camera (flat port, dome) one sheet is the stretch of the axis where the rays cross it
  (sagittal), the other the off-axis (tangential) surface of Treibitz et al. (PAMI 2012). The pixel derivatives
  are central differences of the closed-form back-projection. A single-viewpoint camera has a double root at
  its centre: zero caustic. The axis is found from the rays alone (the line meeting all of them, least squares
  in Plücker coordinates), and the caustic is reported as its extent along the axis and away from it.
- `fit_perspective(camera, z_range)`: the best perspective approximation — a pinhole with OpenCV distortion
  (OPENCV or FULL_OPENCV) plus a rigid shift/rotation of its centre (the "virtual centre") — fitted by least
  squares (scipy, analytic Jacobian) to pixel <-> 3D-point pairs on the refractive rays over the working range.
  The working range is a depth range: points at camera-frame z in [z_min, z_max], i.e. planes parallel to the
  image plane, as the corridor's walls are.
- `check(camera, z_range)`: both, the reprojection and 3D errors over the image and range, the volume error of a
  5 mm bubble, and the verdict against a threshold on the worst reprojection error (px).
`water_effect(...)` gives the error of keeping a tank calibration at depth.
"""
from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
from scipy.optimize import least_squares

from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_core.errors import InputError

PERSPECTIVE_OK = "perspective-ok"
REFRACTIVE_REQUIRED = "refractive-required"
# Default verdict threshold on the worst reprojection error of the best perspective model, pixels: about the
# corner-localisation noise of a good board calibration (0.1-0.3 px RMS). Below it the model error hides in the
# calibration's own noise; above it, it is a systematic error a perspective calibration cannot remove.
DEFAULT_THRESHOLD_PX = 0.2
PRIOR_STEPS_PX = (0.0, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0)   # see fit_perspective
FIT_MODELS = ("PINHOLE", "RADIAL", "OPENCV", "FULL_OPENCV")
_FULL = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
_FREE = {  # which of _FULL each fitted model frees
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "RADIAL": ("fx", "fy", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": _FULL,
}


# ------------------------------------------------------------------------------------------------- sampling
def image_box(width: int, height: int, roi=None) -> tuple[float, float, float, float]:
    """The pixel box (u0, v0, u1, v1) checked: the whole image (pixel centres 0..W-1, 0..H-1) or `roi`."""
    if roi is None:
        return 0.0, 0.0, width - 1.0, height - 1.0
    u0, v0, u1, v1 = (float(x) for x in roi)
    if not (0 <= u0 < u1 <= width - 1 and 0 <= v0 < v1 <= height - 1):
        raise InputError(f"region of interest {u0:g}:{v0:g}:{u1:g}:{v1:g} px must satisfy 0 <= u0 < u1 <= "
                         f"{width - 1} and 0 <= v0 < v1 <= {height - 1}")
    return u0, v0, u1, v1


def grid_shape(width: int, height: int, n: int = 41, roi=None) -> tuple[int, int]:
    """(rows, cols) of `pixel_grid(width, height, n, roi)`."""
    u0, v0, u1, v1 = image_box(width, height, roi)
    w, h = u1 - u0, v1 - v0
    nu = n if w >= h else max(3, round(n * w / h))
    nv = n if h >= w else max(3, round(n * h / w))
    return nv, nu


def pixel_grid(width: int, height: int, n: int = 41, roi=None) -> np.ndarray:
    """(rows*cols, 2) pixels on a regular grid over the image (or the box `roi` = (u0, v0, u1, v1)), corners
    included: n points along the longer side, proportionally fewer (at least 3) along the shorter one."""
    u0, v0, u1, v1 = image_box(width, height, roi)
    nv, nu = grid_shape(width, height, n, roi)
    u, v = np.meshgrid(np.linspace(u0, u1, nu), np.linspace(v0, v1, nv))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def points_at_depths(camera: Camera, pixels: np.ndarray, depths: np.ndarray):
    """3D points (camera frame) on the rays of `pixels` at camera-frame depths z = `depths`.

    Returns (pixels (N*K,2), points (N*K,3), depth (N*K,), valid (N*K,)), pixel-major. Invalid: the pixel has no
    ray, or the depth lies inside the housing (before the ray leaves the last surface).
    """
    px = np.asarray(pixels, float).reshape(-1, 2)
    z = np.asarray(depths, float).reshape(-1)
    o, d, ok = camera.backproject_valid(px)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (z[None, :] - o[:, 2:3]) / d[:, 2:3]                  # (N, K)
    valid = ok[:, None] & np.isfinite(t) & (t >= 0)
    X = o[:, None, :] + t[..., None] * d[:, None, :]
    X[~valid] = np.nan
    K = z.size
    return (np.repeat(px, K, axis=0), X.reshape(-1, 3), np.tile(z, px.shape[0]), valid.reshape(-1))


# -------------------------------------------------------------------------------------------------- caustic
@dataclasses.dataclass(frozen=True)
class Caustic:
    """Caustic points of both sheets (M,3, camera frame, m), with their coordinates along and away from the
    axis. `axial` is measured from the foot of the projection centre on the axis, positive along the viewing
    direction. `axis_rms_m` is the RMS distance of the rays from the axis (0 for an axial camera)."""
    points: np.ndarray
    axial: np.ndarray
    radial: np.ndarray
    sheet: np.ndarray           # 0: the root nearer the axis (sagittal for axial cameras), 1: the other
    pixels: np.ndarray          # (M,2) pixel of each caustic point
    axis_point: np.ndarray
    axis_direction: np.ndarray
    axis_rms_m: float

    @property
    def axial_extent_m(self) -> float:
        a = self.axial[np.isfinite(self.axial)]
        return float(a.max() - a.min()) if a.size else 0.0

    @property
    def radial_extent_m(self) -> float:
        r = self.radial[np.isfinite(self.radial)]
        return float(r.max()) if r.size else 0.0


def _det3(a, b, c):
    return np.einsum("ni,ni->n", a, np.cross(b, c))


def ray_axis(origins: np.ndarray, directions: np.ndarray):
    """The line meeting all rays best (least squares on Plücker reciprocal products).

    Returns (point on the axis closest to the projection centre (3,), unit direction with z >= 0 (3,),
    RMS distance of the rays from the axis (m)). For a central camera any line through the centre qualifies;
    one of them is returned.
    """
    o = np.asarray(origins, float)
    d = np.asarray(directions, float)
    m = np.cross(o, d)
    L = max(float(np.sqrt(np.mean(np.sum(o * o, axis=1)))), 1e-9)
    A = np.concatenate([m / L, d], axis=1)   # row · (l, L·lbar) = m·l + d·lbar: the reciprocal product
    _, _, Vt = np.linalg.svd(A, full_matrices=False)
    x = Vt[-1]
    l, lbar = x[:3], x[3:] * L
    nl = np.linalg.norm(l)
    l, lbar = l / nl, lbar / nl
    lbar = lbar - (lbar @ l) * l              # enforce the Plücker constraint l · lbar = 0
    p = np.cross(l, lbar)                     # the point of the line closest to the origin
    if l[2] < 0:
        l = -l
    # distance between each ray and the axis (skew lines)
    c = np.cross(d, l)
    cn = np.linalg.norm(c, axis=1)
    w = o - p
    with np.errstate(invalid="ignore", divide="ignore"):
        dist = np.where(cn > 1e-12, np.abs(np.einsum("ni,ni->n", w, c)) / cn,
                        np.linalg.norm(np.cross(w, l), axis=1))
    return p, l, float(np.sqrt(np.mean(dist ** 2)))


def caustic(camera: Camera, n: int = 41, step_px: float = 0.25, roi=None) -> Caustic:
    """Caustic of `camera` over a grid of n x n' pixels of the image or of `roi` (see the module docstring)."""
    px = pixel_grid(camera.width, camera.height, n, roi)
    h = float(step_px)
    du, dv = np.array([h, 0.0]), np.array([0.0, h])
    stack = np.concatenate([px, px + du, px - du, px + dv, px - dv])
    o, d, ok = camera.backproject_valid(stack)
    # the same line, re-anchored at its point closest to the projection centre: exactly 0 for central cameras
    o = o - np.einsum("ni,ni->n", o, d)[:, None] * d
    N = px.shape[0]
    o0, o_pu, o_mu, o_pv, o_mv = np.split(o, 5)
    d0, d_pu, d_mu, d_pv, d_mv = np.split(d, 5)
    valid = np.all(np.split(ok, 5), axis=0)
    o_u, o_v = (o_pu - o_mu) / (2 * h), (o_pv - o_mv) / (2 * h)
    d_u, d_v = (d_pu - d_mu) / (2 * h), (d_pv - d_mv) / (2 * h)
    a = _det3(d_u, d_v, d0)
    b = _det3(o_u, d_v, d0) + _det3(d_u, o_v, d0)
    c = _det3(o_u, o_v, d0)
    disc = b * b - 4 * a * c
    # a double root (central camera) may come out a rounding error below zero
    disc = np.where((disc < 0) & (disc > -1e-9 * b * b), 0.0, disc)
    real = valid & (disc >= 0) & (a != 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = -0.5 * (b + np.copysign(np.sqrt(np.maximum(disc, 0.0)), b))
        t1 = np.where(q != 0, q / a, 0.0)
        t2 = np.where(q != 0, c / q, 0.0)
    t = np.stack([t1, t2], axis=1)                                   # (N, 2)
    X = o0[:, None, :] + t[..., None] * d0[:, None, :]               # (N, 2, 3)
    X[~real] = np.nan

    if valid.sum() < 3:
        raise InputError(f"caustic: only {int(valid.sum())} of {N} grid pixels have a ray in the outer medium "
                         "(total internal reflection or the lens model fails everywhere)")
    p, l, rms = ray_axis(o0[valid], d0[valid])
    foot = p                                                         # the axis point closest to the centre
    rel = X - foot
    axial = rel @ l
    radial = np.linalg.norm(rel - axial[..., None] * l, axis=-1)
    order = np.argsort(radial, axis=1)                               # sheet 0 = nearer the axis
    rows = np.arange(N)[:, None]
    X, axial, radial = X[rows, order], axial[rows, order], radial[rows, order]
    keep = np.isfinite(axial)
    sheet = np.broadcast_to(np.arange(2), (N, 2))
    return Caustic(points=X[keep], axial=axial[keep], radial=radial[keep], sheet=sheet[keep],
                   pixels=np.broadcast_to(px[:, None, :], (N, 2, 2))[keep], axis_point=foot, axis_direction=l,
                   axis_rms_m=rms)


def treibitz_thin_port_caustic(r_interface: np.ndarray, distance: float, n: float):
    """Closed-form caustic of a thin flat interface (Treibitz, Schechner, Kunz, Singh, PAMI 2012).

    A camera at distance `distance` (m) behind a thin flat interface to a medium of relative index `n`; a ray
    crossing the interface at radius `r_interface` from the axis touches the (tangential) caustic at
    radius -(1 - 1/n²) r³/d² (the minus: on the far side of the axis) and at axial position
    d - d n [1 + (1 - 1/n²) r²/d²]^(3/2) from the projection centre (negative: behind the camera).
    Returns (radial (signed), axial) in metres.
    """
    r = np.asarray(r_interface, float)
    d = float(distance)
    e = 1.0 - 1.0 / (n * n)
    return -e * r ** 3 / d ** 2, d - d * n * (1.0 + e * (r / d) ** 2) ** 1.5


# ------------------------------------------------------------------------------------ perspective fitting
@dataclasses.dataclass(frozen=True)
class PerspectiveFit:
    """The best perspective camera: `lens` in a virtual frame V with `virtual_from_camera` (4x4)."""
    lens: LensModel
    virtual_from_camera: np.ndarray
    cost_rms_px: float
    nfev: int
    prior_px: float = 0.0

    @property
    def virtual_centre(self) -> np.ndarray:
        """The perspective model's projection centre in the camera frame (m)."""
        R, t = self.virtual_from_camera[:3, :3], self.virtual_from_camera[:3, 3]
        return -R.T @ t

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N,3) camera-frame points -> (N,2) pixels of the perspective model (no image-bounds check)."""
        Xv = np.asarray(points, float) @ self.virtual_from_camera[:3, :3].T + self.virtual_from_camera[:3, 3]
        px, _ = self.lens.project(Xv, check_image=False)
        return px

    def backproject(self, pixels: np.ndarray):
        """(N,2) pixels -> (origins (N,3), unit directions (N,3)) in the camera frame; NaN where it fails."""
        dv, ok = self.lens.unproject(pixels)
        R = self.virtual_from_camera[:3, :3]
        d = dv @ R  # R^T dv, row-wise
        o = np.broadcast_to(self.virtual_centre, d.shape).copy()
        o[~ok] = np.nan
        return o, d


def _full_params(lens: LensModel) -> np.ndarray:
    fx, fy, cx, cy = lens.intrinsics()
    return np.r_[fx, fy, cx, cy, lens.distortion()]


def _lens_from_full(model: str, p12: np.ndarray, width: int, height: int) -> LensModel:
    idx = [_FULL.index(k) for k in _FREE[model]]
    return LensModel(model, p12[idx], width, height)


def _dlt(points: np.ndarray, pixels: np.ndarray):
    """Normalized DLT: 3x4 P with pixel ~ P [X;1]; then K (RQ), virtual_from_camera (R, t)."""
    mX = points.mean(axis=0)
    sX = np.sqrt(3) / np.sqrt(np.mean(np.sum((points - mX) ** 2, axis=1)))
    mu = pixels.mean(axis=0)
    su = np.sqrt(2) / np.sqrt(np.mean(np.sum((pixels - mu) ** 2, axis=1)))
    T3 = np.diag([sX, sX, sX, 1.0])
    T3[:3, 3] = -sX * mX
    T2 = np.diag([su, su, 1.0])
    T2[:2, 2] = -su * mu
    Xh = np.c_[points, np.ones(len(points))] @ T3.T
    uh = np.c_[pixels, np.ones(len(pixels))] @ T2.T
    n = len(points)
    A = np.zeros((2 * n, 12))
    A[0::2, 0:4] = Xh
    A[0::2, 8:12] = -uh[:, 0:1] * Xh
    A[1::2, 4:8] = Xh
    A[1::2, 8:12] = -uh[:, 1:2] * Xh
    P = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 4)
    P = np.linalg.inv(T2) @ P @ T3
    M = P[:, :3]
    if np.linalg.det(M) < 0:
        P, M = -P, -M
    K, R = _rq(M)
    t = np.linalg.solve(K, P[:, 3])
    return K / K[2, 2], R, t


def _rq(M):
    """RQ decomposition M = K R with K upper-triangular with positive diagonal, R a rotation."""
    Q, U = np.linalg.qr(np.flipud(M).T)
    K = np.flipud(np.fliplr(U.T))
    R = np.flipud(Q.T)
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R
    if np.linalg.det(R) < 0:
        R = -R
    return K, R


def fit_perspective(camera: Camera, z_range: tuple[float, float], model: str = "OPENCV", n: int = 31,
                    n_depths: int = 7, samples=None) -> PerspectiveFit:
    """Best perspective approximation of `camera` over camera-frame depths `z_range` (m).

    Fits a pinhole + distortion lens `model` (one of FIT_MODELS) and `virtual_from_camera` (rotation + the
    virtual-centre shift) to minimise the squared pixel error over an n x n' pixel grid x `n_depths` depths
    (or over `samples` = (pixels (N,2), points (N,3)) if given). Levenberg-Marquardt (scipy least_squares,
    MINPACK 'lm', x_scale='jac'), float64, analytic Jacobian (the lens model's own parameter Jacobian, the
    rotation through cv2.Rodrigues); started from a normalized DLT.

    The fit must stay in the one-to-one part of the lens model at every sample (the rational FULL_OPENCV model
    has a near-degenerate direction, numerator and denominator growing together, along which the optimum can
    drift until the image corners pass the model's fold radius). If it does not, it is repeated with a weak
    prior on the radial coefficients (PRIOR_STEPS_PX pixels of residual per unit coefficient, increasing) until
    it does; `prior_px` records the weight used (0: the plain least-squares optimum).
    """
    if model not in FIT_MODELS:
        raise InputError(f"perspective model {model!r} unknown; use one of {', '.join(FIT_MODELS)}")
    if samples is None:
        px, X, _, ok = points_at_depths(camera, pixel_grid(camera.width, camera.height, n),
                                        np.linspace(z_range[0], z_range[1], n_depths))
        px, X = px[ok], X[ok]
    else:
        px, X = (np.asarray(s, float) for s in samples)
    if len(px) < 12:
        raise InputError(f"only {len(px)} valid samples in the working range {z_range} m: the range must lie "
                         "outside the housing, in front of the camera")
    W, H = camera.width, camera.height
    for prior_px in PRIOR_STEPS_PX:
        fit = _fit_once(px, X, model, W, H, prior_px)
        e_px, e_3d = evaluate(fit, px, X)
        if np.all(np.isfinite(e_px) & np.isfinite(e_3d)):
            return fit
    return fit  # still folding: evaluate() reports the samples it cannot image (-> refractive-required)


def _fit_once(px, X, model, W, H, prior_px):
    sv = np.linalg.svd(X - X.mean(axis=0), compute_uv=False) if len(X) >= 6 else np.zeros(3)
    K, R0, t0 = _dlt(X, px) if sv[-1] > 1e-6 * sv[0] else (np.zeros((3, 3)), None, None)
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        # the DLT needs points off one plane: too few usable depths (the near end inside the housing, a camera
        # whose samples fold away) leave a plane of points that determines no pinhole
        depths = np.unique(np.round(X[:, 2], 6)).size
        raise InputError(f"perspective fit: the {len(X)} usable sample points lie at {depths} distinct depth(s) and "
                         "determine no pinhole camera; widen the range (--range NEAR:FAR inside the water) or use "
                         "more depths (--depths)")
    free = [_FULL.index(k) for k in _FREE[model]]
    p12 = np.zeros(12)
    p12[:4] = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    rvec0 = cv2.Rodrigues(R0)[0].ravel()
    x0 = np.r_[p12[free], rvec0, t0]
    nf = len(free)

    def unpack(x):
        p = np.zeros(12)
        p[free] = x[:nf]
        return p, x[nf:nf + 3], x[nf + 3:]

    def transform(x):
        p, rvec, t = unpack(x)
        R, dR = cv2.Rodrigues(rvec)
        Xv = X @ R.T + t
        return p, R, dR, Xv

    prior = np.array([i for i, k in enumerate(_FREE[model]) if k in ("k1", "k2", "k3", "k4", "k5", "k6")]
                     if prior_px > 0 else [], dtype=int)

    def residuals(x):
        p, _, _, Xv = transform(x)
        if not (p[0] > 0 and p[1] > 0):
            return np.full(2 * len(px) + prior.size, 1e6)
        xy = Xv[:, :2] / Xv[:, 2:3]
        r = (_lens_from_full("FULL_OPENCV", p, W, H).distort(xy) - px).ravel()
        return np.r_[r, prior_px * x[prior]] if prior.size else r

    def jacobian(x):
        p, R, dR, Xv = transform(x)
        z = Xv[:, 2:3]
        xy = Xv[:, :2] / z
        _, J_xy, J_par = _lens_from_full("FULL_OPENCV", p, W, H).distort_with_jacobian(xy, wrt_params=True)
        # d xy / d Xv = [[1/z, 0, -x/z], [0, 1/z, -y/z]]
        J_X = np.concatenate([J_xy / z[:, :, None], -(J_xy @ xy[:, :, None]) / z[:, :, None]], axis=2)
        J = np.empty((len(px), 2, x.size))
        J[:, :, :nf] = J_par[:, :, free]
        dR = dR.reshape(3, 3, 3)                  # dR[k] = dR / d rvec_k (row-major 3x3)
        for k in range(3):
            J[:, :, nf + k] = np.einsum("nij,nj->ni", J_X, X @ dR[k].T)
        J[:, :, nf + 3:] = J_X
        J = J.reshape(-1, x.size)
        if prior.size:
            Jp = np.zeros((prior.size, x.size))
            Jp[np.arange(prior.size), prior] = prior_px
            J = np.vstack([J, Jp])
        return J

    res = least_squares(residuals, x0, jac=jacobian, method="lm", x_scale="jac",
                        ftol=1e-10, xtol=1e-10, gtol=1e-10, max_nfev=400)
    p, rvec, t = unpack(res.x)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = t
    lens = _lens_from_full(model, p, W, H)
    return PerspectiveFit(lens=lens, virtual_from_camera=T,
                          cost_rms_px=float(np.sqrt(np.mean(res.fun[:2 * len(px)] ** 2) * 2)), nfev=int(res.nfev),
                          prior_px=float(prior_px))


def _point_ray_distance(points, origins, dirs):
    return np.linalg.norm(np.cross(points - origins, dirs), axis=1)


def evaluate(fit: PerspectiveFit, pixels: np.ndarray, points: np.ndarray):
    """Per-sample errors of the perspective model against the refractive truth pixel <-> point.

    Returns (reprojection error (N,) px, 3D error (N,) m = distance of the true point from the perspective ray
    of its pixel). NaN where the perspective model cannot project or back-project.
    """
    e_px = np.linalg.norm(fit.project(points) - pixels, axis=1)
    o, d = fit.backproject(pixels)
    return e_px, _point_ray_distance(points, o, d)


# ---------------------------------------------------------------------------------------- bubble volume
def bubble_volume_error(camera: Camera, fit: PerspectiveFit, depth: float, diameter: float = 0.005,
                        n: int = 9, centres_px: np.ndarray | None = None, margin: float = 0.05, roi=None):
    """Relative volume error of a bubble measured with the perspective model instead of the refractive truth.

    Method: a sphere of `diameter` (m) centred on the refractive ray of each of n x n' image positions at
    camera-frame depth `depth`. Its horizontal and vertical diameters are the distances between the rim points
    centre ± diameter/2 · x̂ and centre ± diameter/2 · ŷ; they are imaged through the refractive camera, the
    pixels back-projected with the perspective model and intersected with the plane z = depth (the bubble's
    depth known, e.g. from the orthogonal second camera), giving the measured diameters Dx, Dy. The Bubble Box
    sees the third axis with an identical camera at 90°, whose horizontal scale error is this camera's, so the
    measured volume is π/6 · Dx² · Dy and the relative error Dx² Dy / D³ - 1.
    The positions are an n x n' grid over the image (or `roi`) inset by `margin` (a fraction of its size, so
    that the whole bubble is in view), or `centres_px` (M,2) if given.
    Returns (relative errors (M,), pixels (M,2) of the bubble centres); NaN where a rim point is not imaged.
    """
    if centres_px is None:
        u0, v0, u1, v1 = image_box(camera.width, camera.height, roi)
        lo, size = np.array([u0, v0]), np.array([u1 - u0, v1 - v0])
        g = (pixel_grid(camera.width, camera.height, n, roi) - lo) / size
        centres_px = lo + (margin + (1 - 2 * margin) * g) * size
    centres_px = np.asarray(centres_px, float).reshape(-1, 2)
    _, C, _, ok = points_at_depths(camera, centres_px, np.array([depth]))
    r = diameter / 2
    offs = np.array([[r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0]])
    rim = (C[:, None, :] + offs[None]).reshape(-1, 3)
    rim_px = camera.project(rim)
    o, d = fit.backproject(rim_px)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (depth - o[:, 2]) / d[:, 2]
    M = (o + s[:, None] * d).reshape(-1, 4, 3)
    Dx = np.linalg.norm(M[:, 0] - M[:, 1], axis=1)
    Dy = np.linalg.norm(M[:, 2] - M[:, 3], axis=1)
    err = Dx * Dx * Dy / diameter ** 3 - 1.0
    err[~ok] = np.nan
    return err, centres_px


# ------------------------------------------------------------------------------------------------- check
@dataclasses.dataclass
class CausticCheck:
    """Everything the caustic check found. Lengths in metres, errors in pixels unless named otherwise."""
    verdict: str
    threshold_px: float
    z_range: tuple[float, float]
    model: str
    max_reprojection_error_px: float
    rms_reprojection_error_px: float
    max_3d_error_m: float
    rms_3d_error_m: float
    caustic: Caustic
    fit: PerspectiveFit
    error_map_px: np.ndarray       # (rows, cols) worst reprojection error over the range at each grid pixel
    error_map_3d_m: np.ndarray     # (rows, cols) worst 3D error over the range
    grid_pixels: np.ndarray        # (rows*cols, 2)
    bubble_depth_m: float
    bubble_diameter_m: float
    bubble_volume_error_max: float     # worst |relative volume error| over the image
    bubble_volume_error_centre: float  # relative volume error at the image centre (signed)
    invalid_samples: int
    samples: int                   # pixel x depth samples outside the housing (used)
    skipped_samples: int           # samples inside the housing (depth before the last surface)
    water: dict | None = None
    image_box: tuple = ()          # (u0, v0, u1, v1) px of the part of the image checked
    notes: list = dataclasses.field(default_factory=list)  # what else a person must know (e.g. a bad lens model)

    @property
    def caustic_axial_extent_m(self) -> float:
        return self.caustic.axial_extent_m

    @property
    def caustic_radial_extent_m(self) -> float:
        return self.caustic.radial_extent_m

    def to_dict(self) -> dict:
        f = self.fit
        d = {
            "verdict": self.verdict,
            "threshold_px": self.threshold_px,
            "range_m": list(self.z_range),
            "image_box_px": list(self.image_box),
            "max_reprojection_error_px": self.max_reprojection_error_px,
            "rms_reprojection_error_px": self.rms_reprojection_error_px,
            "max_3d_error_m": self.max_3d_error_m,
            "rms_3d_error_m": self.rms_3d_error_m,
            "caustic_axial_extent_m": self.caustic_axial_extent_m,
            "caustic_radial_extent_m": self.caustic_radial_extent_m,
            "caustic_axis_point_m": self.caustic.axis_point.tolist(),
            "caustic_axis_direction": self.caustic.axis_direction.tolist(),
            "caustic_axis_rms_m": self.caustic.axis_rms_m,
            "perspective_model": {"model": f.lens.name, "parameters": f.lens.params.tolist(), "prior_px": f.prior_px,
                                  "width": f.lens.width, "height": f.lens.height,
                                  "virtual_from_camera": f.virtual_from_camera.tolist(),
                                  "virtual_centre_m": f.virtual_centre.tolist()},
            "bubble": {"diameter_m": self.bubble_diameter_m, "depth_m": self.bubble_depth_m,
                       "volume_error_max": self.bubble_volume_error_max,
                       "volume_error_centre": self.bubble_volume_error_centre},
            "invalid_samples": self.invalid_samples,
            "samples": self.samples,
            "skipped_samples": self.skipped_samples,
        }
        if self.water is not None:
            d["water"] = self.water
        if self.notes:
            d["notes"] = list(self.notes)
        return _finite_or_none(d)


def check(camera: Camera, z_range: tuple[float, float], threshold_px: float = DEFAULT_THRESHOLD_PX,
          model: str = "OPENCV", n: int = 31, n_depths: int = 7, bubble_depth: float | None = None,
          bubble_diameter: float = 0.005, deploy_index: float | None = None, roi=None) -> CausticCheck:
    """The caustic-size check of `camera` over camera-frame depths `z_range` (m). See the module docstring.

    Verdict: "perspective-ok" when the worst reprojection error of the best perspective model over the image and
    the range is <= `threshold_px`, else "refractive-required" (also when some sample cannot be handled by the
    perspective model at all). The bubble sits at `bubble_depth` (default: the middle of the range).
    With `deploy_index`, `water` holds `water_effect` for deployment in water of that index. `roi`
    (u0, v0, u1, v1) px restricts everything (caustic, fit, errors, bubbles) to that part of the image.
    """
    z0, z1 = float(z_range[0]), float(z_range[1])
    if not (math.isfinite(z0) and math.isfinite(z1) and 0 < z0 < z1):
        raise InputError(f"working range {z0}:{z1} m: need 0 < near < far")
    if not threshold_px > 0:
        raise InputError(f"threshold {threshold_px} px: must be > 0")
    box = image_box(camera.width, camera.height, roi)
    grid = pixel_grid(camera.width, camera.height, n, roi)
    px, X, _, ok = points_at_depths(camera, grid, np.linspace(z0, z1, n_depths))
    if ok.sum() < 12:
        raise InputError(f"working range {z0}:{z1} m: fewer than 12 of {ok.size} samples lie outside the "
                         "housing; start the range beyond the port")
    fit = fit_perspective(camera, (z0, z1), model=model, samples=(px[ok], X[ok]))
    e_px, e_3d = evaluate(fit, px, X)
    e_px[~ok] = np.nan
    e_3d[~ok] = np.nan
    bad = ok & ~(np.isfinite(e_px) & np.isfinite(e_3d))
    rows, cols = grid_shape(camera.width, camera.height, n, roi)
    map_px = _nanmax_rows(e_px.reshape(-1, n_depths)).reshape(rows, cols)
    map_3d = _nanmax_rows(e_3d.reshape(-1, n_depths)).reshape(rows, cols)
    good = ok & ~bad
    max_px = float(np.max(e_px[good]))
    zb = 0.5 * (z0 + z1) if bubble_depth is None else float(bubble_depth)
    vol, _ = bubble_volume_error(camera, fit, zb, bubble_diameter, roi=roi)
    centre = np.array([[(box[0] + box[2]) / 2, (box[1] + box[3]) / 2]])
    vol_c = float(bubble_volume_error(camera, fit, zb, bubble_diameter, centres_px=centre)[0][0])
    verdict = PERSPECTIVE_OK if (max_px <= threshold_px and not bad.any()) else REFRACTIVE_REQUIRED
    return CausticCheck(
        verdict=verdict, threshold_px=float(threshold_px), z_range=(z0, z1), model=model,
        max_reprojection_error_px=max_px, rms_reprojection_error_px=float(np.sqrt(np.mean(e_px[good] ** 2))),
        max_3d_error_m=float(np.max(e_3d[good])), rms_3d_error_m=float(np.sqrt(np.mean(e_3d[good] ** 2))),
        caustic=caustic(camera, n=n, roi=roi), fit=fit, error_map_px=map_px, error_map_3d_m=map_3d, grid_pixels=grid,
        bubble_depth_m=zb, bubble_diameter_m=float(bubble_diameter),
        bubble_volume_error_max=float(np.nanmax(np.abs(vol))), bubble_volume_error_centre=vol_c,
        invalid_samples=int(bad.sum()), samples=int(ok.sum()), skipped_samples=int((~ok).sum()),
        water=None if deploy_index is None else water_effect(camera, deploy_index, (z0, z1), fit, n, n_depths, roi),
        image_box=box)


def _nanmax_rows(a: np.ndarray) -> np.ndarray:
    """Row-wise max ignoring NaN; NaN for all-NaN rows (no warning)."""
    fin = np.isfinite(a)
    out = np.max(np.where(fin, a, -np.inf), axis=1)
    out[~fin.any(axis=1)] = np.nan
    return out


# ------------------------------------------------------------------------------------------ water effect
def camera_in_water(camera: Camera, n_water: float) -> Camera:
    """`camera` with its water replaced by water of index `n_water`.

    The outer medium changes, and so does every flat-port layer whose index equals the old outer index: those
    are the water gaps of a flooded light path (the Bubble Box's water between port and corridor wall).
    """
    h = camera.housing
    if h is None:
        return camera
    if getattr(h, "kind", None) == "flat":
        from bubblebox_cal.geometry.housings.flat import FlatPort

        old = h.outer_index
        layers = [(t, n_water if abs(i - old) < 1e-12 else i) for t, i in h.layers]
        return Camera(camera.lens, FlatPort(h.normal, h.distance, layers, n_water, h.inner_index))
    return camera.with_outer_index(n_water)


def water_effect(camera: Camera, n_deploy: float, z_range: tuple[float, float], fit: PerspectiveFit | None = None,
                 n: int = 31, n_depths: int = 7, roi=None) -> dict:
    """Error of keeping a calibration made in the tank (the water of `camera`) in water of index `n_deploy`.

    Truth: `camera_in_water(camera, n_deploy)`. Two calibrations are kept unchanged: the refractive model itself
    (`refractive_*`: exact in the tank, wrong index at depth) and, if given, the perspective `fit` made in the
    tank (`perspective_*`). Samples: the usual pixel grid x depths over `z_range`, on the deployed rays.
    Errors: reprojection (px) of the true point by the kept model, and the distance (m) of the true point from
    the kept model's ray of its pixel.
    """
    deployed = camera_in_water(camera, n_deploy)
    px, X, _, ok = points_at_depths(deployed, pixel_grid(camera.width, camera.height, n, roi),
                                    np.linspace(z_range[0], z_range[1], n_depths))
    px, X = px[ok], X[ok]
    out = {"n_calibration": float(getattr(camera.housing, "outer_index", float("nan"))),
           "n_deployment": float(n_deploy), "samples": int(ok.sum())}
    kept_px, kept_ok = camera.project_valid(X)
    e_px = np.linalg.norm(kept_px - px, axis=1)
    o, d = camera.backproject(px)
    e_3d = _point_ray_distance(X, o, d)
    good = kept_ok & np.isfinite(e_3d)
    out.update(refractive_max_px=float(np.max(e_px[good])), refractive_rms_px=float(np.sqrt(np.mean(e_px[good] ** 2))),
               refractive_max_3d_m=float(np.max(e_3d[good])), refractive_invalid=int((~good).sum()))
    if fit is not None:
        p_px, p_3d = evaluate(fit, px, X)
        g = np.isfinite(p_px) & np.isfinite(p_3d)
        out.update(perspective_max_px=float(np.max(p_px[g])),
                   perspective_rms_px=float(np.sqrt(np.mean(p_px[g] ** 2))),
                   perspective_max_3d_m=float(np.max(p_3d[g])), perspective_invalid=int((~g).sum()))
    return out


def _finite_or_none(o):
    """JSON has no NaN/inf: replace them by None (null), recursively."""
    if isinstance(o, dict):
        return {k: _finite_or_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite_or_none(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o
