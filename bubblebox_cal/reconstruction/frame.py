"""One stereo (or single) frame -> bubble observations: detection, refractive epipolar matching, triangulation,
size from both silhouettes, overlaps resolved one-to-many, leftover single-view silhouettes.

Positions are in the frame of the rig it is given (the bundle's world frame in the pipeline: +z up), metres.
"""
from __future__ import annotations

import cv2
import numpy as np

from bubblebox_cal.geometry.triangulation import triangulate_midpoint
from bubblebox_cal.reconstruction import detection, matching, shape
from bubblebox_cal.reconstruction import roi as _roi
from bubblebox_cal.reconstruction.observation import Observation
from bubblebox_cal.reconstruction.options import EPIPOLAR_DEPTHS_M, SHAPE_METHODS, ReconstructionError


def _bbox(det) -> tuple:
    """(x, y, w, h) of a detection's silhouette pixels."""
    x0, y0 = det.pixels.min(0)
    x1, y1 = det.pixels.max(0)
    return int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)


def monocular_centre(rig, cam: str, px: np.ndarray) -> np.ndarray:
    """Single-view position: the point of the pixel's ray nearest the corridor axis (rig z axis)."""
    o, d = rig.backproject(cam, px.reshape(1, 2))
    return _nearest_to_axis(o, d)[0]


def _nearest_to_axis(o, d):
    """Points (N,3) of rays (o + s d, s >= 0) nearest the corridor axis (rig z axis)."""
    dh = d[:, :2]
    s = -(o[:, :2] * dh).sum(1) / np.maximum((dh * dh).sum(1), 1e-12)
    return o + np.maximum(s, 0.0)[:, None] * d


def mono_scale_m_per_px(rig, cam: str, distance_m: float) -> float:
    """The fixed pixel-to-metre ratio of `cam` at `distance_m` along its optical axis (paper §3.4 / Table 1
    'Mono'): the spacing of the rays of pixels +-10 px around the principal point on the plane normal to the
    optical axis at that distance (refraction included, so it is the scale at the image centre)."""
    pp = np.asarray(rig.cameras[cam].lens.intrinsics()[2:4], float)
    P = _plane_points(rig, cam, np.array([pp - [10, 0], pp + [10, 0], pp - [0, 10], pp + [0, 10]]), distance_m)
    return float(0.5 * (np.linalg.norm(P[1] - P[0]) + np.linalg.norm(P[3] - P[2])) / 20.0)


def _plane_points(rig, cam, px, distance_m):
    """Rig-frame points where the pixels' rays meet the plane normal to `cam`'s optical axis at `distance_m`
    from its centre."""
    T = rig.rig_from_camera[cam]
    c, axis = T[:3, 3], T[:3, 2]
    o, d = rig.backproject(cam, np.asarray(px, float).reshape(-1, 2))
    s = ((c + distance_m * axis - o) @ axis) / (d @ axis)
    return o + s[:, None] * d


def corridor_distance_m(rig, cam: str) -> float:
    """Distance (m) from `cam`'s centre to the corridor centre (rig origin) along its optical axis."""
    T = rig.rig_from_camera[cam]
    return float(-T[:3, 3] @ T[:3, 2])


def _stereo_sizes(rig, a, b, items):
    """Size of bubbles from their two silhouettes: `items` = [(rays of view `a`'s filled silhouette, rays of
    view `b`'s, centre x (rig, m))] -> per item (semi-axes (3,), volume with the prior, volume without the
    prior, vertical-extent ratio, horizontal-extent ratio).

    With the prior (vertical symmetry axis, horizontal cross-section with its axes across the two views): each
    view gives one horizontal semi-axis h and the vertical one; V = 4/3 pi h_a h_b mean(v_a, v_b).
    Without the prior: the largest ellipsoid with a vertical axis inside the intersection of the two viewing
    cones; its horizontal cross-section is the largest ellipse in the parallelogram the two silhouette strips
    (half-widths h_a, h_b, crossing at the angle theta between the views) form: area pi h_a h_b / sin(theta).
    The two coincide at 90 deg; the gap (the two-view ambiguity) grows as 1/sin(theta) at small baselines."""
    if not items:
        return []
    H, Vv, U = shape.silhouette_axes_batch(rig, [(a, ra, x) for ra, _, x in items]
                                           + [(b, rb, x) for _, rb, x in items])
    n = len(items)
    out = []
    for q in range(n):
        ha, va, ua, hb, vb, ub = H[q], Vv[q], U[q], H[n + q], Vv[n + q], U[n + q]
        v = 0.5 * (va + vb)
        sin_t = max(float(np.linalg.norm(np.cross(ua, ub))), 1e-3)
        vol = shape.ellipsoid_volume(ha, hb, v)
        r = max(va, vb) / max(min(va, vb), 1e-12)
        rh = max(ha, hb) / max(min(ha, hb), 1e-12)
        out.append((np.array([ha, hb, v]), vol, vol / sin_t, r, rh))
    return out


def _mono_obs(rig, cam, det, scale, distance_m):
    """Monocular observation at the assumed distance with the fixed pixel-to-metre ratio: rotationally
    symmetric about the vertical (prior) or the sphere of the same projected area (no prior)."""
    u, v = det.pixels[:, 0], det.pixels[:, 1]
    ah, av = 2 * np.sqrt(np.var(u)) * scale, 2 * np.sqrt(np.var(v)) * scale
    x = _plane_points(rig, cam, det.centre_px, distance_m)[0]
    return Observation(centre_m=x, semi_axes_m=np.array([ah, ah, av]), volume_m3=shape.ellipsoid_volume(ah, ah, av),
                       volume_noprior_m3=float(4 / 3 * np.pi * (ah * av) ** 1.5), monocular=True, camera=cam)


def _chord_slide(poly, det, m, h_px=1.0):
    """How the chord midpoint `m` of `poly` through `det` moves when the polyline shifts sideways: (unit
    normal n (2,) of the polyline at m, dm/dn (2,) px per px), a secant over +-h_px (one-sided where the
    shifted line misses the silhouette; zero slide where both miss). The error bars use it: a calibration
    change moves the epipolar curve, and the midpoint slides along it (by whole lobes where the curve grazes
    a merged pair) -- the overlap centre's depth follows."""
    P = poly[np.all(np.isfinite(poly), 1)]
    seg = np.diff(P, axis=0)
    L = np.linalg.norm(seg, axis=1)
    good = L > 0
    if len(P) < 2 or not good.any():
        return np.full(2, np.nan), np.full(2, np.nan)
    u = np.clip(np.einsum("ij,ij->i", m - P[:-1], seg) / np.where(good, L * L, 1.0), 0.0, 1.0)
    dist = np.linalg.norm(P[:-1] + u[:, None] * seg - m, axis=1)
    k = int(np.argmin(np.where(good, dist, np.inf)))
    t = seg[k] / L[k]
    n = np.array([-t[1], t[0]])
    mp, _ = _chord_midpoint(P + h_px * n, det)
    mm, _ = _chord_midpoint(P - h_px * n, det)
    if mp is not None and mm is not None:
        s = (mp - mm) / (2.0 * h_px)
    elif mp is not None:
        s = (mp - m) / h_px
    elif mm is not None:
        s = (m - mm) / h_px
    else:
        s = n.copy()
    return n, s


def _chord_midpoint(poly, det, step_px=0.5):
    """Midpoint (px) of the part of polyline `poly` (D,2) inside the silhouette `det`, its length (px); None when
    the polyline misses it."""
    P = poly[np.all(np.isfinite(poly), 1)]
    if len(P) < 2:
        return None, 0.0
    x0, y0 = det.pixels.min(0)
    x1, y1 = det.pixels.max(0)
    lo, hi = P.min(0), P.max(0)   # the samples lie in the vertices' box: most polylines miss the silhouette
    if lo[0] > x1 + 0.5 or hi[0] < x0 - 0.5 or lo[1] > y1 + 0.5 or hi[1] < y0 - 0.5:
        return None, 0.0
    seg = np.diff(P, axis=0)
    n = np.maximum(np.ceil(np.linalg.norm(seg, axis=1) / step_px).astype(int), 1)
    # every segment sampled at linspace(0, 1, n_k, endpoint=False), all segments at once
    k = np.repeat(np.arange(len(seg)), n)
    j = np.arange(k.size) - np.repeat(np.cumsum(n) - n, n)
    pts = P[k] + (j * (1.0 / n[k]))[:, None] * seg[k]
    pts = pts[(pts[:, 0] >= x0 - 0.5) & (pts[:, 0] <= x1 + 0.5) & (pts[:, 1] >= y0 - 0.5) & (pts[:, 1] <= y1 + 0.5)]
    if len(pts) == 0:
        return None, 0.0
    x0, y0, x1, y1 = int(x0), int(y0), int(x1), int(y1)
    grid = np.zeros((y1 - y0 + 1, x1 - x0 + 1), bool)
    grid[det.pixels[:, 1].astype(int) - y0, det.pixels[:, 0].astype(int) - x0] = True
    q = np.rint(pts).astype(int)
    ok = (q[:, 0] >= x0) & (q[:, 0] <= x1) & (q[:, 1] >= y0) & (q[:, 1] <= y1)
    ok[ok] = grid[q[ok, 1] - y0, q[ok, 0] - x0]
    if ok.sum() < 2:
        return None, 0.0
    inn = pts[ok]
    return 0.5 * (inn[0] + inn[-1]), float(np.linalg.norm(inn[-1] - inn[0]))


def merged_silhouette(det, *, min_solidity: float = 0.93, min_ellipse_ratio: float = 1.05) -> bool:
    """True when a silhouette looks like two overlapping bubbles: not convex enough (area over the area of its
    convex hull grown by half a pixel < `min_solidity`) or not filling its fitted ellipse (area over the
    cv2.fitEllipse area < `min_ellipse_ratio`; a single back-lit ellipse fills ~1.09 of it because the fit runs
    through the boundary pixel centres). On the Table 1 scene: 0.6 % of single silhouettes and 81 % of merged
    ones are flagged."""
    hull = cv2.convexHull(det.contour.reshape(-1, 1, 2).astype(np.int32))
    sol = det.area_px / max(cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0, 1.0)
    (_, _), (ma, mi), _ = det.ellipse
    return bool(sol < min_solidity or det.area_px / max(np.pi * ma * mi / 4, 1e-9) < min_ellipse_ratio)


def reconstruct_frame(rig, images: dict, cams=("cam0", "cam1"), *, gate_px: float = 4.0,
                      max_size_ratio: float = 1.35, max_ray_gap_m: float = 0.003,
                      mono_distance_m: float | None = None, rois: dict | None = None,
                      shape_method: str = "cone", backgrounds: dict | None = None,
                      split_touching: bool = True, fixed_threshold: tuple = ()) -> dict:
    """One frame -> {"bubbles": [Observation], "detections": {cam: n}, "edge": n, "overlap": n}.

    Observations (`observation.Observation`) in `rig`'s frame; overlap = one silhouette of a merged pair:
    position from the clean view's ray and the merged view's silhouette, size from the clean view with the
    prior. Detections touching the image border are counted
    and excluded (their silhouettes are cut), and so are those touching the camera's region of interest
    `rois[cam]` (x, y, w, h) when given. `rig` is best a `ray_cache.CachedRig` (silhouette pixels are
    back-projected once per sequence). `shape_method`: "moments" (second moments of each back-projected
    silhouette, the prior) or "cone" (`shape.ellipsoids_from_silhouettes`: a vertical spheroid tangent to the
    rays of both contours, sub-pixel edges from the images). `backgrounds`: {camera: per-pixel back-light model}
    for uneven light (`detection.background_model`). `split_touching`: silhouettes that look like two bubbles
    are split along their distance-transform saddle (`detection.split_touching`); the parts are matched like
    any silhouette, their observations positioned but not sized (the cut is not an edge). `fixed_threshold`:
    cameras detected with the fixed dark-rim threshold (deconvolved frames: their ringing breaks a blob's
    darkest level, and deblurring was validated with the fixed one)."""
    if shape_method not in SHAPE_METHODS:
        raise ReconstructionError(f"shape_method {shape_method!r}: use one of {SHAPE_METHODS}")
    dets, n_edge = {}, 0
    for c in cams:
        ds = detection.detect(images[c], background=None if backgrounds is None else backgrounds.get(c),
                              adaptive=c not in fixed_threshold)
        if split_touching and len(cams) == 2:
            ds = [p for d in ds for p in (detection.split_touching(d) if merged_silhouette(d) else [d])]
        cut = [d.touches_edge or (rois is not None and rois.get(c) is not None
                                  and _roi.touches_roi_border(_bbox(d), rois[c])) for d in ds]
        n_edge += sum(cut)
        dets[c] = [d for d, k in zip(ds, cut) if not k]
    if len(cams) == 1:
        c = cams[0]
        D = mono_distance_m if mono_distance_m is not None else corridor_distance_m(rig, c)
        scale = mono_scale_m_per_px(rig, c, D)
        # a silhouette of two bubbles is neither a size nor a position: the tracks bridge it
        keep = [d for d in dets[c] if not merged_silhouette(d)]
        return {"bubbles": [_mono_obs(rig, c, d, scale, D) for d in keep], "detections": {c: len(dets[c])},
                "edge": n_edge, "overlap": len(dets[c]) - len(keep), "quality": _quality(dets, {c: keep})}
    a, b = cams
    merged = {c: [(not d.split) and merged_silhouette(d) for d in dets[c]] for c in cams}
    ca = np.array([d.centre_px for d in dets[a]]).reshape(-1, 2)
    cb = np.array([d.centre_px for d in dets[b]]).reshape(-1, 2)
    # the filled silhouettes' pixel rays: one back-projection per camera (a CachedRig fills the tiles not yet
    # cached in one call), sliced per detection
    all_rays, starts = {}, {}
    for c in cams:
        n_px = [len(d.pixels) for d in dets[c]]
        starts[c] = np.r_[0, np.cumsum(n_px)].astype(int)
        all_rays[c] = (rig.backproject(c, np.concatenate([d.pixels for d in dets[c]])) if dets[c]
                       else (np.empty((0, 3)), np.empty((0, 3))))

    def rays(c, k):
        i0, i1 = starts[c][k], starts[c][k + 1]
        return all_rays[c][0][i0:i1], all_rays[c][1][i0:i1]

    depths = EPIPOLAR_DEPTHS_M
    polys = (matching.epipolar_polylines(rig, a, ca, b, depths) if len(ca) else np.zeros((0, len(depths), 2)))
    cost = matching.polyline_distances(polys, cb) if len(ca) and len(cb) else np.zeros((len(ca), len(cb)))
    gate = cost <= gate_px
    gate &= ~np.array(merged[a], bool).reshape(-1, 1) & ~np.array(merged[b], bool).reshape(1, -1)
    # candidate pairs: triangulate, measure both silhouettes, refuse inconsistent sizes
    cand = {}
    pair_rays = {}
    idx = np.argwhere(gate)
    if len(idx):
        oa, da = rig.backproject(a, ca[idx[:, 0]])
        ob, db = rig.backproject(b, cb[idx[:, 1]])
        X, gap, ok = triangulate_midpoint(oa, da, ob, db)
        keep = ok & (gap <= max_ray_gap_m)
        for n_, (i, j) in enumerate(idx):
            pair_rays[(int(i), int(j))] = {a: (oa[n_], da[n_]), b: (ob[n_], db[n_])}
        for i, j in idx[~keep]:
            gate[i, j] = False
        kept = np.flatnonzero(keep)
        sizes = _stereo_sizes(rig, a, b, [(rays(a, idx[q, 0]), rays(b, idx[q, 1]), X[q]) for q in kept])
        for q, (axes, vol, vol_np, r, rh) in zip(kept, sizes):
            i, j = idx[q]
            # a silhouette of two bubbles merged in one view fails the extent ratios and is not measured as one
            if not np.isfinite(r * rh * vol) or r > max_size_ratio or rh > max_size_ratio:
                gate[i, j] = False
                continue
            epi = float(cost[i, j])
            cost[i, j] += 20.0 * (r - 1.0)
            cand[(i, j)] = (X[q], axes, vol, vol_np, epi, float(gap[q]))
    pairs = matching.assign(cost, gate)
    obs = []
    used = {a: set(), b: set()}
    fits = [None] * len(pairs)
    if shape_method == "cone" and pairs:
        thr0 = {c: 0.5 * (detection.background_level(images[c]) + detection.DARK_LEVEL) for c in cams}

        def thr(c, d):   # the detection's own edge level (adaptive detection), the fixed one otherwise
            return d.threshold if np.isfinite(d.threshold) else thr0[c]
        fits = shape.ellipsoids_from_silhouettes(
            rig, [([(a, dets[a][i].contour, images[a], thr(a, dets[a][i])),
                    (b, dets[b][j].contour, images[b], thr(b, dets[b][j]))],
                   cand[(i, j)][0]) for i, j in pairs], prior="vertical-axis", ambiguity=False)
    for (i, j), fit in zip(pairs, fits):
        x, axes, vol, vol_np, epi, gap = cand[(i, j)]
        o = Observation(centre_m=x, semi_axes_m=axes, volume_m3=vol, volume_noprior_m3=vol_np, epipolar_px=epi,
                        ray_gap_m=gap, view_rays=pair_rays.get((int(i), int(j))),
                        split=bool(dets[a][i].split or dets[b][j].split))
        if fit is not None:
            o.volume_moments_m3 = vol
            if fit.success:   # the cone fit's spheroid; its centre is a 3D measurement too
                o.centre_m, o.semi_axes_m, o.volume_m3 = fit.centre_m, fit.semi_axes_m, fit.volume_m3
                o.volume_noprior_m3 = fit.volume_m3 * vol_np / vol
                o.fit_rms_m, o.fit_rays = fit.rms_m, fit.n_rays
            else:             # no size from this pair (NaN + flag upstream, never the other method silently)
                o.sized, o.shape_failed = False, True
        if o.split:           # a silhouette cut from touching bubbles: the cut is no edge, the size not a size
            o.sized = False
        obs.append(o)
        used[a].add(i)
        used[b].add(j)
    # one-to-many: clean silhouettes of one view whose epipolar curves run through ONE silhouette of the other
    # view that none of them matched alone (two bubbles merged there)
    n_overlap = 0
    for (c1, c2, P12) in ((a, b, polys), (b, a, None)):
        free1 = [i for i in range(len(dets[c1])) if i not in used[c1] and not merged[c1][i]]
        free2 = [j for j in range(len(dets[c2])) if j not in used[c2]]
        if not free1 or not free2:
            continue
        cen1 = np.array([dets[c1][i].centre_px for i in free1])
        P = P12[free1] if P12 is not None else matching.epipolar_polylines(rig, c1, cen1, c2, depths)
        hits, poly_of = {}, {}
        for k, i in enumerate(free1):
            for j in free2:
                m, L = _chord_midpoint(P[k], dets[c2][j])
                if m is not None:
                    hits.setdefault(j, []).append((i, m, L))
                    poly_of[(j, i)] = k
        tries = [(j, i, m) for j, lst in hits.items() if len(lst) >= (1 if merged[c2][j] else 2)
                 for i, m, _ in lst]
        if not tries:
            continue
        # every try of this pass at once: two back-projections, one triangulation, one batch of moments
        o1, d1 = rig.backproject(c1, np.array([dets[c1][i].centre_px for _, i, _ in tries]).reshape(-1, 2))
        o2, d2 = rig.backproject(c2, np.array([m for _, _, m in tries]).reshape(-1, 2))
        X, g, ok = triangulate_midpoint(o1, d1, o2, d2)
        ok = ok & (g <= max_ray_gap_m)
        H, Vv, _ = shape.silhouette_axes_batch(rig, [(c1, rays(c1, tries[q][1]), X[q]) for q in np.flatnonzero(ok)])
        size = dict(zip(np.flatnonzero(ok).tolist(), zip(H, Vv)))
        placed_by = {}
        for q, (j, i, _) in enumerate(tries):
            if q not in size:
                continue
            h, v = size[q]
            if not np.isfinite(h * v):
                continue
            vol = shape.ellipsoid_volume(h, h, v)
            m = tries[q][2]
            chord = (np.asarray(dets[c1][i].centre_px, float), m, *_chord_slide(P[poly_of[(j, i)]], dets[c2][j], m))
            placed_by.setdefault(j, []).append((i, Observation(centre_m=X[q], semi_axes_m=np.array([h, h, v]),
                                                               volume_m3=vol, volume_noprior_m3=vol, overlap=True,
                                                               sized=False, first_view=c1, chord_px=chord)))
        for j in hits:
            placed = placed_by.get(j, [])
            if placed and len(placed) >= (1 if merged[c2][j] else 2):
                for i, o in placed:
                    obs.append(o)
                    used[c1].add(i)
                used[c2].add(j)
                n_overlap += len(placed)
    # leftover silhouettes: single-view observations, all of a camera's at once
    for c in cams:
        left = [k for k in range(len(dets[c])) if k not in used[c]]
        if not left:
            continue
        o, dr = rig.backproject(c, np.array([dets[c][k].centre_px for k in left]).reshape(-1, 2))
        X = _nearest_to_axis(o, dr)
        H, Vv, _ = shape.silhouette_axes_batch(rig, [(c, rays(c, k), x) for k, x in zip(left, X)])
        for q, k in enumerate(left):
            h, v = H[q], Vv[q]
            if not np.isfinite(h * v):
                continue
            vol = shape.ellipsoid_volume(h, h, v)
            obs.append(Observation(centre_m=X[q], semi_axes_m=np.array([h, h, v]), volume_m3=vol,
                                   volume_noprior_m3=vol, monocular=True, camera=c, ray=(o[q], dr[q]),
                                   merged=merged[c][k], positioned=False))
    stereo = {a: [dets[a][i] for i, _ in pairs], b: [dets[b][j] for _, j in pairs]}
    return {"bubbles": obs, "detections": {c: len(dets[c]) for c in cams}, "edge": n_edge, "overlap": n_overlap,
            "quality": _quality(dets, stereo), "bubble_sized": {c: _bubble_sized(rig, c, dets[c]) for c in cams}}


# silhouettes smaller than this equivalent diameter (m) at the corridor centre are specks (particles, debris):
# the stereo match rate is taken over the larger ones (a turbid sequence's specks pair with nothing)
SPECK_DIAMETER_M = 0.001


def _bubble_sized(rig, cam: str, dets) -> int:
    """How many of `dets` are at least SPECK_DIAMETER_M across (area-equivalent, at the corridor centre)."""
    if not dets:
        return 0
    a_min = np.pi / 4 * (SPECK_DIAMETER_M / mono_scale_m_per_px(rig, cam, corridor_distance_m(rig, cam))) ** 2
    return int(sum(d.area_px >= a_min for d in dets))


def _quality(dets, measured) -> dict:
    """What the validity check needs from a frame: the contrasts and edge widths (px) of the silhouettes that
    were measured (`measured`: stereo pairs; specks and debris that pair with nothing do not count), and how many
    of all kept detections were split from touching bubbles."""
    n_split = int(sum(d.split for c in dets for d in dets[c]))
    ds = [d for c in measured for d in measured[c]]
    return {"contrast": [float(d.contrast) for d in ds if np.isfinite(d.contrast) and not d.split],
            "edge_width_px": [float(d.edge_width_px) for d in ds if np.isfinite(d.edge_width_px) and not d.split],
            "split": n_split, "n": int(sum(len(v) for v in dets.values()))}

