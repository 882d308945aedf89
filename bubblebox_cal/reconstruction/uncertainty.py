"""Error bars per bubble: a standard deviation of each bubble's volume, equivalent diameter, mean position and
rise speed from two sources, reported separately and combined (docs/reconstruction-outputs.md).

- calibration: the bundle's `calibration_covariance` (`bundle.covariance`) propagated linearly along each
  principal direction of the covariance (one sigma; sigma^2 = sum_k dq_k^2). Per bubble, its representative
  observation (the sized one nearest the row's volume) is turned into silhouette pixels -- the rim of its
  spheroid seen from each camera, projected through the exact refractive camera -- once where that
  observation is (size) and once at the mean of the clean centres (position); plus the pixels of the two ends
  of the fitted z(t) line and, for each overlap observation, its two centre pixels. What moves is the
  calibration, the pixels stay: exactly the error a wrong calibration makes. The moved rays are Jacobian-based
  (`_moved_rays`: a one-sigma step of each camera parameter alone, pose steps re-using the camera's rays,
  combined per direction); the spheroid's change is two Gauss-Newton steps of the cone fit's own tangency
  problem (`shape._spheroid_rj`) from the nominal spheroid, every bubble and direction in one batch (agrees
  with a full re-fit to < 0.5 %); line ends re-triangulated; an overlap centre (on the chord of a merged
  silhouette) moves along the clean view's ray by the chord midpoint's slide along the moved epipolar curve
  (`_overlap_moves`). The error is common to all bubbles: the flux's calibration sigma sums each direction's
  volume changes over the bubbles before squaring (fully correlated where they are), never divides by
  sqrt(N). Cost: a few % of the pipeline (docs/benchmarks.md "error-bars").
- silhouette: from each track's own data -- the frame-to-frame scatter of the bubble's per-frame estimates
  (edge noise, pixelisation, segmentation, the fit's response to them): the row's volume is a median over n
  sized frames, so sigma = sqrt(pi/2) s / sqrt(n), s the sample standard deviation, at least the edge-location
  scatter each frame's fit residuals give through (J^T J)^-1; positions and the z(t) slope from the scatter
  of the path about its local straight line (each point against the interpolation of its neighbours, so that
  a smooth zig-zag or acceleration is not counted as noise), sigma_mean = s / sqrt(n),
  sigma_slope = s_z / sqrt(sum (t - mean t)^2). A bias of the size method (the same in every frame: on the
  simulator the sizes of small or blurred bubbles come out small) is not noise: the data cannot show it and it
  is not folded into sigma (docs/reconstruction-outputs.md, "Validation").

A bundle without a covariance: the calibration term is NaN (and so is the combined sigma) and the summary
says so; never zero. Single-view bubbles (depth guessed) get NaN everywhere: no error bar is honest there.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from bubblebox_cal.bundle import covariance as _cov
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.ray_cache import CachedRig
from bubblebox_cal.geometry.triangulation import triangulate_midpoint
from bubblebox_cal.reconstruction import shape

# the row fields that get `<name>_std`, `<name>_std_calibration`, `<name>_std_silhouette`
QUANTITIES = ("volume_m3", "equivalent_diameter_m", "rise_speed_m_s", "mean_x_m", "mean_y_m", "mean_z_m")
SOURCES = ("calibration", "silhouette")
RIM_SAMPLES = 16
# an extra edge-location uncertainty (px) persistent over a track, from the user's own validation; none by default
# (the size sigma comes from the track's data; the cone fit's size bias is documented, not folded into sigma)
EDGE_SIGMA_PX = 0.0
_FULL_REFIT = False
GN_STEPS = 2     # Gauss-Newton steps from the nominal fit per principal direction (_responses)
MEDIAN_EFFICIENCY = float(np.sqrt(np.pi / 2))   # standard error of a median / that of a mean (normal data)
MISSING = ("the bundle carries no calibration covariance (`calibration_covariance`): the calibration share of "
           "every error bar (`*_std_calibration`, and so `*_std`) is NaN, not zero; rebuild the bundle from a "
           "calibration (`bubblebox-cal stereo` result.json -> `bundle import --rig`, or the demo) to get it")


@dataclasses.dataclass(frozen=True)
class CalibrationCovariance:
    """The bundle's covariance as principal directions: `params` (the section's parameter records), `S` (K, n)
    rows = one-sigma directions, `frame_from_rig` (4x4) the frame the reconstruction's rig is in."""
    params: list
    S: np.ndarray
    frame_from_rig: np.ndarray
    source: str = "bundle"

    @classmethod
    def from_bundle(cls, bundle_rig, frame_from_rig=None, cams=None) -> "CalibrationCovariance | None":
        """From a `BundleRig` (None when it carries no covariance). `frame_from_rig`: the pose of the rig frame
        in the frame the pipeline's rig uses (`world_from_rig` for `in_world`; identity for the rig itself)."""
        info = getattr(bundle_rig, "info", None)
        sec = getattr(info, "calibration_covariance", None) if info is not None else None
        if not sec:
            return None
        params, C = _cov.parse(sec, bundle_rig, str(getattr(info, "path", "bundle")))
        P, S = _cov.principal_directions(params, C, cams)
        W = np.eye(4) if frame_from_rig is None else np.asarray(frame_from_rig, float)
        return cls(P, S, W, sec.get("source", "bundle"))


def _exact(rig):
    return rig.rig if isinstance(rig, CachedRig) else rig


def _row_tracks(rows, tracks):
    """The track of each row (bubble_rows' order), None where it does not match."""
    order = sorted(tracks, key=lambda tr: (tr.frames[0], tr.id))
    out = []
    for k, r in enumerate(rows):
        tr = order[k] if k < len(order) else None
        ok = tr is not None and tr.frames[0] == r["first_frame"] and len(tr.obs) == r["n_frames"]
        out.append(tr if ok else None)
    return out


def _interp_scatter(t, X) -> np.ndarray:
    """Per-column noise sigma of samples X (n, m) at times t (n,): each inner point against the linear
    interpolation of its neighbours, r = x1 - (w0 x0 + w2 x2), var r = s^2 (1 + w0^2 + w2^2). NaN for n < 4."""
    t = np.asarray(t, float)
    X = np.asarray(X, float).reshape(len(t), -1)
    if len(t) < 4:
        return np.full(X.shape[1], np.nan)
    t0, t1, t2 = t[:-2], t[1:-1], t[2:]
    span = t2 - t0
    ok = span > 0
    w0 = np.where(ok, (t2 - t1) / np.where(ok, span, 1.0), 0.5)
    w2 = 1.0 - w0
    r = X[1:-1] - (w0[:, None] * X[:-2] + w2[:, None] * X[2:])
    return np.sqrt(np.mean(r ** 2 / (1.0 + w0 ** 2 + w2 ** 2)[:, None], axis=0))


def _path_at(t, tc, Xc, k: int = 4) -> np.ndarray:
    """The path (tc (n,), Xc (n,3)) at time t: linear interpolation inside, the straight line through the k
    nearest points outside (a rising bubble's path continues; a constant would count the rise as error)."""
    if tc[0] <= t <= tc[-1]:
        return np.array([np.interp(t, tc, Xc[:, j]) for j in range(3)])
    sl = slice(0, k) if t < tc[0] else slice(-k, None)
    A = np.c_[np.ones(len(tc[sl])), tc[sl]]
    c = np.linalg.lstsq(A, Xc[sl], rcond=None)[0]
    return c[0] + c[1] * t


def silhouette_terms(row, tr, probe, edge_sigma_px: float) -> tuple[dict, list[str]]:
    """(the silhouette share {quantity: sigma}, why some are NaN [reasons]) of one stereo bubble, from its own data: the frame-to-frame scatter
    of its per-frame estimates along the track, for sizes with the edge-location scatter of each frame's fit
    (its residuals at the solution through (J^T J)^-1) as a floor; plus, when the user gives one, an extra
    edge-location term `edge_sigma_px` persistent over the track (every silhouette edge of the bubble placed
    that far out or in, dV/V = delta (2/a_h + 1/a_v)). A bias of the size method (the same in every frame) is
    invisible to the data and not in sigma (docs/reconstruction-outputs.md)."""
    out = dict.fromkeys(QUANTITIES, np.nan)
    why = []
    sized = [o for o in tr.obs if o.sized and not o.monocular]
    v = np.array([o.volume_m3 for o in sized], float)
    v = v[np.isfinite(v)]
    V = row["volume_m3"]
    ax = np.asarray(row.get("semi_axes_m", [np.nan] * 3), float)
    a_h, a_v = float(np.sqrt(abs(ax[0] * ax[1]))), float(ax[2])
    m_px = probe.m_per_px if probe is not None and probe.ok else np.nan
    edge = V * edge_sigma_px * m_px * (2.0 / a_h + 1.0 / a_v)
    # the edge-location scatter of each sized frame from its own fit: sigma(ln V) = (rms / a_h) g^T(J^T J)^-1 g /
    # sqrt(rays) (`_prepare`); a floor for the frame-to-frame scatter, which also sees segmentation changes
    rr = np.array([(o.fit_rms_m, o.fit_rays) for o in sized if o.fit_rms_m is not None and o.fit_rays], float)
    lnv = getattr(probe, "lnV_per_edge", np.nan) if probe is not None and probe.ok else np.nan
    s_fit = V * float(np.sqrt(np.mean((lnv * rr[:, 0] / a_h) ** 2 / rr[:, 1]))) if len(rr) else np.nan
    if len(v) >= 3:
        s_track = float(np.std(v, ddof=1))
        s_frame = max(s_track, s_fit) if np.isfinite(s_fit) else s_track
        out["volume_m3"] = float(np.hypot(MEDIAN_EFFICIENCY * s_frame / np.sqrt(len(v)), edge))
        out["equivalent_diameter_m"] = row["equivalent_diameter_m"] / 3.0 * out["volume_m3"] / V
    else:
        why.append(f"silhouette share of the sizes: {len(v)} sized stereo frames (3 needed for a scatter)")
    clean = [(t, o.centre_m) for t, o in zip(tr.times, tr.obs) if o.positioned and not o.overlap]
    if not all(o.positioned for o in tr.obs):
        why.append("silhouette share of the position and rise speed: a single-view (unpositioned) centre in the track")
    elif len(clean) < 4:
        # the centres' noise is measured on the clean ones only (an overlap centre's own error is what is
        # measured against them); with fewer than 4 there is no scatter to measure, and a guess would not be
        # the bubble's own (issue 20's touching-bubble tracks: most frames on a merged silhouette)
        why.append(f"silhouette share of the position and rise speed: {len(clean)} clean stereo centres of "
                   f"{len(tr.obs)} frames (4 needed for a scatter; the others on merged silhouettes)")
    else:
        tc = np.array([c[0] for c in clean])
        Xc = np.array([c[1] for c in clean], float)
        sz = float(_interp_scatter(tc, Xc[:, 2:3])[0])
        # a clean stereo centre: sz vertically and sqrt(2) sz horizontally (the vertical is seen by both views,
        # each horizontal axis by one; the horizontal path zig-zags, so its own scatter would count the motion
        # as noise). A centre placed on the chord of a merged silhouette (overlap): the rms distance of the
        # track's overlap centres from the clean path interpolated at their times, on top
        s_clean = np.array([np.sqrt(2.0) * sz, np.sqrt(2.0) * sz, sz])
        ov = [(t, o.centre_m) for t, o in zip(tr.times, tr.obs) if o.overlap]
        s_ov = s_clean
        if ov:
            r = np.array([np.asarray(x, float) - _path_at(t, tc, Xc) for t, x in ov])
            s_ov = np.sqrt(np.mean(r ** 2, axis=0) + s_clean ** 2)
        sig = np.array([s_ov if o.overlap else s_clean for o in tr.obs])
        n = len(tr.obs)
        out["mean_x_m"], out["mean_y_m"], out["mean_z_m"] = (np.sqrt(np.sum(sig ** 2, axis=0)) / n).tolist()
        t = np.asarray(tr.times, float)
        w = (t - t.mean()) / np.sum((t - t.mean()) ** 2)       # the least-squares slope's weights
        out["rise_speed_m_s"] = float(np.sqrt(np.sum(w ** 2 * sig[:, 2] ** 2)))
    return out, why


def _rim_points(c, a_h, a_v, p, n=RIM_SAMPLES):
    """Points (B, n, 3) of the rims of vertical spheroids (centres c (B,3), semi-axes a_h, a_h, a_v (B,)) seen
    from p (B,3): where the rays from p touch them (the polar plane of p meets the surface); valid (B,) where p
    is outside."""
    s = np.stack([a_h, a_h, a_v], 1)
    u = (p - c) / s                          # viewpoint in unit-sphere coordinates
    uu = np.sum(u * u, 1)
    ok = uu > 1.0
    uu = np.where(ok, uu, 2.0)
    ref = np.where((np.abs(u[:, 2]) < 0.9 * np.sqrt(uu))[:, None], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    e1 = np.cross(u, ref)
    e1 /= np.maximum(np.linalg.norm(e1, axis=1), 1e-300)[:, None]
    e2 = np.cross(u / np.sqrt(uu)[:, None], e1)
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    y = (u / uu[:, None])[:, None, :] + np.sqrt(1.0 - 1.0 / uu)[:, None, None] * (
        np.cos(th)[None, :, None] * e1[:, None, :] + np.sin(th)[None, :, None] * e2[:, None, :])
    return c[:, None, :] + y * s[:, None, :], ok


def _line_ends(tr):
    """(t_first, t_last, X(t_first), X(t_last)) of the least-squares straight line through the positioned path."""
    sel = [(t, o.centre_m) for t, o in zip(tr.times, tr.obs) if o.positioned]
    if len(sel) < 2:
        return None
    t = np.array([s[0] for s in sel])
    X = np.array([s[1] for s in sel], float)
    if t[-1] <= t[0]:
        return None
    A = np.c_[np.ones_like(t), t]
    coef = np.linalg.lstsq(A, X, rcond=None)[0]
    return t[0], t[-1], coef[0] + coef[1] * t[0], coef[0] + coef[1] * t[-1]


class _Probe:
    """One bubble's pixels: the rim of its spheroid in both views, once where its representative observation
    is (for the size: the sized observation nearest the row's volume, which the median picks) and once at the
    row's mean centre of its clean observations (for the mean position), the pixels of the two ends of its
    z(t) line, and the two centre pixels of each overlap observation (a centre on the chord of a merged
    silhouette: triangulated from the clean view's centre pixel and the chord's midpoint, which lies on the
    refractive epipolar curve of that pixel -- so it moves along the clean view's ray when the calibration
    changes, not as a spheroid's centre does)."""

    def __init__(self, row, tr, cams):
        use = [o for o in tr.obs if o.sized and not o.monocular] or [o for o in tr.obs if o.positioned]
        o = min(use, key=lambda ob: abs(ob.volume_m3 - row["volume_m3"]))
        ax = np.asarray(o.semi_axes_m, float)
        a_h, a_v = float(np.sqrt(abs(ax[0] * ax[1]))), float(ax[2])
        ends = _line_ends(tr)
        self.ok = bool(np.isfinite(a_h * a_v) and a_h > 0 and a_v > 0 and ends is not None)
        if not self.ok:
            return
        self.a_h, self.a_v = a_h, a_v
        self.dt = ends[1] - ends[0]
        ov = [ob for ob in tr.obs if ob.overlap and ob.first_view in cams and ob.chord_px is not None
              and np.all(np.isfinite(np.concatenate(ob.chord_px)))]
        clean = [np.asarray(ob.centre_m, float) for ob in tr.obs if not ob.overlap]
        self.n = len(tr.obs)
        if not clean or len(clean) + len(ov) != self.n:   # overlaps not modelled: all move as the spheroid
            ov, clean = [], [np.asarray(row["mean_centre_m"], float)] * self.n
        self.n_clean = len(clean)
        # (first view, other view, chord tuple) of each overlap observation
        self.ov = [(ob.first_view, next(c for c in cams if c != ob.first_view), ob.chord_px) for ob in ov]
        # the rise speed is the least-squares slope of z(t) over the positioned observations, sum_i w_i z_i:
        # (time, weight w_i) of each modelled overlap observation, whose height moves as `_overlap_moves` says,
        # not as the line's (a track ending on overlaps, as issue 20's touching-bubble splitting and longer
        # tracks make common, had its rise speed's calibration share underestimated up to 5x)
        pos = [(t, ob) for t, ob in zip(tr.times, tr.obs) if ob.positioned]
        tp = np.array([t for t, _ in pos], float)
        wp = (tp - tp.mean()) / np.sum((tp - tp.mean()) ** 2)
        w_of = {id(ob): (t, w) for (t, ob), w in zip(pos, wp)}
        self.t0 = ends[0]
        self.ov_tw = [w_of.get(id(ob), (np.nan, 0.0)) for ob in ov]
        self.c0 = {"size": np.asarray(o.centre_m, float), "centre": np.mean(clean, axis=0)}
        self.pts = np.vstack([ends[2], ends[3]])


def _prepare(probes, rig, cams):
    """The pixels of every probe (`_Probe.px`, `m_per_px`), three projection calls per camera for all bubbles:
    the centres, their rays' origins (the viewpoints in water), the rims and line ends."""
    live = [p for p in probes if p.ok]
    if not live:
        return
    L = len(live)
    C = np.array([[p.c0["size"], p.c0["centre"]] for p in live]).reshape(2 * L, 3)
    ah = np.repeat([p.a_h for p in live], 2)
    av = np.repeat([p.a_v for p in live], 2)
    for p in live:
        p.px = {}
    m_px = np.zeros((L, len(cams)))
    for ci, cam in enumerate(cams):
        px, valid = rig.project_valid(cam, C)
        o, _ = rig.backproject(cam, np.where(valid[:, None], px, 0.0))
        P, good = _rim_points(C, ah, av, np.where(valid[:, None], o, C + 1.0))
        good &= valid
        E = np.array([p.pts for p in live])                                   # (L, 2, 3)
        allpts = np.concatenate([P.reshape(L, 2 * RIM_SAMPLES, 3), E], 1)     # (L, 2n + 2, 3)
        pix, v = rig.project_valid(cam, allpts.reshape(-1, 3))
        pix, v = pix.reshape(L, -1, 2), v.reshape(L, -1)
        if ci == 0:
            Ps, Os = P.reshape(L, 2, RIM_SAMPLES, 3)[:, 0], o[0::2]
            rims_by_view = [(Ps, Os)]
        else:
            rims_by_view.append((P.reshape(L, 2, RIM_SAMPLES, 3)[:, 0], o[0::2]))
        for j, p in enumerate(live):
            if not (good[2 * j] and good[2 * j + 1] and v[j].all()):
                p.ok = False
                continue
            p.px[cam] = pix[j]
            Pj, rim = P[2 * j], pix[j, :RIM_SAMPLES]    # the size rim's length in metres over its length in px
            m_px[j, ci] = (np.sum(np.linalg.norm(np.diff(Pj, axis=0), axis=1))
                           / max(np.sum(np.linalg.norm(np.diff(rim, axis=0), axis=1)), 1e-12))
    # the size fit's sensitivity to edge noise: g^T (J^T J)^-1 g of d ln V (g = (0, 0, 0, 2, 1)) for the rays of
    # the size rims (from the viewpoints in water to the tangent points: tangent by construction), per ray
    O = np.concatenate([np.repeat(Ov[:, None, :], RIM_SAMPLES, 1) for _, Ov in rims_by_view], 1)
    D = np.concatenate([Pv - Ov[:, None, :] for Pv, Ov in rims_by_view], 1)
    D /= np.maximum(np.linalg.norm(D, axis=2, keepdims=True), 1e-300)
    c0 = np.array([p.c0["size"] for p in live])
    r0 = np.array([p.a_h for p in live])
    x0 = np.zeros((L, 5))
    x0[:, 4] = np.log(np.array([p.a_v for p in live]) / r0)
    with np.errstate(all="ignore"):
        _, J = shape._spheroid_rj(np.nan_to_num(O), np.nan_to_num(D), np.ones(O.shape[:2]), x0, c0, r0)
        JT = J.transpose(0, 2, 1)
        g = np.array([0.0, 0.0, 0.0, 2.0, 1.0])
        gCg = np.einsum("i,bij,j->b", g, np.linalg.pinv(JT @ J), g) * O.shape[1]
    for j, p in enumerate(live):
        if p.ok:
            p.lnV_per_edge = float(np.sqrt(gCg[j]))     # sigma(ln V) = this * (edge sigma / a_h) / sqrt(rays)
            p.m_per_px = float(np.mean(m_px[j]))
            # overlap observations: the clean view's centre pixel / the chord's midpoint, one per camera
            for cam in cams:
                extra = np.array([ch[0] if f == cam else ch[1] for f, _, ch in p.ov], float).reshape(-1, 2)
                p.px[cam] = np.vstack([p.px[cam], extra])


class _Backprojector:
    """`Rig.backproject` of fixed pixels through many rigs that share camera and lens objects (what
    `covariance.perturbed_rig` does for the blocks it does not move): the lens unprojection is done once per lens
    object, the housing trace once per camera object, each rig only applies its pose. The same steps as
    `Camera.backproject_valid` and `Rig.backproject` (NaN where invalid)."""

    def __init__(self, pixels: dict):
        self.px = pixels
        self.lens: dict = {}
        self.cam: dict = {}

    def __call__(self, rig) -> dict:
        out = {}
        for name, px in self.px.items():
            c = rig.cameras[name]
            if id(c) not in self.cam:
                if id(c.lens) not in self.lens:
                    self.lens[id(c.lens)] = (c.lens, *c.lens.unproject(px))
                _, dirs, valid = self.lens[id(c.lens)]
                if c.housing is None:
                    o, d, ok = np.zeros_like(dirs), dirs.copy(), valid
                else:
                    o, d, ok = c.housing.trace_out(dirs.copy())
                    ok = valid & ok
                o, d = o.copy(), d.copy()
                o[~ok], d[~ok] = np.nan, np.nan
                self.cam[id(c)] = (c, o, d)
            _, o, d = self.cam[id(c)]
            T = rig.rig_from_camera[name]
            out[name] = (poses.transform(T, o), poses.rotate(T, d))
        return out


def _moved_rays(exact, live, cams, cal: CalibrationCovariance):
    """(nominal rays, [rays moved by each principal direction]) of the live probes' pixels. Jacobian-based: the
    rays' derivatives with respect to each camera parameter by a one-sigma step of that parameter alone (a
    pose step re-uses the camera's rays, a housing step the lens unprojection: `_Backprojector`), combined
    linearly per direction -- one unprojection per lens parameter instead of one per direction and camera."""
    bp = _Backprojector({cam: np.vstack([p.px[cam] for p in live]) for cam in cams})
    base = bp(exact)
    sig = np.sqrt(np.sum(cal.S ** 2, axis=0))                     # sqrt(diag C) of the section's parameters
    dO = {cam: np.zeros((len(sig),) + base[cam][0].shape) for cam in cams}
    dD = {cam: np.zeros((len(sig),) + base[cam][1].shape) for cam in cams}
    for q, sq in enumerate(sig):
        if not sq > 0:
            continue
        # only that parameter (a zero delta of another block would still rebuild its lens or housing)
        r = bp(_cov.perturbed_rig(exact, [cal.params[q]], [sq], cal.frame_from_rig))
        for cam in cams:
            dO[cam][q] = (r[cam][0] - base[cam][0]) / sq
            dD[cam][q] = (r[cam][1] - base[cam][1]) / sq
    moved = []
    for srow in cal.S:
        rays = {}
        for cam in cams:
            d = base[cam][1] + np.tensordot(srow, dD[cam], axes=1)
            rays[cam] = (base[cam][0] + np.tensordot(srow, dO[cam], axes=1), d / np.linalg.norm(d, axis=-1)[..., None])
        moved.append(rays)
    return base, moved


def _closest_on_first(o1, d1, o2, d2):
    """The point of ray 1 nearest ray 2 (..., 3) (unit directions)."""
    w = o1 - o2
    b = np.sum(d1 * d2, -1)
    den = np.maximum(1.0 - b * b, 1e-12)
    s = (b * np.sum(d2 * w, -1) - np.sum(d1 * w, -1)) / den
    return o1 + s[..., None] * d1


def _overlap_moves(rig, base, moved, live, cams, start):
    """The change (K, M, 3) of the live probes' M overlap centres in each moved rig (rays `moved`, as `_rays`
    gives them; the pixels after each probe's rims and line ends: the clean view's centre pixel p1 in that view,
    the chord's midpoint m in the other). The clean view's pixel keeps its pixel (ray 1 moves with the rig);
    the moved epipolar curve of p1 crosses the merged silhouette delta px (along the curve's normal n) from m,
    the midpoint slides by delta dm/dn (measured on the silhouette by the frame stage) and the centre is where
    the new midpoint's ray meets ray 1 -- as the frame stage triangulates it. Linearised with the other view's
    projection Jacobian at the nominal centre (one projection call per camera pair), no call per rig."""
    n_px = 2 * RIM_SAMPLES + 2
    who = [(start[j] + n_px + q, cams.index(f), cams.index(g), ch)
           for j, p in enumerate(live) for q, (f, g, ch) in enumerate(p.ov)]
    idx = np.array([w[0] for w in who])
    fi = np.array([w[1] for w in who])
    gi = np.array([w[2] for w in who])
    nrm = np.array([w[3][2] for w in who], float)
    sl = np.array([w[3][3] for w in who], float)
    tan = np.stack([nrm[:, 1], -nrm[:, 0]], 1)

    def pick(rays, which):
        o = np.stack([rays[c][0][idx] for c in cams])        # (V, M, 3)
        d = np.stack([rays[c][1][idx] for c in cams])
        r = np.arange(len(idx))
        return o[which, r], d[which, r]

    def feet(rays):
        o1, d1 = pick(rays, fi)
        o2, d2 = pick(rays, gi)
        return _closest_on_first(o1, d1, o2, d2), _closest_on_first(o2, d2, o1, d1), d1
    X0, _, _ = feet(base)
    # the other view's projection Jacobian (2x3 per centre) at the nominal centre, central differences
    h = 1e-6
    Jg = np.zeros((len(idx), 2, 3))
    steps = np.concatenate([np.eye(3), -np.eye(3)]) * h
    for g in set(gi.tolist()):
        q = np.flatnonzero(gi == g)
        Q = (X0[q][:, None, :] + steps[None]).reshape(-1, 3)
        y, _ = rig.project_valid(cams[g], Q)
        y = y.reshape(len(q), 6, 2)
        Jg[q] = ((y[:, :3] - y[:, 3:]) / (2 * h)).transpose(0, 2, 1)
    out = []
    for rays in moved:
        Y1, Y2, d1 = feet(rays)
        e = np.einsum("mij,mj->mi", Jg, Y1 - Y2)             # pi'(Y1) - m (pi'(Y2) = m)
        delta = np.sum(e * nrm, 1)
        rho = np.sum(tan * np.einsum("mij,mj->mi", Jg, d1), 1)    # px along the curve per metre along ray 1
        lam = (delta * np.sum(sl * tan, 1) - np.sum(e * tan, 1)) / np.where(np.abs(rho) > 0, rho, np.nan)
        out.append(Y1 + lam[:, None] * d1 - X0)
    return np.array(out)


def _responses(base, moved, live, cams, base_rig):
    """Linearised responses of every live probe to the rigs whose rays are `moved` (a list of K ray sets, as
    `_moved_rays` gives them), against the nominal rays `base`: (dlnV (K, L), d mean centre (K, L, 3), d slope
    (K, L)). The spheroid's change is ONE Gauss-Newton step of the cone fit's own tangency problem
    (`shape._spheroid_rj`, the batched fit's residuals and analytic Jacobian) from the nominal solution,
    dx = -(J^T J)^-1 J^T (r_moved - r_nominal), every bubble, rim and direction in one batch; the z(t) line's
    ends and the overlap centres are re-triangulated (exact, cheap)."""
    n = RIM_SAMPLES
    L, K = len(live), len(moved)
    sizes = np.array([len(p.px[cams[0]]) for p in live])
    start = np.r_[0, np.cumsum(sizes)[:-1]]
    ri = start[:, None] + np.arange(2 * n)[None, :]                   # (L, 2n): size rim then centre rim
    c0 = np.array([[p.c0["size"], p.c0["centre"]] for p in live]).reshape(2 * L, 3)
    r0 = np.repeat([p.a_h for p in live], 2)
    xl = np.zeros((2 * L, 5))
    xl[:, 4] = np.repeat([np.log(p.a_v / p.a_h) for p in live], 2)

    def rim_rays(rays):
        O = np.stack([rays[c][0][ri] for c in cams], 2)               # (L, 2n, V, 3)
        D = np.stack([rays[c][1][ri] for c in cams], 2)
        O = O.reshape(L, 2, n, len(cams), 3).transpose(0, 1, 3, 2, 4).reshape(2 * L, len(cams) * n, 3)
        D = D.reshape(L, 2, n, len(cams), 3).transpose(0, 1, 3, 2, 4).reshape(2 * L, len(cams) * n, 3)
        return O, D

    O0, D0 = rim_rays(base)
    m = np.ones(O0.shape[:2])
    res0, J = shape._spheroid_rj(O0, D0, m, xl, c0, r0)
    JT = J.transpose(0, 2, 1)
    G = np.linalg.pinv(JT @ J) @ JT                                    # (2L, 5, N)
    OK = np.concatenate([rim_rays(rays)[0] for rays in moved])
    DK = np.concatenate([rim_rays(rays)[1] for rays in moved])
    t = lambda a: np.tile(a, (K,) + (1,) * (a.ndim - 1))             # noqa: E731
    resK, _ = shape._spheroid_rj(OK, DK, t(m), t(xl), t(c0), t(r0))
    dx = -(t(G) @ (resK - t(res0))[..., None])[..., 0]
    # a second step, re-linearised: the centre moves by a few % of the radius per sigma, and the size's
    # response to that is not linear enough for one step (one step: volume sigma off by up to 2x, two: < 1 %)
    for _ in range(GN_STEPS - 1):
        r1, J1 = shape._spheroid_rj(OK, DK, t(m), t(xl) + dx, t(c0), t(r0))
        J1T = J1.transpose(0, 2, 1)
        dx = dx - (np.linalg.pinv(J1T @ J1) @ (J1T @ r1[..., None]))[..., 0]
    dx = dx.reshape(K, L, 2, 5)
    if _FULL_REFIT:     # validation only (benchmarks): the batched LM to convergence instead of one step
        c0K, r0K = t(c0) + t(r0)[:, None] * t(xl)[:, 0:3], t(r0)
        xK, _ = shape._solve_spheroids(OK, DK, t(m), c0K, r0K)
        x0K = t(xl)
        dx = np.concatenate([xK[:, 0:3], xK[:, 3:] - x0K[:, 3:]], 1).reshape(K, L, 2, 5)
    dlnV = 2.0 * dx[:, :, 0, 3] + dx[:, :, 0, 4]
    dc_sph = r0[1::2][None, :, None] * dx[:, :, 1, 0:3]               # (K, L, 3)
    # ends of the z(t) line: midpoint triangulation, as the pipeline places stereo centres from two pixels
    a, b = cams[:2]
    ei = (start + 2 * n)[:, None] + np.arange(2)[None, :]

    def end_z(rays):
        X, _, ok = triangulate_midpoint(rays[a][0][ei].reshape(-1, 3), rays[a][1][ei].reshape(-1, 3),
                                        rays[b][0][ei].reshape(-1, 3), rays[b][1][ei].reshape(-1, 3))
        return np.where(ok, X[:, 2], np.nan).reshape(L, 2)
    z0 = end_z(base)
    dt = np.array([p.dt for p in live])
    dS = np.array([((end_z(rays) - z0) @ [-1.0, 1.0]) / dt for rays in moved])
    # the mean centre: clean observations move as the spheroid's centre, overlap ones as `_overlap_moves` says
    dC = dc_sph * np.array([p.n_clean / p.n for p in live])[None, :, None]
    who = [(j, ov) for j, p in enumerate(live) for ov in p.ov]
    if who:
        dX = _overlap_moves(base_rig, base, moved, live, cams, start)                # (K, M, 3)
        jj = np.array([j for j, _ in who])
        nn = np.array([live[j].n for j in jj], float)
        for k in range(K):
            np.add.at(dC[k], jj, dX[k] / nn[:, None])
        # the slope sum_i w_i dz_i: the line's end changes stand for every positioned observation moving as a
        # clean centre on the line (dz0 + (dz1 - dz0)(t - t0)/dt; sum w_i = 0, sum w_i t_i = 1); an overlap
        # observation's height moves by its own dz instead
        tw = np.array([tw for p in live for tw in p.ov_tw], float)            # (M, 2)
        t0 = np.array([live[j].t0 for j in jj])
        for k, rays in enumerate(moved):
            dz = end_z(rays) - z0                                               # (L, 2)
            lin = dz[jj, 0] + (dz[jj, 1] - dz[jj, 0]) * (tw[:, 0] - t0) / dt[jj]
            np.add.at(dS[k], jj, tw[:, 1] * (dX[k][:, 2] - lin))
    return dlnV, dC, dS


def calibration_terms(rows, probes, rig, cams, cal: CalibrationCovariance):
    """(per-row {quantity: sigma}, per-row volume change along each principal direction (N, K)) of the
    stereo rows; NaN where a bubble cannot be probed. Linearised at one sigma along each principal direction
    (the rays are moved by the exact refractive rig so moved; the fit by one Gauss-Newton step)."""
    exact = _exact(rig)
    K = len(cal.S)
    live_i = [i for i, p in enumerate(probes) if p.ok]
    dV = np.full((len(rows), K), np.nan)
    dX = np.full((len(rows), K, 3), np.nan)
    dS = np.full((len(rows), K), np.nan)
    if live_i:
        live = [probes[i] for i in live_i]
        base, moved = _moved_rays(exact, live, cams, cal)
        a, b, c = _responses(base, moved, live, cams, exact)
        dV[live_i], dX[live_i], dS[live_i] = a.T, b.transpose(1, 0, 2), c.T
    out = []
    for i, r in enumerate(rows):
        rel = float(np.sqrt(np.sum(dV[i] ** 2)))
        d = {"volume_m3": rel * r["volume_m3"], "equivalent_diameter_m": rel / 3.0 * r["equivalent_diameter_m"],
             "rise_speed_m_s": float(np.sqrt(np.sum(dS[i] ** 2)))}
        d["mean_x_m"], d["mean_y_m"], d["mean_z_m"] = np.sqrt(np.sum(dX[i] ** 2, axis=0)).tolist()
        if not probes[i].ok:
            d = dict.fromkeys(QUANTITIES, np.nan)
        out.append(d)
    return out, dV * np.array([r["volume_m3"] for r in rows])[:, None]


class _NoProbe:
    ok = False


def add_error_bars(rows, tracks, rig, options, calibration: CalibrationCovariance | None, duration_s: float,
                   crossing=None) -> dict:
    """Add `<quantity>_std`, `_std_calibration`, `_std_silhouette` to every row (in place); return the
    summary's fields (the flux's sigma and how the error bars were made)."""
    mono_mode = options.mono
    cams = tuple(options.cams)
    trs = _row_tracks(rows, tracks)
    n_dir = 0 if calibration is None else len(calibration.S)
    exact = _exact(rig)
    probes = [_Probe(r, tr, cams) if tr is not None and not r["monocular"] and not mono_mode else _NoProbe()
              for r, tr in zip(rows, trs)]
    _prepare(probes, exact, cams)
    if calibration is not None and not mono_mode and n_dir:
        cal, dV = calibration_terms(rows, probes, rig, cams, calibration)
    elif calibration is not None and not mono_mode:     # a covariance of zero: the calibration is exact
        cal = [dict.fromkeys(QUANTITIES, 0.0) for _ in rows]
        dV = np.zeros((len(rows), 1))
    else:
        cal, dV = [dict.fromkeys(QUANTITIES, np.nan) for _ in rows], np.full((len(rows), 1), np.nan)
    n_with = 0
    edge_px = float(getattr(options, "edge_sigma_px", EDGE_SIGMA_PX))
    for r, tr, c, pr in zip(rows, trs, cal, probes):
        if mono_mode or r["monocular"]:
            why = ["monocular mode (depth guessed)" if mono_mode else "single-view bubble (depth guessed)"]
            sil = c = dict.fromkeys(QUANTITIES, np.nan)
        elif tr is None:
            why, sil = ["the row does not match its track"], dict.fromkeys(QUANTITIES, np.nan)
        else:
            sil, why = silhouette_terms(r, tr, pr, edge_px)
            if calibration is None:
                why.append("calibration share: no calibration_covariance in the bundle")
            elif not pr.ok:
                why.append("calibration share: the bubble could not be probed (its rim or path leaves a view)")
        for q in QUANTITIES:
            a, b = float(c[q]), float(sil[q])
            r[f"{q}_std"] = float(np.hypot(a, b))   # NaN when either share is
            r[f"{q}_std_calibration"] = a
            r[f"{q}_std_silhouette"] = b
        for share, d in (("calibration", c), ("silhouette", sil)):
            bad = [q for q in QUANTITIES if not np.isfinite(d[q])]
            if bad and not any(w.startswith(share) or "depth guessed" in w or "track" in w for w in why):
                why.append(f"{share} share of {', '.join(bad)}: not computable")
        # every NaN in the error bars of a row is explained here ("" when there is none)
        r["error_bars_missing"] = "; ".join(why)
        n_with += bool(np.isfinite(r["volume_m3_std"]))
    # the flux: bubbles crossing the plane; calibration shares summed per direction (correlated)
    idx = [i for i, r in enumerate(rows) if r["crossing_time_s"] is not None] if crossing is None else crossing
    T = duration_s if duration_s > 0 else np.nan
    if idx:
        f_cal = float(np.sqrt(np.sum(np.sum(dV[idx], axis=0) ** 2))) / T
        f_sil = float(np.sqrt(np.sum([rows[i]["volume_m3_std_silhouette"] ** 2 for i in idx]))) / T
    else:
        f_cal = 0.0 if calibration is not None else np.nan
        f_sil = 0.0
    without = [rows[i]["id"] for i in idx if not np.isfinite(rows[i]["volume_m3_std"])]
    fields = {
        "flux_m3_s_std": float(np.hypot(f_cal, f_sil)),
        "flux_m3_s_std_calibration": f_cal, "flux_m3_s_std_silhouette": f_sil,
        "flux_ml_min_std": float(np.hypot(f_cal, f_sil)) * 6e7,
        "error_bars": {
            "calibration": ("missing" if calibration is None else
                            f"bundle covariance ({calibration.source}): {n_dir} principal directions of "
                            f"{len(calibration.params)} camera parameters, linearised (rays by one-sigma steps per parameter, "
                            "the cone fit by Gauss-Newton steps)"),
            "calibration_available": calibration is not None,
            "silhouette": "frame-to-frame scatter of the per-frame estimates along each track (sizes: at least "
                          "the edge-location scatter of each frame's fit residuals)"
                          + (f", plus an edge-location uncertainty of {edge_px:g} px persistent over the track"
                             if edge_px else ""),
            "edge_sigma_px": edge_px,
            "bubbles_with_error_bars": n_with, "bubbles": len(rows),
            "flux_crossing_bubbles_without_error_bars": without,
            "not_included": ["the world frame's own uncertainty (up_sigma_deg)", "counting (Poisson) statistics "
                             "of the flux", "the size method's model error (shape prior)",
                             "the cone fit's size bias (silhouettes of small or blurred bubbles come out small: "
                             "about -0.07/d_mm^2 relative volume on sharp simulated images, -0.18/d_mm^2 with blur; "
                             "docs/reconstruction-outputs.md)"],
        },
    }
    return fields
