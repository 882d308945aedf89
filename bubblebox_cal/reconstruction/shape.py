"""3D bubble size from silhouettes (rig frame, metres).

Two methods:
- `ellipsoid_from_silhouettes` (paper §3.4, Fig. 10/15): each view's outer contour is sampled evenly, every
  sample is back-projected through the full refractive camera (`Rig.backproject`: rays in water) and an
  ellipsoid is fitted TANGENT to every ray -- the ellipsoid inscribed in the intersection of the viewing cones.
  See docs/bubble-shape.md for the residual, the priors and the two-view ambiguity.
- `silhouette_axes` (the first slice's moment method, kept for the pipeline): one axis vertical, the two
  horizontal axes across the two viewing directions, sizes from second moments of the filled silhouettes.
"""
from __future__ import annotations

import dataclasses
import warnings

import numpy as np
from scipy.optimize import least_squares

from bubblebox_core.errors import InputError

UP = np.array([0.0, 0.0, 1.0])
PRIORS = ("vertical-axis", "none")
VOLUME_PUSH = 0.1   # "none": weight of the push towards the largest tangent ellipsoid (normalised units)


def silhouette_axes(rig, cam: str, pixels: np.ndarray, centre_m: np.ndarray, rays=None):
    """Filled silhouette pixels (M,2) of `cam` and the bubble centre (rig frame, m) -> (horizontal semi-axis
    (m), vertical semi-axis (m), horizontal unit axis (3,)) from the second moments of the back-projected
    pixels on the plane through the centre normal to the viewing ray (a filled ellipse has variance a^2/4).
    `rays`: the pixels' rays (rig frame) when already back-projected."""
    o, d = rays if rays is not None else rig.backproject(cam, pixels)  # rays: cached (origins, dirs)
    T = rig.rig_from_camera[cam]
    view = centre_m - T[:3, 3]
    view /= np.linalg.norm(view)
    h = np.cross(UP, view)
    h /= np.linalg.norm(h)
    vert = np.cross(view, h)
    t = ((centre_m - o) @ view) / (d @ view)
    P = o + t[:, None] * d - centre_m
    ok = np.all(np.isfinite(P), 1)
    P = P[ok]
    if len(P) < 3:
        return np.nan, np.nan, h
    ph, pv = P @ h, P @ vert
    # pixel-area weights: the footprint of a pixel grows with its distance; first-order it is uniform
    return 2 * float(np.sqrt(np.var(ph))), 2 * float(np.sqrt(np.var(pv))), h


def silhouette_axes_batch(rig, items):
    """`silhouette_axes` of several silhouettes at once: `items` = [(cam, (origins (M,3), dirs (M,3)) of the
    filled silhouette's pixel rays, centre (3,))] -> (horizontal semi-axes (n,), vertical semi-axes (n,),
    horizontal unit axes (n, 3)); NaN where fewer than 3 rays meet the plane."""
    n = len(items)
    if n == 0:
        return np.empty(0), np.empty(0), np.empty((0, 3))
    M = np.array([len(r[0]) for _, r, _ in items])
    o = np.concatenate([r[0] for _, r, _ in items]).reshape(-1, 3)
    d = np.concatenate([r[1] for _, r, _ in items]).reshape(-1, 3)
    cen = np.array([np.asarray(c, float).reshape(3) for _, _, c in items])
    pos = np.array([rig.rig_from_camera[c][:3, 3] for c, _, _ in items])
    view = cen - pos
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    h = np.cross(UP, view)
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    vert = np.cross(view, h)
    seg = np.repeat(np.arange(n), M)
    # column by column with per-silhouette scalars gathered per row ((N, 3) reductions cost more than this):
    # P = o + t d - c on the plane (P - c).view = 0, then P.h and P.vert
    ox, oy, oz, dx, dy, dz = o[:, 0], o[:, 1], o[:, 2], d[:, 0], d[:, 1], d[:, 2]
    vx, vy, vz = (view[seg, k] for k in range(3))
    with np.errstate(all="ignore"):
        t = ((cen * view).sum(1)[seg] - (ox * vx + oy * vy + oz * vz)) / (dx * vx + dy * vy + dz * vz)
        hx, hy, hz = (h[seg, k] for k in range(3))
        ph = ox * hx + oy * hy + oz * hz + t * (dx * hx + dy * hy + dz * hz) - (cen * h).sum(1)[seg]
        wx, wy, wz = (vert[seg, k] for k in range(3))
        pv = ox * wx + oy * wy + oz * wz + t * (dx * wx + dy * wy + dz * wz) - (cen * vert).sum(1)[seg]
    ok = np.isfinite(ph) & np.isfinite(pv)
    ph, pv, seg = ph[ok], pv[ok], seg[ok]
    cnt = np.bincount(seg, minlength=n)
    c = np.maximum(cnt, 1)

    def sd(x):
        m = np.bincount(seg, x, minlength=n) / c
        return np.sqrt(np.bincount(seg, (x - m[seg]) ** 2, minlength=n) / c)

    bad = cnt < 3
    ah, av = 2 * sd(ph), 2 * sd(pv)
    ah[bad], av[bad] = np.nan, np.nan
    return ah, av, h


def ellipsoid_volume(a, b, c) -> float:
    return float(4.0 / 3.0 * np.pi * a * b * c)


def equivalent_diameter(volume_m3) -> float:
    return float((6.0 * volume_m3 / np.pi) ** (1.0 / 3.0))


# ---------------------------------------------------------------------------------------------------------
# contour sampling (pixels)

def _closed_interp(P: np.ndarray, s_cum: np.ndarray, L: float, s: np.ndarray) -> np.ndarray:
    s = np.mod(s, L)
    return np.c_[np.interp(s, s_cum, P[:, 0]), np.interp(s, s_cum, P[:, 1])]


def contour_samples(contour_px, samples: int = 48, *, image=None, threshold=None,
                    edge_offset_px: float | str = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A closed outer contour (K,2) (cv2.findContours pixel centres, x right / y down) -> (`samples` edge
    points (n,2) evenly spaced in arc length, their outward unit normals (n,2)).

    The contour pixels of a thresholded mask are the centres of its boundary pixels, about half a pixel inside
    the silhouette's edge. The edge is recovered by
    - `image` (grey, the one that was thresholded) and `threshold` given: the threshold crossing of the grey
      profile along the outward normal (bilinear, sub-pixel); points whose profile has no crossing fall back to
    - `edge_offset_px`: a fixed offset along the normal (px; 0.5 measured best on the simulator, see
      docs/bubble-shape.md), or "pixel-centre": 0.5 max(|n_x|, |n_y|) (a boundary pixel's centre lies uniformly
      within one pixel step of the edge along its normal; measured worse than 0.5).
    """
    P = np.asarray(contour_px, float).reshape(-1, 2)
    seg = np.linalg.norm(np.diff(np.vstack([P, P[:1]]), axis=0), axis=1)
    L = float(seg.sum())
    if len(P) < 3 or not np.isfinite(L) or L <= 0:
        return np.empty((0, 2)), np.empty((0, 2))
    s_cum = np.r_[0.0, np.cumsum(seg)]
    Pc = np.vstack([P, P[:1]])
    s = (np.arange(samples) + 0.5) * (L / samples)
    # tangent over +-h of arc length: smooths the 8-connected staircase of small contours
    h = max(2.0, 0.5 * L / samples)
    Y = _closed_interp(Pc, s_cum, L, np.r_[s, s + h, s - h])
    X = Y[:samples]
    T = Y[samples:2 * samples] - Y[2 * samples:]
    T /= np.linalg.norm(T, axis=1, keepdims=True) + 1e-300
    N = np.c_[T[:, 1], -T[:, 0]]
    if np.sum(np.einsum("ij,ij->i", N, X - P.mean(0))) < 0:
        N = -N
    if edge_offset_px == "pixel-centre":
        off = 0.5 * np.max(np.abs(N), axis=1)
    else:
        off = np.full(len(X), float(edge_offset_px))
    E = X + off[:, None] * N
    if image is not None:
        if threshold is None:
            raise InputError("contour_samples: a sub-pixel edge from `image` needs the `threshold` that made "
                             "the contour")
        E = _subpixel_edge(np.asarray(image), float(threshold), X, N, E)
    return E, N


def _subpixel_edge(img, thr, X, N, fallback):
    """Threshold crossing of the bilinear grey profile along each normal, from outside inwards."""
    st = np.arange(-1.5, 2.75, 0.25)                      # profile positions (px) along the outward normal
    Q = X[:, None, :] + st[None, :, None] * N[:, None, :]  # (n, S, 2)
    H, W = img.shape
    x = np.clip(Q[..., 0], 0, W - 1.001)
    y = np.clip(Q[..., 1], 0, H - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    i00 = y0 * W + x0
    flat = img.reshape(-1)
    q = flat[np.stack([i00, i00 + 1, i00 + W, i00 + W + 1])].astype(float)  # only the profile pixels
    v = (q[0] * (1 - fx) + q[1] * fx) * (1 - fy) + (q[2] * (1 - fx) + q[3] * fx) * fy
    dark = v < thr
    # last dark sample counted from inside = first dark sample counted from outside
    rev = dark[:, ::-1]
    has = rev.any(1) & ~dark[:, -1]
    j = len(st) - 1 - np.argmax(rev, axis=1)              # index of the outermost dark sample
    j = np.minimum(j, len(st) - 2)
    i = np.arange(len(X))
    v0, v1 = v[i, j], v[i, j + 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.clip((thr - v0) / (v1 - v0), 0.0, 1.0)
    s_edge = st[j] + f * (st[1] - st[0])
    E = X + s_edge[:, None] * N
    return np.where((has & np.isfinite(s_edge))[:, None], E, fallback)


# ---------------------------------------------------------------------------------------------------------
# tangency residual

def tangency_residuals(origins, dirs, centre, semi_axes, rig_from_ellipsoid, *, metric=True, jacobian=False):
    """Signed distance of rays (o + t d, (N,3), unit d, rig frame) from the ellipsoid
    {X : |diag(1/a) R^T (X - c)| <= 1}.

    delta = distance of the line from the origin in the ellipsoid's unit-sphere coordinates (minimum over t of
    the quadratic form); residual = delta - 1 (0: tangent, < 0: the ray cuts the ellipsoid). `metric`: divided
    by |grad delta| for a perpendicular shift of the ray, i.e. metres to first order (exact for a sphere:
    (delta - 1) a). `jacobian`: also d delta / d(centre (3), log semi-axes (3), right rotation increment (3))
    (N,9), exact (the closest point's own motion drops out: envelope theorem), and the metric scale (N,).
    Returns (residual (N,), t of the closest point (N,), [J (N,9), scale (N,)])."""
    R = np.asarray(rig_from_ellipsoid, float)
    D = 1.0 / np.asarray(semi_axes, float) ** 2
    vb = (origins - centre) @ R
    db = dirs @ R
    dD = db * D
    k = (dD * vb).sum(1) / (dD * db).sum(1)
    wb = vb - k[:, None] * db                        # closest point - centre, ellipsoid frame
    Dw = wb * D
    delta = np.sqrt(np.maximum((Dw * wb).sum(1), 0.0))
    scale = delta / np.sqrt((Dw * Dw).sum(1)) if metric else np.ones_like(delta)
    res = (delta - 1.0) * scale
    if not jacobian:
        return res, -k
    inv = (1.0 / np.maximum(delta, 1e-12))[:, None]
    J = np.empty((len(res), 9))
    J[:, 0:3] = -(Dw @ R.T) * inv
    J[:, 3:6] = -(Dw * wb) * inv
    J[:, 6] = (Dw[:, 1] * wb[:, 2] - Dw[:, 2] * wb[:, 1]) * inv[:, 0]
    J[:, 7] = (Dw[:, 2] * wb[:, 0] - Dw[:, 0] * wb[:, 2]) * inv[:, 0]
    J[:, 8] = (Dw[:, 0] * wb[:, 1] - Dw[:, 1] * wb[:, 0]) * inv[:, 0]
    return res, -k, J, scale


# ---------------------------------------------------------------------------------------------------------
# the fit

@dataclasses.dataclass
class EllipsoidFit:
    """An ellipsoid fitted tangent to the silhouette rays (rig frame, metres). NaN everywhere and
    `success=False` with a `message` when the fit failed: never a plausible wrong number.

    `semi_axes_m` (3,) belong to the columns of `rig_from_ellipsoid` (3x3); with the vertical-axis prior the
    third column is rig +z and the first two semi-axes are equal. `rms_m`: rms tangency residual (m).
    `ambiguity`: relative volume half-range (V_max - V_min) / 2V of the general ellipsoids (no prior) that fit
    the rays as well as the vertical spheroid does (rms within sqrt(rms^2 + edge_sigma_m^2)), along the weakest
    direction of the 9-parameter problem at the spheroid (for both priors: a property of the silhouettes and
    the geometry): large where the two silhouettes leave a near one-parameter family of tangent ellipsoids
    (small baselines), small at 90 deg. `cond`: weakest / strongest stiffness of that problem.
    `volume_spheroid_m3`: the vertical-spheroid volume (= `volume_m3` with that prior; with prior "none" the
    ratio of the two shows how much the choice inside the family matters)."""
    centre_m: np.ndarray
    semi_axes_m: np.ndarray
    rig_from_ellipsoid: np.ndarray
    volume_m3: float
    equivalent_diameter_m: float
    rms_m: float
    n_rays: int
    success: bool
    ambiguity: float
    prior: str
    message: str = ""
    edge_sigma_m: float = float("nan")
    cond: float = float("nan")
    n_views: int = 0
    volume_spheroid_m3: float = float("nan")

    @classmethod
    def failed(cls, prior, message, n_rays=0, n_views=0) -> "EllipsoidFit":
        nan3 = np.full(3, np.nan)
        return cls(nan3, nan3.copy(), np.full((3, 3), np.nan), np.nan, np.nan, np.nan, int(n_rays), False,
                   np.nan, prior, message, n_views=n_views)


_TRIL = (np.array([0, 1, 2, 1, 2, 2]), np.array([0, 1, 2, 0, 0, 1]))   # L entries: 3 log-diagonal, 3 below


def _chol(x6):
    L = np.zeros((3, 3))
    L[_TRIL] = np.r_[np.exp(x6[0:3]), x6[3:6]]
    return L


def _unpack(x, prior, c0, r0):
    """Normalised parameters -> (centre (3,), semi-axes (3,), rig_from_ellipsoid 3x3). "none": the shape
    matrix S = R diag(a^2) R^T = r0^2 L L^T (L lower triangular, log-diagonal): no gauge freedom at equal axes
    (the two-view family of a sphere starts in the off-diagonal S_xy, unreachable from axes + rotation)."""
    c = c0 + r0 * x[0:3]
    if prior == "vertical-axis":
        return c, r0 * np.exp(np.array([x[3], x[3], x[4]])), np.eye(3)
    L = _chol(x[3:9])
    ev, R = np.linalg.eigh(L @ L.T)
    # order: the most vertical axis third, the other two by decreasing size; right-handed
    k = int(np.argmax(np.abs(R[2])))
    rest = [i for i in (2, 1, 0) if i != k]
    rest.sort(key=lambda i: -ev[i])
    idx = rest + [k]
    ev, R = ev[idx], R[:, idx]
    R = R * np.where(R[2, 2] < 0, -1.0, 1.0)
    if np.linalg.det(R) < 0:
        R[:, 0] = -R[:, 0]
    return c, r0 * np.sqrt(np.maximum(ev, 0.0)), R


def _residuals_jacobian(o, d, x, prior, c0, r0, wt, vol_weight=0.0):
    """Fit residuals (delta - 1) wt (wt (N,): the per-ray metric scale / r0, frozen for a solve so that the
    Jacobian is exact and the weighting cannot favour small ellipsoids) and their Jacobian in the normalised
    parameters x. "vertical-axis": centre offset / r0 (3), log(a_h / r0), log(a_v / r0). "none": centre
    offset / r0 (3), L (6: log L00, log L11, log L22, L10, L20, L21) with S = r0^2 L L^T."""
    if prior == "vertical-axis":
        # tangency_residuals with R = I, written out (the hot path of the pipeline's prior)
        v = (o - (c0 + r0 * x[0:3])) / r0
        Dg = np.exp(-2.0 * np.array([x[3], x[3], x[4]]))
        dD = d * Dg
        k = (dD * v).sum(1) / (dD * d).sum(1)
        w = v - k[:, None] * d
        Dw = w * Dg
        delta = np.maximum(np.sqrt((Dw * w).sum(1)), 1e-12)
        g = wt / delta
        Jx = np.empty((len(delta), 5))
        Jx[:, 0:3] = -Dw * g[:, None]
        Jx[:, 3] = -(Dw[:, 0] * w[:, 0] + Dw[:, 1] * w[:, 1]) * g
        Jx[:, 4] = -Dw[:, 2] * w[:, 2] * g
        res = (delta - 1.0) * wt
    else:
        c = c0 + r0 * x[0:3]
        L = _chol(x[3:9])
        Li = np.linalg.inv(L)
        p = ((o - c) / r0) @ Li.T
        q = d @ Li.T
        k = (p * q).sum(1) / (q * q).sum(1)
        u = p - k[:, None] * q                        # closest point in unit-sphere coordinates
        delta = np.maximum(np.sqrt((u * u).sum(1)), 1e-12)
        z = u @ Li                                    # S~^-1 w~ (normalised), w~ = closest point - centre
        g = (wt / delta)[:, None]
        Jx = np.empty((len(delta), 9))
        Jx[:, 0:3] = -z * g                           # d delta / d c~ = -S~^-1 w~ / delta
        i, j = _TRIL
        Jx[:, 3:9] = -z[:, i] * u[:, j] * g           # d delta / d L_ij = -z_i u_j / delta
        Jx[:, 3:6] *= np.diag(L)
        res = (delta - 1.0) * wt
    if vol_weight:
        # "none": the tangent ellipsoids form a (near) one-parameter family; take its largest member (the
        # ellipsoid inscribed in the cone intersection) by a weak push towards a larger volume
        rv = vol_weight * np.exp(-np.sum(x[3:6]) / 3.0)
        row = np.zeros((1, Jx.shape[1]))
        row[0, 3:6] = -rv / 3.0
        if prior == "vertical-axis":
            raise InputError("the volume push is for the general ellipsoid")
        return np.r_[res, rv], np.vstack([Jx, row])
    return res, Jx


def _metric_weights(o, d, x, prior, c0, r0):
    if prior == "vertical-axis" and not np.any(x[3:5]):
        return np.ones(len(o))            # a sphere of radius r0: the metric scale is r0 on every ray
    c, a, R = _unpack(x, prior, c0, r0)
    _, _, _, sc = tangency_residuals(o, d, c, a, R, jacobian=True)
    return sc / r0


def _solve(o, d, prior, c0, r0, x0, vol_weight, tol=1e-7):
    """scipy least_squares (MINPACK LM) with the analytic Jacobian (residuals and Jacobian evaluated
    together, once per point); the per-ray metric weights are taken at x0."""
    cache = {}
    wt = _metric_weights(o, d, x0, prior, c0, r0)

    def rj(x):
        if "x" not in cache or not np.array_equal(cache["x"], x):
            cache["x"] = x.copy()
            cache["rj"] = _residuals_jacobian(o, d, x, prior, c0, r0, wt, vol_weight)
        return cache["rj"]

    return least_squares(lambda x: rj(x)[0], x0, jac=lambda x: rj(x)[1], method="lm", xtol=tol, ftol=tol,
                         gtol=1e-10, max_nfev=100 * (len(x0) + 1))


def ellipsoid_from_rays(origins, dirs, view_index, centre_guess_m, *, prior: str = "vertical-axis",
                        pixel_m: float | None = None, edge_sigma_m: float | None = None,
                        min_rays_per_view: int = 6, ambiguity: bool = True) -> EllipsoidFit:
    """The ellipsoid tangent to silhouette rays in water (rig frame, m): `origins`, `dirs` (N,3, unit), the
    view each ray came from `view_index` (N,), a centre guess (3,) (e.g. the triangulated silhouette centres).

    prior "vertical-axis": a spheroid with its symmetry axis along rig +z (5 parameters: centre, equatorial and
    polar semi-axis; an ellipsoid with one vertical axis and free yaw (7) is not determined by two views: its
    horizontal section, an ellipse, shows only two widths). "none": a general ellipsoid (9: centre, 3
    semi-axes, 3 rotation), the largest member of the near one-parameter family of tangent ellipsoids, started
    from the spheroid. `pixel_m`: metres per pixel at the bubble (failure test and noise floor 0.1 px);
    `edge_sigma_m`: edge noise for `ambiguity` (default: the spheroid's rms residual, at least 0.1 px).
    `ambiguity=False` skips the ambiguity measure (NaN), for speed."""
    if prior not in PRIORS:
        raise InputError(f"prior must be one of {PRIORS}, got {prior!r}")
    o = np.asarray(origins, float).reshape(-1, 3)
    d = np.asarray(dirs, float).reshape(-1, 3)
    vi = np.asarray(view_index).reshape(-1)
    c0 = np.asarray(centre_guess_m, float).reshape(3)
    ok = np.all(np.isfinite(o), 1) & np.all(np.isfinite(d), 1)
    o, d, vi = o[ok], d[ok], vi[ok]
    views, counts = np.unique(vi, return_counts=True)  # small: a few views
    good = views[counts >= min_rays_per_view]
    nv = len(good)
    if nv < 2 or not np.all(np.isfinite(c0)):
        return EllipsoidFit.failed(prior, f"need >= {min_rays_per_view} valid rays in >= 2 views (got "
                                          f"{dict(zip(views.tolist(), counts.tolist()))}) and a finite centre "
                                          "guess", len(o), nv)
    keep = np.isin(vi, good)
    o, d = o[keep], d[keep]
    n = len(o)
    if n < 12:
        return EllipsoidFit.failed(prior, f"too few rays ({n})", n, nv)
    w = c0 - o
    perp = w - (w * d).sum(1)[:, None] * d
    r0 = float(np.median(np.linalg.norm(perp, axis=1)))   # size guess: the rays' distances from the guess
    if not np.isfinite(r0) or r0 <= 0:
        return EllipsoidFit.failed(prior, "the rays pass through the centre guess", n, nv)
    sol = _solve(o, d, "vertical-axis", c0, r0, np.zeros(5), 0.0)
    if sol.status <= 0 or not np.all(np.isfinite(sol.x)):
        return EllipsoidFit.failed(prior, f"the spheroid fit did not converge ({sol.message})", n, nv)
    c, a, R = _unpack(sol.x, "vertical-axis", c0, r0)
    v_spheroid = ellipsoid_volume(*a)
    res_s, _ = tangency_residuals(o, d, c, a, R)
    rms_s = float(np.sqrt(np.mean(res_s ** 2)))
    px = float(pixel_m) if pixel_m is not None and np.isfinite(pixel_m) else 0.0
    size_s = float(np.cbrt(np.prod(a)))
    sig = float(edge_sigma_m) if edge_sigma_m is not None else max(rms_s, 0.1 * px, 1e-4 * size_s)
    amb, cond = _ambiguity(o, d, c, a, R, sig, rms_s) if ambiguity and np.isfinite(rms_s) else (np.nan, np.nan)
    spheroid_fits = rms_s <= max(0.1 * size_s, 1.0 * px)
    if prior == "none":
        c0, r0 = c, float(np.cbrt(np.prod(a)))
        sol = _solve(o, d, "none", c0, r0, np.r_[np.zeros(3), np.log(a / r0), np.zeros(3)], VOLUME_PUSH)
        if sol.status <= 0 or not np.all(np.isfinite(sol.x)):
            return EllipsoidFit.failed(prior, f"the ellipsoid fit did not converge ({sol.message})", n, nv)
        c, a, R = _unpack(sol.x, "none", c0, r0)
    if not (np.all(np.isfinite(a)) and np.all(a > 0) and np.all(np.isfinite(c))):
        return EllipsoidFit.failed(prior, "non-finite ellipsoid", n, nv)
    res, t = tangency_residuals(o, d, c, a, R)
    rms = float(np.sqrt(np.mean(res ** 2)))
    size = float(np.cbrt(np.prod(a)))
    tol = max(0.1 * size, 1.0 * px)
    if not np.isfinite(rms) or rms > tol or np.max(a) > 20 * np.min(a):
        hint = "" if prior == "none" else ", or a shape the vertical spheroid cannot represent (prior 'none')"
        return EllipsoidFit.failed(prior, f"the rays do not bound a common ellipsoid (rms {rms:.3g} m for a "
                                          f"size {size:.3g} m): a wrong match or a merged silhouette{hint}",
                                   n, nv)
    if prior == "none" and not spheroid_fits and px > 0 and rms > 0.25 * px:
        # silhouettes the spheroid cannot explain must be matched to sub-pixel by the general ellipsoid to be
        # believed (two bubbles merged in one view give ~0.4-1.3 px here, good fits ~0.1 px)
        return EllipsoidFit.failed(prior, f"neither the vertical spheroid nor the general ellipsoid fits the "
                                          f"rays (rms {rms / px:.2f} px): a merged silhouette or a wrong match",
                                   n, nv)
    if np.mean(t <= 0) > 0.1:
        return EllipsoidFit.failed(prior, "the ellipsoid lies behind the ray origins", n, nv)
    vol = ellipsoid_volume(*a)
    return EllipsoidFit(c, a, R, vol, equivalent_diameter(vol), rms, n, True, amb, prior, "ok", sig, cond, nv,
                        v_spheroid)


_STEPS = np.r_[-np.geomspace(4.0, 0.01, 8), np.geomspace(0.01, 4.0, 8)]


def _ambiguity(o, d, c, a, R, sigma_m, rms_m):
    """The volume range of the near one-parameter family of tangent ellipsoids.

    At (c, a, R) the general ellipsoid's problem (9 normalised parameters, no prior) is linearised; along its
    weakest direction v, ellipsoids x + s v are evaluated exactly (vectorised over s); those whose rms tangency
    residual stays within sqrt(rms^2 + sigma^2) are "as good" as the fit. Returns ((V_max - V_min) / (2 V) over
    them, weakest / strongest stiffness). The family is long and straight at small baselines (large range) and
    short and curved at 90 deg (the volume is stationary at its largest member)."""
    r0 = float(np.cbrt(np.prod(a)))
    L = np.linalg.cholesky(R @ np.diag((a / r0) ** 2) @ R.T)
    x = np.r_[np.zeros(3), np.log(np.diag(L)), L[1, 0], L[2, 0], L[2, 1]]
    wt = _metric_weights(o, d, x, "none", c, r0)
    _, J = _residuals_jacobian(o, d, x, "none", c, r0, wt)
    ev, V = np.linalg.eigh(J.T @ J)
    v = V[:, 0]
    X = x[None, :] + _STEPS[:, None] * v[None, :]                       # (S, 9)
    Ls = np.zeros((len(X), 3, 3))
    Ls[:, _TRIL[0], _TRIL[1]] = np.c_[np.exp(X[:, 3:6]), X[:, 6:9]]
    Li = np.linalg.inv(Ls)
    C = c[None, :] + r0 * X[:, 0:3]
    LiT = Li.transpose(0, 2, 1)
    p = np.matmul((o[None, :, :] - C[:, None, :]) / r0, LiT)
    q = np.matmul(d[None, :, :], LiT)
    k = (p * q).sum(2) / (q * q).sum(2)
    u = p - k[..., None] * q
    res = (np.sqrt((u * u).sum(2)) - 1.0) * (wt * r0)[None, :]
    rms_s = np.sqrt(np.mean(res ** 2, axis=1))
    ok = rms_s <= np.sqrt(rms_m ** 2 + sigma_m ** 2)
    logv = np.r_[0.0, X[ok, 3:6].sum(1) - x[3:6].sum()]
    return 0.5 * float(np.exp(logv.max()) - np.exp(logv.min())), float(ev[0] / ev[-1])


# ---------------------------------------------------------------------------------------------------------
# batched: the bubbles of one frame at once (the pipeline's hot path, no Python loop over rays or bubbles)

def contour_samples_batch(contours, samples: int = 48, *, edge_offset_px: float | str = 0.5):
    """`contour_samples` (without the sub-pixel edge) of several contours at once -> (edge points (C, n, 2),
    outward normals (C, n, 2), valid (C,)); a contour `contour_samples` would refuse is NaN and not valid.
    Same arithmetic as `contour_samples`, the contours concatenated along one arc-length axis."""
    X, N, valid = _contour_frames(contours, samples)
    return _offset_edge(X, N, edge_offset_px), N, valid


def _offset_edge(X, N, edge_offset_px):
    if edge_offset_px == "pixel-centre":
        off = 0.5 * np.max(np.abs(N), axis=-1)
    else:
        off = np.full(X.shape[:-1], float(edge_offset_px))
    return X + off[..., None] * N


def _contour_frames(contours, samples):
    """Evenly spaced points (C, n, 2) on closed contours and their outward unit normals (C, n, 2), valid (C,)."""
    Ps = [np.asarray(c, float).reshape(-1, 2) for c in contours]
    C = len(Ps)
    if C == 0:
        return np.empty((0, samples, 2)), np.empty((0, samples, 2)), np.zeros(0, bool)
    K = np.array([len(p) for p in Ps])
    P = np.concatenate(Ps) if K.sum() else np.empty((0, 2))
    start = np.r_[0, np.cumsum(K)[:-1]]
    cid = np.repeat(np.arange(C), K)
    nxt = np.arange(len(P)) + 1
    last = start + K - 1
    nxt[last[K > 0]] = start[K > 0]
    seg = np.linalg.norm(P[nxt] - P, axis=1)
    L = np.bincount(cid, seg, minlength=C)
    valid = (K >= 3) & np.isfinite(L) & (L > 0)
    # one monotonic arc-length axis: contour i occupies [base_i, base_i + L_i], closed by its first point,
    # with a gap of 1 to the next contour
    Lsafe = np.where(valid, L, 0.0)
    base = np.r_[0.0, np.cumsum(Lsafe + 1.0)[:-1]]
    cs = np.r_[0.0, np.cumsum(seg)][:-1]
    has = K > 0
    within = cs - np.repeat(cs[start[has]], K[has])             # arc length at each point (0 at its start)
    xs = np.empty(len(P) + C)
    ys = np.empty((len(P) + C, 2))
    pos = np.arange(len(P)) + np.repeat(np.arange(C), K)        # the slot of each point (one extra per contour)
    xs[pos] = np.repeat(base, K) + within
    ys[pos] = P
    close = start + K + np.arange(C)                              # the closing slot after each contour
    xs[close] = base + Lsafe
    ys[close] = P[np.where(K > 0, start, 0)] if len(P) else 0.0
    ok_slots = np.repeat(valid, K + 1)
    xs, ys = xs[ok_slots], ys[ok_slots]
    Lq = np.where(valid, L, 1.0)[:, None]
    s = (np.arange(samples) + 0.5)[None, :] * (Lq / samples)       # (C, n)
    h = np.maximum(2.0, 0.5 * Lq / samples)
    Q = np.concatenate([s, s + h, s - h], axis=1)                   # (C, 3n)
    Q = base[:, None] + np.mod(Q, Lq)
    if not len(xs):
        nan = np.full((C, samples, 2), np.nan)
        return nan, nan.copy(), valid
    Y = np.stack([np.interp(Q, xs, ys[:, 0]), np.interp(Q, xs, ys[:, 1])], axis=-1)   # (C, 3n, 2)
    X = Y[:, :samples]
    T = Y[:, samples:2 * samples] - Y[:, 2 * samples:]
    T /= np.linalg.norm(T, axis=2, keepdims=True) + 1e-300
    N = np.stack([T[..., 1], -T[..., 0]], axis=-1)
    mean = np.stack([np.bincount(cid, P[:, 0], minlength=C), np.bincount(cid, P[:, 1], minlength=C)], 1) \
        / np.maximum(K, 1)[:, None]
    flip = np.einsum("cij,cij->c", N, X - mean[:, None, :]) < 0
    N = np.where(flip[:, None, None], -N, N)
    X[~valid], N[~valid] = np.nan, np.nan
    return X, N, valid


def _spheroid_rj(o, d, m, x, c0, r0):
    """`_residuals_jacobian` of the vertical-axis prior (metric weights 1: the start is a sphere) for B
    bubbles at once: o, d (B, N, 3), mask m (B, N) (0 for padding: residual and Jacobian rows 0), x (B, 5),
    c0 (B, 3), r0 (B,) -> residuals (B, N), Jacobian (B, N, 5)."""
    v = (o - (c0 + r0[:, None] * x[:, 0:3])[:, None, :]) / r0[:, None, None]
    Dg = np.exp(-2.0 * x[:, [3, 3, 4]])[:, None, :]
    dD = d * Dg
    k = (dD * v).sum(2) / (dD * d).sum(2)
    w = v - k[..., None] * d
    Dw = w * Dg
    delta = np.maximum(np.sqrt((Dw * w).sum(2)), 1e-12)
    g = m / delta
    J = np.empty(o.shape[:2] + (5,))
    J[..., 0:3] = -Dw * g[..., None]
    J[..., 3] = -(Dw[..., 0] * w[..., 0] + Dw[..., 1] * w[..., 1]) * g
    J[..., 4] = -Dw[..., 2] * w[..., 2] * g
    pad = m == 0   # padding (invalid rays: o = d = 0 give 0/0): no residual, no Jacobian
    if pad.any():
        J[pad] = 0.0
        return np.where(pad, 0.0, (delta - 1.0) * m), J
    return (delta - 1.0) * m, J


def _solve_spheroids(o, d, m, c0, r0, *, tol: float = 1e-8, max_iter: int = 100, lam0: float = 1e-3):
    """`_solve_spheroids_numpy` in compiled code, bubble by bubble (`_shape_kernel`): same algorithm, same
    minimum to rounding -> (x (B, 5), converged (B,))."""
    from bubblebox_cal.reconstruction import _shape_kernel  # lazy: numba's import is ~0.3 s

    B = len(o)
    x = np.empty((B, 5))
    conv = np.empty(B, bool)
    if B:
        _shape_kernel.solve_spheroids(np.ascontiguousarray(o, dtype=float), np.ascontiguousarray(d, dtype=float),
                                      np.ascontiguousarray(m, dtype=float), np.ascontiguousarray(c0, dtype=float),
                                      np.ascontiguousarray(r0, dtype=float), float(tol), int(max_iter),
                                      float(lam0), x, conv)
    return x, conv


def _solve_spheroids_numpy(o, d, m, c0, r0, *, tol: float = 1e-8, max_iter: int = 100, lam0: float = 1e-3):
    """Levenberg-Marquardt (Marquardt's diagonal scaling, the 5x5 normal equations of every bubble solved
    together) of the vertical-spheroid tangency problem from the sphere of radius r0 at c0 -> (x (B, 5),
    converged (B,)). Converges to the minimum scipy's MINPACK LM finds (same residuals, same analytic
    Jacobian), to a tighter step tolerance; a bubble that needs more than `max_iter` steps is not converged."""
    B = len(o)
    x = np.zeros((B, 5))
    lam = np.full(B, lam0)
    done = np.zeros(B, bool)
    r, J = _spheroid_rj(o, d, m, x, c0, r0)
    cost = (r * r).sum(1)
    eye = np.eye(5)
    for _ in range(max_iter):
        act = ~done
        if not act.any():
            break
        Ja = J[act]
        JT = Ja.transpose(0, 2, 1)
        A = JT @ Ja
        g = (JT @ r[act][..., None])[..., 0]
        dg = np.maximum(np.einsum("bii->bi", A), 1e-30)
        Ad = A + (lam[act, None] * dg)[:, :, None] * eye
        try:
            step = -np.linalg.solve(Ad, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = -np.stack([np.linalg.lstsq(a_, g_, rcond=None)[0] for a_, g_ in zip(Ad, g)])
        xn = x[act] + step
        rn, Jn = _spheroid_rj(o[act], d[act], m[act], xn, c0[act], r0[act])
        cn = (rn * rn).sum(1)
        better = np.isfinite(cn) & (cn <= cost[act])
        ia = np.flatnonzero(act)
        ib = ia[better]
        x[ib], r[ib], J[ib] = xn[better], rn[better], Jn[better]
        small = np.linalg.norm(step, axis=1) <= tol * (tol + np.linalg.norm(xn, axis=1))
        cost[ib] = cn[better]
        lam[ib] = np.maximum(lam[ib] / 3.0, 1e-12)
        lam[ia[~better]] *= 4.0
        # an accepted step that small, or a rejected one (the step shrinks as lambda grows): at the minimum
        done[ia[small | (lam[ia] > 1e16)]] = True
    conv = done & np.all(np.isfinite(x), 1)
    return x, conv


def _row_nanmedian(A):
    """np.nanmedian(A, axis=1) of a 2-D array without its masked-array path; NaN for all-NaN rows."""
    S = np.sort(A, axis=1)                                  # NaN sort last
    n = np.sum(~np.isnan(A), axis=1)
    i = np.arange(len(A))
    lo, hi = np.maximum((n - 1) // 2, 0), np.maximum(n // 2, 0)
    with np.errstate(invalid="ignore"):
        m = 0.5 * (S[i, np.minimum(lo, A.shape[1] - 1)] + S[i, np.minimum(hi, A.shape[1] - 1)])
    return np.where(n > 0, m, np.nan)


def _spheroid_fits_batch(o, d, ok, c0, pixel_m, *, edge_sigma_m=None, min_rays_per_view: int = 6):
    """The vertical-spheroid fit (`ellipsoid_from_rays`, prior "vertical-axis", no ambiguity measure) of B
    bubbles at once: rays o, d (B, V, S, 3) of V views with S samples each, valid mask ok (B, V, S),
    centre guesses c0 (B, 3), metres per pixel (B,) (NaN: unknown). Returns [EllipsoidFit]."""
    prior = "vertical-axis"
    B, V, S = ok.shape
    ok = ok & np.all(np.isfinite(o), 3) & np.all(np.isfinite(d), 3)
    counts = ok.sum(2)                                                  # (B, V)
    good = counts >= min_rays_per_view
    nv = good.sum(1)
    keep = ok & good[:, :, None]
    n = keep.sum((1, 2))
    o = np.where(keep[..., None], o, 0.0).reshape(B, V * S, 3)
    d = np.where(keep[..., None], d, 0.0).reshape(B, V * S, 3)
    keep = keep.reshape(B, V * S)
    fin_c = np.all(np.isfinite(c0), 1)
    c0s = np.where(fin_c[:, None], c0, 0.0)
    w = c0s[:, None, :] - o
    perp = np.linalg.norm(w - (w * d).sum(2)[..., None] * d, axis=2)
    r0 = _row_nanmedian(np.where(keep, perp, np.nan))
    fails = {}
    for b in range(B):
        if nv[b] < 2 or not fin_c[b]:
            got = {k: int(c) for k, c in enumerate(counts[b]) if c}
            fails[b] = EllipsoidFit.failed(prior, f"need >= {min_rays_per_view} valid rays in >= 2 views (got "
                                                  f"{got}) and a finite centre guess", int(ok[b].sum()), int(nv[b]))
        elif n[b] < 12:
            fails[b] = EllipsoidFit.failed(prior, f"too few rays ({n[b]})", int(n[b]), int(nv[b]))
        elif not (np.isfinite(r0[b]) and r0[b] > 0):
            fails[b] = EllipsoidFit.failed(prior, "the rays pass through the centre guess", int(n[b]), int(nv[b]))
    go = np.array([b not in fails for b in range(B)], bool)
    out = [fails.get(b) for b in range(B)]
    if not go.any():
        return out
    ig = np.flatnonzero(go)
    o, d, m, c0g, r0g = o[ig], d[ig], keep[ig].astype(float), c0s[ig], r0[ig]
    x, conv = _solve_spheroids(o, d, m, c0g, r0g)
    c = c0g + r0g[:, None] * x[:, 0:3]
    a = r0g[:, None] * np.exp(x[:, [3, 3, 4]])
    # tangency_residuals with R = I (metric), every bubble at once
    with np.errstate(all="ignore"):
        Dd = 1.0 / a ** 2
        vb = o - c[:, None, :]
        dD = d * Dd[:, None, :]
        k = (dD * vb).sum(2) / (dD * d).sum(2)
        wb = vb - k[..., None] * d
        Dw = wb * Dd[:, None, :]
        delta = np.sqrt(np.maximum((Dw * wb).sum(2), 0.0))
        res = (delta - 1.0) * delta / np.sqrt((Dw * Dw).sum(2))
        nk = m.sum(1)
        rms = np.sqrt(np.where(m > 0, res * res, 0.0).sum(1) / nk)
        behind = np.where(m > 0, k >= 0, False).sum(1) / nk           # t = -k <= 0
    vol = 4.0 / 3.0 * np.pi * np.prod(a, axis=1)
    size = np.cbrt(np.prod(a, axis=1))
    px = np.where(np.isfinite(pixel_m[ig]), pixel_m[ig], 0.0)
    for j, b in enumerate(ig):
        nb, nvb = int(n[b]), int(nv[b])
        if not conv[j]:
            out[b] = EllipsoidFit.failed(prior, "the spheroid fit did not converge (batched Levenberg-Marquardt, "
                                                "100 steps)", nb, nvb)
            continue
        aj = a[j]
        if not (np.all(np.isfinite(aj)) and np.all(aj > 0) and np.all(np.isfinite(c[j]))):
            out[b] = EllipsoidFit.failed(prior, "non-finite ellipsoid", nb, nvb)
            continue
        tol = max(0.1 * size[j], 1.0 * px[j])
        if not np.isfinite(rms[j]) or rms[j] > tol or aj.max() > 20 * aj.min():
            out[b] = EllipsoidFit.failed(
                prior, f"the rays do not bound a common ellipsoid (rms {rms[j]:.3g} m for a size {size[j]:.3g} m):"
                       " a wrong match or a merged silhouette, or a shape the vertical spheroid cannot represent "
                       "(prior 'none')", nb, nvb)
            continue
        if behind[j] > 0.1:
            out[b] = EllipsoidFit.failed(prior, "the ellipsoid lies behind the ray origins", nb, nvb)
            continue
        sig = float(edge_sigma_m) if edge_sigma_m is not None else max(float(rms[j]), 0.1 * px[j],
                                                                       1e-4 * float(size[j]))
        v = float(vol[j])
        out[b] = EllipsoidFit(c[j].copy(), aj.copy(), np.eye(3), v, equivalent_diameter(v), float(rms[j]), nb,
                              True, np.nan, prior, "ok", sig, np.nan, nvb, v)
    return out


def ellipsoid_from_silhouettes(rig, views, centre_guess_m, *, prior: str = "vertical-axis", samples: int = 48,
                               edge_offset_px: float = 0.5, edge_sigma_m: float | None = None,
                               ambiguity: bool = True) -> EllipsoidFit:
    """Ellipsoid of one bubble from its silhouettes in two (or more) views (rig frame, metres).

    `views`: [(camera name, outer contour (K,2) px as cv2.findContours gives it) or
    (camera name, contour, grey image, threshold) for a sub-pixel edge], `centre_guess_m` (3,): e.g. the
    triangulated silhouette centres. Each contour is sampled at `samples` points evenly in arc length, moved
    from the boundary pixels' centres onto the edge (`contour_samples`), back-projected through the full
    refractive camera (`rig.backproject`: rays in water) and the ellipsoid tangent to every ray is fitted
    (`ellipsoid_from_rays` documents `prior`). Returns an `EllipsoidFit` (NaN + success False on failure)."""
    if prior not in PRIORS:
        raise InputError(f"prior must be one of {PRIORS}, got {prior!r}")
    return ellipsoids_from_silhouettes(rig, [(views, centre_guess_m)], prior=prior, samples=samples,
                                       edge_offset_px=edge_offset_px, edge_sigma_m=edge_sigma_m,
                                       ambiguity=ambiguity)[0]


def ellipsoids_from_silhouettes(rig, bubbles, *, prior: str = "vertical-axis", samples: int = 48,
                                edge_offset_px: float = 0.5, edge_sigma_m: float | None = None,
                                ambiguity: bool = True) -> list[EllipsoidFit]:
    """`ellipsoid_from_silhouettes` for the bubbles of one frame: `bubbles` = [(views, centre_guess_m)], with
    ONE `rig.backproject` call per camera for all of them (back-projection cost is mostly per call)."""
    if prior not in PRIORS:
        raise InputError(f"prior must be one of {PRIORS}, got {prior!r}")
    if prior == "vertical-axis" and not ambiguity:
        return _silhouette_spheroids(rig, bubbles, samples, edge_offset_px, edge_sigma_m)
    per = []                                  # per bubble: [(cam, samples (n,2))]
    by_cam: dict[str, list] = {}
    for views, _ in bubbles:
        items = []
        for v in views:
            img, thr = (v[2], v[3]) if len(v) >= 4 else (None, None)
            E, _ = contour_samples(v[1], samples, image=img, threshold=thr, edge_offset_px=edge_offset_px)
            items.append((v[0], E))
            by_cam.setdefault(v[0], []).append(E)
        per.append(items)
    rays = {}
    for cam, Es in by_cam.items():
        o, d = rig.backproject(cam, np.vstack(Es)) if Es else (np.empty((0, 3)), np.empty((0, 3)))
        rays[cam] = [o, d, 0]
    out = []
    for items, (_, c0) in zip(per, bubbles):
        c0 = np.asarray(c0, float).reshape(3)
        O, D, VI, scale = [], [], [], []
        for k, (cam, E) in enumerate(items):
            o_all, d_all, i0 = rays[cam]
            o, d = o_all[i0:i0 + len(E)], d_all[i0:i0 + len(E)]
            rays[cam][2] = i0 + len(E)
            if len(E) == 0:
                continue
            O.append(o)
            D.append(d)
            VI.append(np.full(len(o), k))
            w = c0 - o
            perp = np.linalg.norm(w - (w * d).sum(1)[:, None] * d, axis=1)
            if np.any(np.isfinite(perp)):
                scale.append(np.nanmean(perp) / max(np.mean(np.linalg.norm(E - E.mean(0), axis=1)), 1e-9))
        if len(O) < 2:
            out.append(EllipsoidFit.failed(prior, "need contours in >= 2 views", sum(len(x) for x in O), len(O)))
            continue
        out.append(ellipsoid_from_rays(np.vstack(O), np.vstack(D), np.concatenate(VI), c0, prior=prior,
                                       pixel_m=float(np.median(scale)) if scale else None,
                                       edge_sigma_m=edge_sigma_m, ambiguity=ambiguity))
    return out


def _silhouette_spheroids(rig, bubbles, samples, edge_offset_px, edge_sigma_m):
    """`ellipsoids_from_silhouettes` with the vertical-axis prior and no ambiguity measure (the pipeline's
    cone method), every step batched over the frame's bubbles: contour sampling (`contour_samples_batch`),
    the sub-pixel edges of each image in one call, one back-projection per camera, one Levenberg-Marquardt
    over all spheroids (`_solve_spheroids`)."""
    B = len(bubbles)
    if B == 0:
        return []
    V = max(len(views) for views, _ in bubbles)
    flat = [(b, k, v) for b, (views, _) in enumerate(bubbles) for k, v in enumerate(views)]
    X, N, valid = _contour_frames([v[1] for _, _, v in flat], samples)
    E = _offset_edge(X, N, edge_offset_px)
    # sub-pixel edges: one call per (image, threshold)
    groups: dict = {}
    for q, (_, _, v) in enumerate(flat):
        if len(v) >= 4 and valid[q]:
            if v[3] is None:
                raise InputError("contour_samples: a sub-pixel edge from `image` needs the `threshold` that "
                                 "made the contour")
            groups.setdefault((id(v[2]), float(v[3])), (v[2], []))[1].append(q)
    for (_, thr), (img, qs) in groups.items():
        qs = np.asarray(qs)
        Es = _subpixel_edge(np.asarray(img), thr, X[qs].reshape(-1, 2), N[qs].reshape(-1, 2),
                            E[qs].reshape(-1, 2))
        E[qs] = Es.reshape(len(qs), samples, 2)
    O = np.full((B, V, samples, 3), np.nan)
    D = np.full((B, V, samples, 3), np.nan)
    ok = np.zeros((B, V, samples), bool)
    by_cam: dict = {}
    for q, (b, k, v) in enumerate(flat):
        if valid[q]:
            by_cam.setdefault(v[0], []).append(q)
    fb = np.array([b for b, _, _ in flat], int)
    fk = np.array([k for _, k, _ in flat], int)
    for cam, qs in by_cam.items():
        qs = np.asarray(qs)
        o, d = rig.backproject(cam, E[qs].reshape(-1, 2))
        bi, ki = fb[qs], fk[qs]
        O[bi, ki] = o.reshape(len(qs), samples, 3)
        D[bi, ki] = d.reshape(len(qs), samples, 3)
        ok[bi, ki] = True
    nviews = np.bincount(fb[valid], minlength=B)
    c0 = np.array([np.asarray(c, float).reshape(3) for _, c in bubbles])
    # metres per pixel of each view at the centre guess: mean ray distance / mean sample radius (px)
    Ev = np.full((B, V, samples, 2), np.nan)
    Ev[fb, fk] = E
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        w = c0[:, None, None, :] - O
        perp = np.linalg.norm(w - (w * D).sum(3)[..., None] * D, axis=3)
        rad = np.linalg.norm(Ev - Ev.mean(2, keepdims=True), axis=3).mean(2)
        sc = np.nanmean(perp, axis=2) / np.maximum(rad, 1e-9)          # (B, V); NaN: no view / no finite ray
    pix = _row_nanmedian(sc)                                           # all-NaN rows: no scale (NaN)
    out = _spheroid_fits_batch(O, D, ok, c0, pix, edge_sigma_m=edge_sigma_m)
    for b in range(B):
        if nviews[b] < 2:
            out[b] = EllipsoidFit.failed("vertical-axis", "need contours in >= 2 views", int(ok[b].sum()),
                                         int(nviews[b]))
    return out
