"""From per-frame observations to bubbles: tracking the 3D observations, joining fragments, trimming track ends,
dropping tracks of two merged bubbles, single-view tracks, and one row per bubble.

Heights are world z (+z up), metres; times in seconds.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from bubblebox_cal.reconstruction import shape, tracking


@dataclasses.dataclass
class Linked:
    """The tracks of a sequence and what linking them did (counts for the summary)."""
    tracks: list
    rise_speed_prior_m_s: float
    rise_speed_spread_m_s: float
    fragments_joined: int = 0
    ends_trimmed: int = 0
    merged_tracks_dropped: int = 0
    single_view_absorbed: int = 0
    merged_single_view: int = 0
    ghost_tracks_dropped: int = 0
    single_view_specks: int = 0
    duplicate_tracks_dropped: int = 0


def link(per_frame, options) -> Linked:
    """per_frame: [(frame, time s, [Observation])] in time order -> the bubbles' tracks.

    3D observations (stereo pairs and one-to-many overlaps) are tracked together; single-view ones join a
    stereo track they shadow or are tracked per camera (their depth is a guess)."""
    mono_mode = options.mono
    groups = [(f, t, [o for o in obs if not o.monocular or mono_mode]) for f, t, obs in per_frame]
    sized_groups = [(f, t, [o for o in g if o.sized]) for f, t, g in groups]
    prior = tracking.estimate_rise_speed(sized_groups)
    spread = tracking.rise_speed_spread(sized_groups, prior)
    tracks = tracking.track(groups, prior_rise_m_s=prior, rise_spread_m_s=spread, max_gap=options.max_gap)
    n_fragments = len(tracks)
    tracks = tracking.merge_fragments(tracks, prior_rise_m_s=prior)
    tracks = tracking.merge_interleaved(tracks)
    out = Linked(tracks, prior, spread, fragments_joined=n_fragments - len(tracks))
    out.ends_trimmed = sum(_trim_ends(tr) for tr in tracks) if not mono_mode else 0
    ghosts = _ghost_tracks(tracks) if not mono_mode else set()
    out.ghost_tracks_dropped = len(ghosts)
    tracks = [tr for k, tr in enumerate(tracks) if k not in ghosts]
    dups = _duplicate_tracks(tracks) if not mono_mode else set()
    out.duplicate_tracks_dropped = len(dups)
    tracks = [tr for k, tr in enumerate(tracks) if k not in dups]
    merged = _merged_tracks(tracks) if not mono_mode else set()
    out.merged_tracks_dropped = len(merged)
    tracks = [tr for k, tr in enumerate(tracks) if k not in merged]
    if not mono_mode:
        stereo_tracks = [tr for tr in tracks if len(tr.obs) >= min_frames(per_frame, options)[0]]
        for c in options.cams:
            mono = []
            for f, t, obs in per_frame:
                keep = []
                for o in obs:
                    if o.monocular and o.camera == c:
                        if o.merged:
                            out.merged_single_view += 1   # two bubbles in one silhouette, unresolved: not a bubble
                        elif _near_stereo_track(f, o, stereo_tracks, t):
                            out.single_view_absorbed += 1    # an overlapping view of a tracked 3D bubble
                        else:
                            keep.append(o)
                mono.append((f, t, keep))
            mtr = tracking.track(mono, prior_rise_m_s=prior, rise_spread_m_s=spread, max_gap=options.max_gap)
            keep_m = [tr for tr in mtr if len(tr.obs) >= min_frames(per_frame, options)[1]
                      and not _shadows_stereo(tr, stereo_tracks)]
            # a silhouette no camera pairs that stays under MIN_SINGLE_VIEW_DIAMETER_M is a speck (particles,
            # debris), not a bubble the other camera missed
            specks = [tr for tr in keep_m if shape.equivalent_diameter(tracking._track_volume(tr))
                      < MIN_SINGLE_VIEW_DIAMETER_M]
            out.single_view_specks += len(specks)
            tracks += [tr for tr in keep_m if tr not in specks]
    n_stereo, n_mono = min_frames(per_frame, options)
    out.tracks = [tr for tr in tracks if len(tr.obs) >= (n_mono if tr.obs[0].monocular else n_stereo)]
    return out


def min_frames(per_frame, options) -> tuple[int, int]:
    """Observations a 3D / single-view track needs: `min_track_frames` / `min_monocular_frames`, and at high
    frame rates at least `min_track_s` seconds of them (3 frames at 20 Hz are 0.15 s; 3 frames at 120 Hz
    are 25 ms, as long as two bubbles of a plume stay at one height and pair up as a ghost)."""
    t = np.array([p[1] for p in per_frame], float)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    k = int(np.ceil(getattr(options, "min_track_s", 0.0) / dt - 1e-9)) if dt > 0 else 0
    return max(options.min_track_frames, k), max(options.min_monocular_frames, k)


def bubble_rows(tracks, options) -> list[dict]:
    """One row per bubble (ordered by first frame): volume = median over its clean stereo observations, rise
    speed = slope of z(t), the upward crossing time of the flux plane, its path (world frame, m)."""
    mono_mode, cams = options.mono, options.cams
    rows = []
    for k, tr in enumerate(sorted(tracks, key=lambda tr: (tr.frames[0], tr.id))):
        sized = [o for o in tr.obs if o.sized and (mono_mode or not o.monocular)]
        use = sized or [o for o in tr.obs if not o.monocular] or tr.obs
        vol = float(np.median([o.volume_m3 for o in use]))
        vol_np = float(np.median([o.volume_noprior_m3 for o in use]))
        monocular = mono_mode or all(o.monocular for o in tr.obs)
        path = np.array([o.centre_m for o in tr.obs])
        tc = crossing_time(tr, options.flux_plane_z_m)
        cam_of = {cams[0]} if mono_mode else {o.camera for o in tr.obs} if monocular else {None}
        rows.append({"id": k, "camera": cam_of.pop() if len(cam_of) == 1 else None, "n_frames": len(tr.obs),
                     "first_frame": tr.frames[0], "last_frame": tr.frames[-1],
                     "volume_m3": vol, "volume_noprior_m3": vol_np,
                     "equivalent_diameter_m": shape.equivalent_diameter(vol),
                     "rise_speed_m_s": tracking.rise_speed(tr), "monocular": bool(monocular),
                     "sized_frames": len(sized), "overlap_frames": int(sum(o.overlap for o in tr.obs)),
                     "crossing_time_s": tc,
                     "mean_centre_m": path.mean(0).tolist(), "frames": list(tr.frames), "path_m": path.tolist(),
                     "semi_axes_m": np.median([o.semi_axes_m for o in use], axis=0).tolist()})
    return rows


def _shadows_stereo(mono, stereo_tracks) -> bool:
    """True when most rays of a single-view track pass through a stereo track at the same frames: the
    silhouette is a stereo bubble overlapping another in that view, not a separate bubble."""
    hits = 0
    for f, t, o in zip(mono.frames, mono.times, mono.obs):
        if _near_stereo_track(f, o, stereo_tracks, t):
            hits += 1
    return hits > 0.5 * len(mono.obs)


# single-view tracks (stereo mode) smaller than this equivalent diameter (m) are not counted as bubbles
MIN_SINGLE_VIEW_DIAMETER_M = 0.001
# how far (s) a stereo track's path is extrapolated to claim a single-view silhouette: a bubble is often seen
# whole by one camera some frames before (or after) the other; at 120 Hz that is tens of frames
SHADOW_EXTRAPOLATE_S = 0.3


def _track_position(st, f, max_extrapolate: int = 2, *, t=None, max_extrapolate_s=None):
    """A stereo track's centre at frame f (linear inter-/extrapolation of its positioned observations), or
    None when f is more than `max_extrapolate` frames outside it (or, with the time `t` (s), when t is more than
    max(`max_extrapolate` frame intervals at 20 Hz, `max_extrapolate_s`) outside it)."""
    if t is not None:
        lim = max(max_extrapolate * tracking.REF_INTERVAL_S, max_extrapolate_s or 0.0)
        if t < st.times[0] - lim or t > st.times[-1] + lim:
            return None
        tt = np.array([g for g, o in zip(st.times, st.obs) if o.positioned], float)
        X = np.array([o.centre_m for o in st.obs if o.positioned])
        if len(tt) == 0:
            return None
        if len(tt) == 1:
            return X[0]
        if t < tt[0] or t > tt[-1]:
            k = slice(0, 8) if t < tt[0] else slice(-8, None)
            v = np.polyfit(tt[k] - tt[k][0], X[k], 1)[0]
            ref = 0 if t < tt[0] else -1
            return X[ref] + v * (t - tt[ref])
        return np.array([np.interp(t, tt, X[:, k]) for k in range(3)])
    X = _Positions([st]).many(0, np.array([f], float), max_extrapolate)[0]
    return None if np.isnan(X[0]) else X


def _trim_ends(tr, *, max_dz_m: float = 0.002, max_trim: int = 3) -> int:
    """Drop up to `max_trim` observations at either end of a track (>= 5 observations) whose height is off the
    straight z(t) line of the rest by more than `max_dz_m` (a bubble rises steadily: such an end is a merged
    silhouette or another bubble picked up while the track was young). Returns the number dropped."""
    n = 0
    for _ in range(2 * max_trim):
        if len(tr.obs) < 5:
            break
        t = np.asarray(tr.times)
        z = np.array([o.centre_m[2] for o in tr.obs])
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


class _Positions:
    """Tracks' centres at given frames (`_track_position`, vectorised over frames), each track's positioned
    observations and end velocities computed once (tracks must not change while it is used)."""

    def __init__(self, tracks):
        self.tracks = tracks
        self._data = {}
        self.first = np.array([tr.frames[0] for tr in tracks], float)
        self.last = np.array([tr.frames[-1] for tr in tracks], float)

    def _of(self, k):
        d = self._data.get(k)
        if d is None:
            st = self.tracks[k]
            fr = np.array([g for g, o in zip(st.frames, st.obs) if o.positioned], float)
            X = np.array([o.centre_m for o in st.obs if o.positioned]).reshape(-1, 3)
            # the mean velocity of the 8 nearest observations at either end (averages the zig-zag)
            v0 = np.polyfit(fr[:8], X[:8], 1)[0] if len(fr) >= 2 else None
            v1 = np.polyfit(fr[-8:], X[-8:], 1)[0] if len(fr) >= 2 else None
            d = self._data[k] = (fr, X, v0, v1)
        return d

    def many(self, k, f, max_extrapolate: int = 2) -> np.ndarray:
        """Centres (n, 3) of track k at frames f (n,); NaN rows where `_track_position` gives None."""
        f = np.asarray(f, float)
        out = np.full((len(f), 3), np.nan)
        near = (f >= self.first[k] - max_extrapolate) & (f <= self.last[k] + max_extrapolate)
        if not near.any():
            return out
        fr, X, v0, v1 = self._of(k)
        if len(fr) == 0:
            return out
        if len(fr) == 1:
            out[near] = X[0]
            return out
        lo, hi = near & (f < fr[0]), near & (f > fr[-1])
        mid = near & ~lo & ~hi
        out[lo] = X[0] + v0 * (f[lo] - fr[0])[:, None]
        out[hi] = X[-1] + v1 * (f[hi] - fr[-1])[:, None]
        if mid.any():
            out[mid] = np.stack([np.interp(f[mid], fr, X[:, c]) for c in range(3)], axis=1)
        return out


def _merged_tracks(tracks) -> set:
    """Indices of 3D tracks that are two bubbles merged in both views: at most of their frames the centre of
    another, at least as long, track (interpolated, or extrapolated up to 3 frames: a blob that splits into two
    tracks) lies inside their (median) ellipsoid's largest semi-axis."""
    out = set()
    pos = _Positions(tracks)
    n_obs = np.array([len(tr.obs) for tr in tracks])
    for i, a in enumerate(tracks):
        r = float(np.max(np.median([o.semi_axes_m for o in a.obs], axis=0)))
        fa = np.asarray(a.frames, float)
        ca = np.array([o.centre_m for o in a.obs]).reshape(-1, 3)
        # only tracks at least as long whose frames (+- 3) overlap a's can be near it
        cand = np.flatnonzero((n_obs >= len(a.obs)) & (pos.first - 3 <= fa[-1]) & (pos.last + 3 >= fa[0]))
        hit = np.zeros(len(fa), bool)
        for j in cand:
            if j == i or j in out:
                continue
            with np.errstate(invalid="ignore"):
                hit |= np.linalg.norm(pos.many(j, fa, 3) - ca, axis=1) < r
        if hit.sum() > 0.5 * len(a.obs):
            out.add(i)
    return out


def _positions_by_frame(tracks, ext_s: float = 0.1) -> dict:
    """{frame: (track indices (n,), centres (n, 3), largest semi-axes (n,))}: every track's centre at each frame
    it spans (linear interpolation of its positioned observations) and up to `ext_s` seconds beyond its ends
    (its end velocity over 8 observations)."""
    by = {}
    for i, tr in enumerate(tracks):
        sel = [k for k, o in enumerate(tr.obs) if o.positioned]
        if len(sel) < 2:
            continue
        fr = np.array([tr.frames[k] for k in sel], float)
        tt = np.array([tr.times[k] for k in sel], float)
        X = np.array([tr.obs[k].centre_m for k in sel])
        dt = float(np.median(np.diff(tt))) / max(float(np.median(np.diff(fr))), 1.0)
        ext = int(round(ext_s / dt)) if dt > 0 else 2
        F = np.arange(int(fr[0]) - ext, int(fr[-1]) + ext + 1)
        P = np.stack([np.interp(F, fr, X[:, c]) for c in range(3)], 1)
        for ends, m in ((slice(0, 8), F < fr[0]), (slice(-8, None), F > fr[-1])):
            if m.any():
                v = np.polyfit(fr[ends] - fr[ends][0], X[ends], 1)[0]
                ref = 0 if ends.start == 0 else -1
                P[m] = X[ref] + (F[m] - fr[ref])[:, None] * v
        r = float(np.max(np.median([o.semi_axes_m for o in tr.obs], axis=0)))
        for f, p in zip(F.tolist(), P):
            by.setdefault(f, []).append((i, p, r))
    return {f: (np.array([a for a, _, _ in v]), np.array([p for _, p, _ in v]), np.array([r for _, _, r in v]))
            for f, v in by.items()}


def _duplicate_tracks(tracks, *, overlap: float = 0.9) -> set:
    """Indices of 3D tracks that are a second track of a bubble another, longer track holds: at half or more of
    their frames their centre lies inside that bubble (closer to a longer track's centre than `overlap` x the
    sum of the two largest semi-axes; two bubbles touch at 1 and cannot interpenetrate). They come from
    silhouettes of bubbles hidden behind each other paired or sized a second time (a dense plume at 20 Hz)."""
    pos = _positions_by_frame(tracks)
    length = np.array([len(tr.obs) for tr in tracks])
    out = set()
    for i, g in enumerate(tracks):
        inside = 0
        for f, o in zip(g.frames, g.obs):
            if f not in pos:
                continue
            idx, X, r = pos[f]
            ok = (idx != i) & (length[idx] > len(g.obs)) & ~np.isin(idx, list(out))
            if ok.any() and np.any(np.linalg.norm(X[ok] - o.centre_m, axis=1)
                                   < overlap * (r[ok] + float(np.max(o.semi_axes_m)))):
                inside += 1
        if inside and 2 * inside >= len(g.obs):
            out.add(i)
    return out


def _ghost_tracks(tracks) -> set:
    """Indices of 3D tracks that are stereo ghosts: at most of their frames, each view's centre ray passes
    through the centre of another, longer track (two different ones), away from the ghost's own centre: two
    bubbles at one height, each seen by one view, paired (at 120 Hz such a coincidence lasts long enough to
    be tracked)."""
    pos = _positions_by_frame(tracks)
    length = np.array([len(tr.obs) for tr in tracks])
    out = set()
    for i, g in enumerate(tracks):
        n = hits = 0
        for f, o in zip(g.frames, g.obs):
            if not o.view_rays or f not in pos:
                continue
            n += 1
            idx, X, r = pos[f]
            ok = (idx != i) & (length[idx] > len(g.obs))
            ok &= np.linalg.norm(X - o.centre_m, axis=1) > r + float(np.max(o.semi_axes_m))
            if not ok.any():
                continue
            claim = []
            for ro, rd in o.view_rays.values():
                w = X[ok] - ro
                dist = np.linalg.norm(w - (w @ rd)[:, None] * rd, axis=1)
                near = np.flatnonzero(dist < r[ok])
                claim.append(set(idx[ok][near].tolist()))
            if len(claim) == 2 and claim[0] and claim[1] and (claim[0] | claim[1]) and \
                    any(a != b for a in claim[0] for b in claim[1]):
                hits += 1
        if n and hits > 0.5 * n:
            out.add(i)
    return out


def _near_stereo_track(f, o, stereo_tracks, t=None) -> bool:
    """True when single-view observation `o` (frame f, time t s) has its ray through a stereo track's centre
    (within 1.5 of its largest semi-axis; extrapolated beyond the track's ends by up to SHADOW_EXTRAPOLATE_S,
    with the zig-zag's reach, one more diameter, added)."""
    a = float(np.max(o.semi_axes_m))
    for st in stereo_tracks:
        X = _track_position(st, f, t=t, max_extrapolate_s=SHADOW_EXTRAPOLATE_S)
        if X is None:
            continue
        outside = t is not None and (t < st.times[0] or t > st.times[-1])
        if _ray_point_distance(*o.ray, X) < (1.5 * a + (2.0 * a if outside else 0.0)):
            return True
    return False


def _ray_point_distance(o, d, X) -> float:
    w = X - o
    return float(np.linalg.norm(w - (w @ d) * d))


def crossing_time(tr, z_ref):
    """Time (s) at which a track's positioned path first crosses z = z_ref upwards (linear interpolation between
    the observations on either side), or None when the path does not span the plane."""
    sel = [(t, o.centre_m[2]) for t, o in zip(tr.times, tr.obs) if o.positioned]
    for (t0, z0), (t1, z1) in zip(sel[:-1], sel[1:]):
        if z0 < z_ref <= z1:
            return t0 + (z_ref - z0) / (z1 - z0) * (t1 - t0)
    return None

