"""The reconstruction pipeline: stereo image sequence + calibrated rig -> 3D bubbles, tracks, statistics.

Depends on numpy, scipy, OpenCV, the bundle loader's Rig and the session reader only.
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import cv2
import numpy as np

from bubblebox_cal.geometry.ray_cache import CachedRig
from bubblebox_cal.geometry.triangulation import triangulate_midpoint
from bubblebox_cal.reconstruction import detection, matching, shape, tracking
from bubblebox_cal.reconstruction import roi as _roi
from bubblebox_core.errors import InputError


class ReconstructionError(InputError):
    """Input the pipeline cannot reconstruct from (message names the input and the fix)."""


def _depths(rig, cam_a) -> np.ndarray:
    """Ray depths (m from the housing) spanning the corridor, for the epipolar polylines."""
    return np.linspace(0.005, 0.40, 80)


SHAPE_METHODS = ("moments", "cone")


def _bbox(det) -> tuple:
    """(x, y, w, h) of a detection's silhouette pixels."""
    x0, y0 = det.pixels.min(0)
    x1, y1 = det.pixels.max(0)
    return int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)


def monocular_centre(rig, cam: str, px: np.ndarray) -> np.ndarray:
    """Single-view position: the point of the pixel's ray nearest the corridor axis (rig z axis)."""
    o, d = rig.backproject(cam, px.reshape(1, 2))
    o, d = o[0], d[0]
    dh = d[:2]
    s = -float(o[:2] @ dh) / max(float(dh @ dh), 1e-12)
    return o + max(s, 0.0) * d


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


def _stereo_size(rig, a, det_a, rays_a, b, det_b, rays_b, x):
    """Size of one bubble from its two silhouettes at centre `x` (rig, m) -> (semi-axes (3,), volume with the
    prior, volume without the prior, vertical-extent ratio, horizontal-extent ratio).

    With the prior (vertical symmetry axis, horizontal cross-section with its axes across the two views): each
    view gives one horizontal semi-axis h and the vertical one; V = 4/3 pi h_a h_b mean(v_a, v_b).
    Without the prior: the largest ellipsoid with a vertical axis inside the intersection of the two viewing
    cones; its horizontal cross-section is the largest ellipse in the parallelogram the two silhouette strips
    (half-widths h_a, h_b, crossing at the angle theta between the views) form: area pi h_a h_b / sin(theta).
    The two coincide at 90 deg; the gap (the two-view ambiguity) grows as 1/sin(theta) at small baselines."""
    ha, va, ua = shape.silhouette_axes(rig, a, det_a.pixels, x, rays_a)
    hb, vb, ub = shape.silhouette_axes(rig, b, det_b.pixels, x, rays_b)
    v = 0.5 * (va + vb)
    sin_t = max(float(np.linalg.norm(np.cross(ua, ub))), 1e-3)
    vol = shape.ellipsoid_volume(ha, hb, v)
    r = max(va, vb) / max(min(va, vb), 1e-12)
    rh = max(ha, hb) / max(min(ha, hb), 1e-12)
    return np.array([ha, hb, v]), vol, vol / sin_t, r, rh


def _mono_obs(rig, cam, det, scale, distance_m):
    """Monocular observation at the assumed distance with the fixed pixel-to-metre ratio: rotationally
    symmetric about the vertical (prior) or the sphere of the same projected area (no prior)."""
    u, v = det.pixels[:, 0], det.pixels[:, 1]
    ah, av = 2 * np.sqrt(np.var(u)) * scale, 2 * np.sqrt(np.var(v)) * scale
    x = _plane_points(rig, cam, det.centre_px, distance_m)[0]
    return {"centre_m": x, "semi_axes_m": np.array([ah, ah, av]), "volume_m3": shape.ellipsoid_volume(ah, ah, av),
            "volume_noprior_m3": float(4 / 3 * np.pi * (ah * av) ** 1.5), "monocular": True, "camera": cam,
            "sized": True, "positioned": True, "overlap": False}


def _chord_midpoint(poly, det, step_px=0.5):
    """Midpoint (px) of the part of polyline `poly` (D,2) inside the silhouette `det`, its length (px); None when
    the polyline misses it."""
    P = poly[np.all(np.isfinite(poly), 1)]
    if len(P) < 2:
        return None, 0.0
    seg = np.diff(P, axis=0)
    n = np.maximum(np.ceil(np.linalg.norm(seg, axis=1) / step_px).astype(int), 1)
    pts = np.concatenate([P[k] + np.linspace(0, 1, n[k], endpoint=False)[:, None] * seg[k] for k in range(len(seg))])
    x0, y0 = det.pixels.min(0)
    x1, y1 = det.pixels.max(0)
    pts = pts[(pts[:, 0] >= x0 - 0.5) & (pts[:, 0] <= x1 + 0.5) & (pts[:, 1] >= y0 - 0.5) & (pts[:, 1] <= y1 + 0.5)]
    if len(pts) == 0:
        return None, 0.0
    W = int(x1 - x0 + 1)
    inside = set(((det.pixels[:, 1] - y0) * W + (det.pixels[:, 0] - x0)).astype(int).tolist())
    q = np.rint(pts).astype(int)
    key = (q[:, 1] - int(y0)) * W + (q[:, 0] - int(x0))
    ok = np.array([k in inside for k in key.tolist()]) & (q[:, 0] >= x0) & (q[:, 0] <= x1)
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
                      shape_method: str = "cone") -> dict:
    """One frame -> {"bubbles": [observation dicts], "detections": {cam: n}, "edge": n, "overlap": n}.

    Observation dicts: centre_m (rig, m), semi_axes_m, volume_m3 (with the prior), volume_noprior_m3,
    monocular, overlap (one silhouette of a merged pair: position from the clean view's ray and the merged
    view's silhouette, size from the clean view with the prior), sized (its size may enter the bubble's
    volume), positioned (its centre is a 3D measurement). Detections touching the image border are counted
    and excluded (their silhouettes are cut), and so are those touching the camera's region of interest
    `rois[cam]` (x, y, w, h) when given. `rig` is best a `ray_cache.CachedRig` (silhouette pixels are
    back-projected once per sequence). `shape_method`: "moments" (second moments of each back-projected
    silhouette, the prior) or "cone" (`shape.ellipsoids_from_silhouettes`: a vertical spheroid tangent to the
    rays of both contours, sub-pixel edges from the images)."""
    if shape_method not in SHAPE_METHODS:
        raise InputError(f"shape_method {shape_method!r}: use one of {SHAPE_METHODS}")
    dets, n_edge = {}, 0
    for c in cams:
        ds = detection.detect(images[c])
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
                "edge": n_edge, "overlap": len(dets[c]) - len(keep)}
    a, b = cams
    merged = {c: [merged_silhouette(d) for d in dets[c]] for c in cams}
    ca = np.array([d.centre_px for d in dets[a]]).reshape(-1, 2)
    cb = np.array([d.centre_px for d in dets[b]]).reshape(-1, 2)
    ray_cache = {}

    def rays(c, k):
        if (c, k) not in ray_cache:
            ray_cache[(c, k)] = rig.backproject(c, dets[c][k].pixels)
        return ray_cache[(c, k)]

    for c in cams:   # one batch per camera: a CachedRig fills the tiles not yet cached in one call
        if dets[c]:
            rig.backproject(c, np.concatenate([d.pixels for d in dets[c]]))

    depths = _depths(rig, a)
    polys = (matching.epipolar_polylines(rig, a, ca, b, depths) if len(ca) else np.zeros((0, len(depths), 2)))
    cost = (np.stack([matching.polyline_distance(p, cb) for p in polys]) if len(ca) and len(cb)
            else np.zeros((len(ca), len(cb))))
    gate = cost <= gate_px
    gate &= ~np.array(merged[a], bool).reshape(-1, 1) & ~np.array(merged[b], bool).reshape(1, -1)
    # candidate pairs: triangulate, measure both silhouettes, refuse inconsistent sizes
    cand = {}
    idx = np.argwhere(gate)
    if len(idx):
        oa, da = rig.backproject(a, ca[idx[:, 0]])
        ob, db = rig.backproject(b, cb[idx[:, 1]])
        X, gap, ok = triangulate_midpoint(oa, da, ob, db)
        for (i, j), x, g, k in zip(idx, X, gap, ok):
            if not k or g > max_ray_gap_m:
                gate[i, j] = False
                continue
            axes, vol, vol_np, r, rh = _stereo_size(rig, a, dets[a][i], rays(a, i), b, dets[b][j], rays(b, j), x)
            # a silhouette of two bubbles merged in one view fails the extent ratios and is not measured as one
            if not np.isfinite(r * rh * vol) or r > max_size_ratio or rh > max_size_ratio:
                gate[i, j] = False
                continue
            cost[i, j] += 20.0 * (r - 1.0)
            cand[(i, j)] = (x, axes, vol, vol_np)
    pairs = matching.assign(cost, gate)
    obs = []
    used = {a: set(), b: set()}
    fits = [None] * len(pairs)
    if shape_method == "cone" and pairs:
        thr = {c: 0.5 * (detection.background_level(images[c]) + detection.DARK_LEVEL) for c in cams}
        fits = shape.ellipsoids_from_silhouettes(
            rig, [([(a, dets[a][i].contour, images[a], thr[a]), (b, dets[b][j].contour, images[b], thr[b])],
                   cand[(i, j)][0]) for i, j in pairs], prior="vertical-axis", ambiguity=False)
    for (i, j), fit in zip(pairs, fits):
        x, axes, vol, vol_np = cand[(i, j)]
        o = {"centre_m": x, "semi_axes_m": axes, "volume_m3": vol, "volume_noprior_m3": vol_np,
             "monocular": False, "overlap": False, "sized": True, "positioned": True}
        if fit is not None:
            o["volume_moments_m3"] = vol
            if fit.success:   # the cone fit's spheroid; its centre is a 3D measurement too
                o.update(centre_m=fit.centre_m, semi_axes_m=fit.semi_axes_m, volume_m3=fit.volume_m3,
                         volume_noprior_m3=fit.volume_m3 * vol_np / vol)
            else:             # no size from this pair (NaN + flag upstream, never the other method silently)
                o.update(sized=False, shape_failed=True)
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
        hits = {}
        for k, i in enumerate(free1):
            for j in free2:
                m, L = _chord_midpoint(P[k], dets[c2][j])
                if m is not None:
                    hits.setdefault(j, []).append((i, m, L))
        for j, lst in hits.items():
            if len(lst) < (1 if merged[c2][j] else 2):
                continue
            placed = []
            for i, m, L in lst:
                o1, d1 = rig.backproject(c1, dets[c1][i].centre_px.reshape(1, 2))
                o2, d2 = rig.backproject(c2, m.reshape(1, 2))
                X, g, ok = triangulate_midpoint(o1, d1, o2, d2)
                if not ok[0] or g[0] > max_ray_gap_m:
                    continue
                h, v, _ = shape.silhouette_axes(rig, c1, dets[c1][i].pixels, X[0], rays(c1, i))
                if not np.isfinite(h * v):
                    continue
                vol = shape.ellipsoid_volume(h, h, v)
                placed.append((i, {"centre_m": X[0], "semi_axes_m": np.array([h, h, v]), "volume_m3": vol,
                               "volume_noprior_m3": vol, "monocular": False, "overlap": True, "sized": False,
                               "positioned": True}))
            if len(placed) >= (1 if merged[c2][j] else 2):
                for i, o in placed:
                    obs.append(o)
                    used[c1].add(i)
                used[c2].add(j)
                n_overlap += len(placed)
    for c in cams:
        for k, d in enumerate(dets[c]):
            if k in used[c]:
                continue
            x = monocular_centre(rig, c, d.centre_px)
            h, v, _ = shape.silhouette_axes(rig, c, d.pixels, x, rays(c, k))
            if not np.isfinite(h * v):
                continue
            o, dr = rig.backproject(c, d.centre_px.reshape(1, 2))
            vol = shape.ellipsoid_volume(h, h, v)
            obs.append({"centre_m": x, "semi_axes_m": np.array([h, h, v]), "camera": c, "ray": (o[0], dr[0]),
                        "volume_m3": vol, "volume_noprior_m3": vol, "monocular": True, "overlap": False,
                        "merged": merged[c][k], "sized": True, "positioned": False})
    return {"bubbles": obs, "detections": {c: len(dets[c]) for c in cams}, "edge": n_edge, "overlap": n_overlap}


_WORK = None   # the per-frame function, inherited by forked workers


def _work(f):
    return _WORK(f)


def _frame_results(one, idx, times, workers):
    """(frame, time, one(frame)) in frame order, computed here or by `workers` forked processes."""
    global _WORK
    if workers == 1 or len(idx) < 2:
        for f, t in zip(idx, times):
            yield f, t, one(f)
        return
    import multiprocessing as mp

    import cv2
    # OpenCV's worker threads do not survive fork (a child's first parallel call would wait on them forever):
    # run OpenCV single-threaded while the workers exist (one process per core anyway)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    _WORK = one
    try:
        with mp.get_context("fork").Pool(min(workers, len(idx))) as pool:
            for f, t, r in zip(idx, times, pool.imap(_work, idx, chunksize=2)):
                yield f, t, r
    finally:
        _WORK = None
        cv2.setNumThreads(threads)


def _shadows_stereo(mono, stereo_tracks) -> bool:
    """True when most rays of a single-view track pass through a stereo track at the same frames: the
    silhouette is a stereo bubble overlapping another in that view, not a separate bubble."""
    hits = 0
    for f, o in zip(mono.frames, mono.obs):
        if _near_stereo_track(f, o, stereo_tracks):
            hits += 1
    return hits > 0.5 * len(mono.obs)


def _track_position(st, f, max_extrapolate: int = 2):
    """A stereo track's centre at frame f (linear inter-/extrapolation of its positioned observations), or
    None when f is more than `max_extrapolate` frames outside it."""
    if f < st.frames[0] - max_extrapolate or f > st.frames[-1] + max_extrapolate:
        return None
    fr = np.array([g for g, o in zip(st.frames, st.obs) if o.get("positioned", True)], float)
    X = np.array([o["centre_m"] for o in st.obs if o.get("positioned", True)])
    if len(fr) == 0:
        return None
    if len(fr) == 1:
        return X[0]
    if f < fr[0] or f > fr[-1]:   # the mean velocity of the 8 nearest observations (averages the zig-zag)
        k = slice(0, 8) if f < fr[0] else slice(-8, None)
        v = np.polyfit(fr[k], X[k], 1)[0]
        ref = 0 if f < fr[0] else -1
        return X[ref] + v * (f - fr[ref])
    return np.array([np.interp(f, fr, X[:, k]) for k in range(3)])


def _trim_ends(tr, *, max_dz_m: float = 0.002, max_trim: int = 3) -> int:
    """Drop up to `max_trim` observations at either end of a track (>= 5 observations) whose height is off the
    straight z(t) line of the rest by more than `max_dz_m` (a bubble rises steadily: such an end is a merged
    silhouette or another bubble picked up while the track was young). Returns the number dropped."""
    n = 0
    for _ in range(2 * max_trim):
        if len(tr.obs) < 5:
            break
        t = np.asarray(tr.times)
        z = np.array([o["centre_m"][2] for o in tr.obs])
        res = {}
        for end, keep in ((0, slice(1, None)), (-1, slice(None, -1))):
            p = np.polyfit(t[keep], z[keep], 1)
            res[end] = abs(np.polyval(p, t[end]) - z[end])
        end = max(res, key=res.get)
        if res[end] <= max_dz_m:
            break
        for lst in (tr.frames, tr.times, tr.obs):
            lst.pop(end)
        n += 1
    return n


def _merged_tracks(tracks) -> set:
    """Indices of 3D tracks that are two bubbles merged in both views: at most of their frames the centre of
    another, at least as long, track (interpolated, or extrapolated up to 3 frames: a blob that splits into two
    tracks) lies inside their (median) ellipsoid's largest semi-axis."""
    out = set()
    for i, a in enumerate(tracks):
        r = float(np.max(np.median([o["semi_axes_m"] for o in a.obs], axis=0)))
        hits = 0
        for f, o in zip(a.frames, a.obs):
            for j, b in enumerate(tracks):
                if j == i or j in out or len(b.obs) < len(a.obs):
                    continue
                X = _track_position(b, f, max_extrapolate=3)
                if X is not None and np.linalg.norm(X - o["centre_m"]) < r:
                    hits += 1
                    break
        if hits > 0.5 * len(a.obs):
            out.add(i)
    return out


def _near_stereo_track(f, o, stereo_tracks) -> bool:
    r = 1.5 * float(np.max(o["semi_axes_m"]))
    for st in stereo_tracks:
        X = _track_position(st, f)
        if X is not None and _ray_point_distance(*o["ray"], X) < r:
            return True
    return False


def _ray_point_distance(o, d, X) -> float:
    w = X - o
    return float(np.linalg.norm(w - (w @ d) * d))


def _crossing_time(tr, z_ref):
    """Time (s) at which a track's positioned path first crosses z = z_ref upwards (linear interpolation between
    the observations on either side), or None when the path does not span the plane."""
    sel = [(t, o["centre_m"][2]) for t, o in zip(tr.times, tr.obs) if o.get("positioned", True)]
    for (t0, z0), (t1, z1) in zip(sel[:-1], sel[1:]):
        if z0 < z_ref <= z1:
            return t0 + (z_ref - z0) / (z1 - z0) * (t1 - t0)
    return None


def reconstruct(rig, session, *, fps: float | None = None, cams=("cam0", "cam1"), progress=None,
                min_track_frames: int = 3, min_monocular_frames: int = 3, flux_plane_z_m: float = 0.0,
                mono_distance_m: float | None = None, max_gap: int = 3, roi=None, deblur=False,
                preprocess_frames: int = 40, shape_method: str = "cone", workers: int = 1) -> dict:
    """Run the pipeline over a `bubblebox_core.session.Session` with the cameras `cams`: two names = stereo (any
    pair of the rig), one name = monocular (the paper's fixed pixel-to-mm ratio at `mono_distance_m`, default
    the camera's distance to the corridor centre). `roi` ("auto", None or {cam: (x, y, w, h)}) and `deblur`
    (False, True, "auto"): the preprocessing stage (`preprocess.Preprocessor`, fitted on up to
    `preprocess_frames` frames spread over the sequence). `shape_method`: see `reconstruct_frame`. `workers`:
    processes for the per-frame work (frames are independent up to tracking; POSIX fork, each worker with its
    own ray cache); the result does not depend on it.
    Returns {"tracks", "rows", "summary", "preprocessor"}."""
    if shape_method not in SHAPE_METHODS:
        raise ReconstructionError(f"shape method {shape_method!r}: use one of {', '.join(SHAPE_METHODS)}")
    if not (isinstance(workers, int) and workers >= 1):
        raise ReconstructionError(f"workers {workers!r}: give a whole number of processes >= 1")
    if not isinstance(rig, CachedRig):
        # sub-pixel rays (centres, contour samples) from the cached whole-pixel rays: < 0.5 um at 0.4 m
        # against the exact model (tests/test_reconstruction_speed.py), saves a refractive call per stage
        rig = CachedRig(rig, subpixel="bilinear")
    cams = tuple(cams)
    if len(cams) not in (1, 2) or len(set(cams)) != len(cams):
        raise ReconstructionError(f"cameras {list(cams)}: give two different cameras (stereo) or one (mono)")
    for c in cams:
        if c not in session.cameras:
            raise ReconstructionError(f"{session.root}: the sequence has cameras {session.cameras}, "
                                      f"the pipeline needs {list(cams)}")
        if c not in rig.cameras:
            raise ReconstructionError(f"the bundle has cameras {rig.names}, the sequence needs {c}")
    mono_mode = len(cams) == 1
    if mono_distance_m is not None and not mono_distance_m > 0:
        raise ReconstructionError(f"mono distance {mono_distance_m} m: give a positive distance")
    idx = session.synchronized_frames(cams) if not mono_mode else session.synchronized_frames([cams[0]])
    if not idx:
        raise ReconstructionError(f"{session.root}: no frame was captured by " + " and ".join(cams))
    times = []
    for f in idx:
        ts = session.frame(cams[0], f).meta.get("timestamp_s")
        if fps is not None or ts is None:
            if fps is None:
                raise ReconstructionError(f"{session.root}: frames carry no timestamp_s; give --fps")
            ts = f / fps
        times.append(float(ts))
    stats = {"detections": {c: 0 for c in cams}, "edge_rejected": 0, "overlap": 0, "stereo_pairs": 0,
             "frames": len(idx)}
    per_frame, det_per_frame = [], []

    def read(f):
        images = {c: session.read_image(c, f, 0) for c in cams}
        for c in cams:
            if images[c].shape[::-1][:2] != (rig.cameras[c].width, rig.cameras[c].height):
                raise ReconstructionError(
                    f"{session.root}: frame {f} of {c} is {images[c].shape[1]}x{images[c].shape[0]}, the "
                    f"bundle's {c} is {rig.cameras[c].width}x{rig.cameras[c].height}: wrong bundle for these images")
        return images

    pre = None
    if roi is not None or deblur:
        from bubblebox_cal.reconstruction.preprocess import Preprocessor
        sample = [idx[k] for k in np.unique(np.linspace(0, len(idx) - 1, min(preprocess_frames, len(idx))).astype(int))]
        frames = [read(f) for f in sample]
        try:
            pre = Preprocessor.fit({c: [im[c] for im in frames] for c in cams}, roi=roi, deblur=deblur)
        except ValueError as e:
            raise ReconstructionError(f"{session.root}: preprocessing: {e}") from None
        del frames
    rois = {c: pre.roi(c) for c in cams} if pre is not None and roi is not None else None
    def one(f):
        images = read(f)
        if pre is not None:
            images = {c: pre.apply(c, images[c])[0] for c in cams}
        return reconstruct_frame(rig, images, cams, mono_distance_m=mono_distance_m, rois=rois,
                                 shape_method=shape_method)

    for n, (f, t, r) in enumerate(_frame_results(one, idx, times, workers)):
        det_per_frame.append([r["detections"][c] for c in cams])
        for c in cams:
            stats["detections"][c] += r["detections"][c]
        stats["edge_rejected"] += r["edge"]
        stats["overlap"] += r["overlap"]
        stats["stereo_pairs"] += sum(not o["monocular"] and not o["overlap"] for o in r["bubbles"])
        per_frame.append((f, t, r["bubbles"]))
        if progress:
            progress(n)
    blank = [c for c in cams if stats["detections"][c] == 0]
    fewest = min(stats["detections"].values())
    match_rate = stats["stereo_pairs"] / fewest if fewest and not mono_mode else None
    # 3D observations (stereo pairs and one-to-many overlaps) are tracked together; single-view ones join a
    # stereo track they shadow or are tracked per camera (their depth is a guess)
    groups = [(f, t, [o for o in obs if not o["monocular"] or mono_mode]) for f, t, obs in per_frame]
    sized_groups = [(f, t, [o for o in g if o["sized"]]) for f, t, g in groups]
    prior = tracking.estimate_rise_speed(sized_groups)
    spread = tracking.rise_speed_spread(sized_groups, prior)
    tracks = tracking.track(groups, prior_rise_m_s=prior, rise_spread_m_s=spread, max_gap=max_gap)
    n_fragments = len(tracks)
    tracks = tracking.merge_fragments(tracks, prior_rise_m_s=prior)
    n_joined = n_fragments - len(tracks)
    n_trimmed = sum(_trim_ends(tr) for tr in tracks) if not mono_mode else 0
    merged = _merged_tracks(tracks) if not mono_mode else set()
    tracks = [tr for k, tr in enumerate(tracks) if k not in merged]
    n_absorbed = n_merged_single = 0
    if not mono_mode:
        stereo_tracks = [tr for tr in tracks if len(tr.obs) >= min_track_frames]
        for c in cams:
            mono = []
            for f, t, obs in per_frame:
                keep = []
                for o in obs:
                    if o["monocular"] and o["camera"] == c:
                        if o["merged"]:
                            n_merged_single += 1   # two bubbles in one silhouette, unresolved: not a bubble
                        elif _near_stereo_track(f, o, stereo_tracks):
                            n_absorbed += 1    # an overlapping view of a tracked 3D bubble
                        else:
                            keep.append(o)
                mono.append((f, t, keep))
            mtr = tracking.track(mono, prior_rise_m_s=prior, rise_spread_m_s=spread, max_gap=max_gap)
            tracks += [tr for tr in mtr if len(tr.obs) >= min_monocular_frames
                       and not _shadows_stereo(tr, stereo_tracks)]
    tracks = [tr for tr in tracks if len(tr.obs) >= (min_monocular_frames if tr.obs[0]["monocular"]
                                                     else min_track_frames)]
    rows = []
    for k, tr in enumerate(sorted(tracks, key=lambda tr: (tr.frames[0], tr.id))):
        sized = [o for o in tr.obs if o["sized"] and (mono_mode or not o["monocular"])]
        use = sized or [o for o in tr.obs if not o["monocular"]] or tr.obs
        vol = float(np.median([o["volume_m3"] for o in use]))
        vol_np = float(np.median([o["volume_noprior_m3"] for o in use]))
        monocular = mono_mode or all(o["monocular"] for o in tr.obs)
        path = np.array([o["centre_m"] for o in tr.obs])
        tc = _crossing_time(tr, flux_plane_z_m)
        cam_of = {cams[0]} if mono_mode else {o.get("camera") for o in tr.obs} if monocular else {None}
        rows.append({"id": k, "camera": cam_of.pop() if len(cam_of) == 1 else None, "n_frames": len(tr.obs), "first_frame": tr.frames[0], "last_frame": tr.frames[-1],
                     "volume_m3": vol, "volume_noprior_m3": vol_np,
                     "equivalent_diameter_m": shape.equivalent_diameter(vol),
                     "rise_speed_m_s": tracking.rise_speed(tr), "monocular": bool(monocular),
                     "sized_frames": len(sized), "overlap_frames": int(sum(o["overlap"] for o in tr.obs)),
                     "crossing_time_s": tc,
                     "mean_centre_m": path.mean(0).tolist(), "frames": list(tr.frames), "path_m": path.tolist(),
                     "semi_axes_m": np.median([o["semi_axes_m"] for o in use], axis=0).tolist()})
    duration = (times[-1] - times[0]) + (times[1] - times[0] if len(times) > 1 else 0.0)
    vols = np.array([r["volume_m3"] for r in rows])
    vols_np = np.array([r["volume_noprior_m3"] for r in rows])
    speeds = np.array([r["rise_speed_m_s"] for r in rows])
    crossing = [r for r in rows if r["crossing_time_s"] is not None]
    flux = float(sum(r["volume_m3"] for r in crossing) / duration) if duration > 0 else 0.0
    n_mono = sum(r["monocular"] for r in rows)
    flags = []
    if match_rate is not None and fewest >= 10 and match_rate < 0.5:
        flags.append(f"only {match_rate:.0%} of the detections of the less busy view found a partner on its "
                     "refractive epipolar curve: wrong bundle for these images, cameras swapped, or the rig moved "
                     "since calibration")
    if not mono_mode and rows and n_mono > 0.2 * len(rows) and not blank:
        flags.append(f"{n_mono} of {len(rows)} bubbles are single-view only (overlaps or one view missing them):"
                     " their depth and size are guesses")
    flags += [f"no bubble detected in {c} in any frame (camera black, covered or wrong exposure?): "
              + ("nothing to reconstruct" if mono_mode else "every result is monocular") for c in blank]
    notes = []
    if pre is not None:
        notes += [f"{c}: {m}" for c, doc in pre.to_json()["cameras"].items() for m in doc["notes"]]
    if mono_mode and rows:
        notes.append(f"monocular mode ({cams[0]}): sizes from a fixed pixel-to-mm ratio at "
                     f"{(mono_distance_m or corridor_distance_m(rig, cams[0])):.3f} m, rotationally symmetric "
                     "bubbles; rise speeds are vertical speeds on that plane, not 3D")
    if rows and not crossing:
        flags.append(f"no tracked bubble crossed the flux reference plane z = {flux_plane_z_m:.3f} m: flux_m3_s is 0")
    if stats["edge_rejected"] and rows and stats["edge_rejected"] > 0.5 * sum(r["n_frames"] for r in rows):
        flags.append(f"{stats['edge_rejected']} detections touch the image border (cut silhouettes, not "
                     "measured): more than half as many as the tracked observations; check the field of view")
    n_det = [sum(stats_per_frame) for stats_per_frame in det_per_frame]
    busy = [k for k, n in enumerate(n_det) if n >= 3]
    if busy:
        holes = [k for k in range(busy[0], busy[-1] + 1) if n_det[k] == 0]
        if holes:
            flags.append(f"{len(holes)} frame(s) inside the stream without any detection (frames "
                         f"{', '.join(str(idx[k]) for k in holes[:10])}{' ...' if len(holes) > 10 else ''}): "
                         "light or camera dropout? tracks were joined across them where consistent")
    n_failed = sum(o.get("shape_failed", False) for _, _, obs in per_frame for o in obs)
    if n_failed and n_failed > 0.1 * max(stats["stereo_pairs"], 1):
        flags.append(f"the cone-intersection ellipsoid fit failed on {n_failed} of {stats['stereo_pairs']} stereo "
                     "pairs (their sizes are not used): tilted or merged bubbles, or a wrong bundle")
    if not rows:
        flags.append("empty: no bubble was tracked")
    summary = {
        "count": len(rows), "count_stereo": int(len(rows) - n_mono), "count_monocular": int(n_mono),
        "cameras": list(cams), "mode": "mono" if mono_mode else "stereo",
        "total_volume_m3": float(vols.sum()) if len(rows) else 0.0,
        "mean_volume_m3": float(vols.mean()) if len(rows) else None,
        "total_volume_noprior_m3": float(vols_np.sum()) if len(rows) else 0.0,
        "mean_volume_noprior_m3": float(vols_np.mean()) if len(rows) else None,
        "mean_rise_speed_m_s": float(np.nanmean(speeds)) if np.isfinite(speeds).any() else None,
        "flux_m3_s": flux, "flux_ml_s": flux * 1e6, "flux_ml_min": flux * 6e7,
        "flux_reference_plane_z_m": flux_plane_z_m, "flux_crossing_count": len(crossing),
        "flux_definition": "volume of the tracked bubbles crossing the horizontal plane z = "
                           "flux_reference_plane_z_m (rig frame) upwards, per second of sequence",
        "flux_tracked_m3_s": float(vols.sum() / duration) if len(rows) and duration > 0 else 0.0,
        "flux_tracked_definition": "total volume of the distinct bubbles tracked / sequence duration",
        "duration_s": duration, "frames": len(idx), "detections": stats["detections"],
        "edge_rejected_detections": stats["edge_rejected"],
        "overlap_observations": stats["overlap"],
        "single_view_observations_absorbed": n_absorbed,
        "merged_single_view_silhouettes": n_merged_single,
        "track_fragments_joined": n_joined, "merged_tracks_dropped": len(merged),
        "track_end_observations_trimmed": n_trimmed, "rise_speed_prior_m_s": prior, "rise_speed_spread_m_s": spread,
        "stereo_match_rate": match_rate,
        "flags": flags, "notes": notes, "shape_method": shape_method,
        "shape_fits_failed": int(sum(o.get("shape_failed", False) for _, _, obs in per_frame for o in obs)),
        "preprocessing": pre.to_json() if pre is not None else None,
        "prior": ("rotationally symmetric about the vertical, fixed pixel-to-mm ratio" if mono_mode else
                  "ellipsoid with a vertical axis and horizontal axes across the two viewing directions"),
    }
    return {"tracks": tracks, "rows": rows, "summary": summary, "preprocessor": pre}


CSV_FIELDS = ("id", "n_frames", "first_frame", "last_frame", "volume_m3", "equivalent_diameter_m",
              "rise_speed_m_s", "monocular", "volume_noprior_m3", "sized_frames", "overlap_frames",
              "crossing_time_s")


def write_outputs(result: dict, out) -> None:
    """out/bubbles.csv, out/bubbles.json (with 3D paths), out/summary.json; atomic writes."""
    from bubblebox_core.atomic import atomic_write_json, atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in result["rows"]:
        w.writerow({k: (str(r[k]).lower() if isinstance(r[k], bool) else "" if r[k] is None else r[k])
                    for k in CSV_FIELDS})
    atomic_write_text(out / "bubbles.csv", buf.getvalue())
    atomic_write_json(out / "bubbles.json", {"bubbles": json.loads(json.dumps(result["rows"], default=float))})
    atomic_write_json(out / "summary.json", result["summary"])
