"""Tracking 3D bubble observations over frames: motion-gated minimum-cost assignment per frame (Hungarian),
then a second pass joining track fragments of one bubble (gaps allowed)."""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import linear_sum_assignment

INFEASIBLE = 1e6
REF_INTERVAL_S = 0.05   # the frame interval (20 Hz, the paper's) the per-frame gates are given for
# at shorter intervals the gates shrink with the interval (a bubble moves less between frames), down to these
# fractions (the position noise of one observation does not shrink with the frame rate)
GATE_FLOOR_Z, GATE_FLOOR_H = 0.5, 0.4


def gate_scale(dt: float, floor: float) -> float:
    """Factor on a per-frame gate for a step of `dt` seconds: dt / REF_INTERVAL_S down to `floor`, 1 at and
    above the reference interval (longer steps are handled by each gate's own growth with dt)."""
    return float(min(1.0, max(dt / REF_INTERVAL_S, floor)))


@dataclasses.dataclass
class Track:
    id: int
    frames: list = dataclasses.field(default_factory=list)
    times: list = dataclasses.field(default_factory=list)
    obs: list = dataclasses.field(default_factory=list)   # observation.Observation

    def velocity(self, prior_rise_m_s: float, n: int = 8) -> np.ndarray:
        """Mean velocity (m/s) over the last `n` observations (least squares: averages the zig-zag out); the
        rise prior for a track seen once."""
        if len(self.obs) < 2:
            return np.array([0.0, 0.0, prior_rise_m_s])
        t = np.asarray(self.times[-n:])
        X = np.array([o.centre_m for o in self.obs[-n:]])
        return np.polyfit(t - t[-1], X, 1)[0]

    def predict(self, t: float, prior_rise_m_s: float) -> np.ndarray:
        return self.obs[-1]["centre_m"] + self.velocity(prior_rise_m_s) * (t - self.times[-1])


def _vertical_speeds(frames, max_horizontal_m: float, max_log_volume: float | None, keep) -> np.ndarray:
    """dz/dt (m/s) of the observation pairs in consecutive frames that are within `max_horizontal_m` of each
    other horizontally (and within `max_log_volume` in log volume when given) and pass `keep(dz)`."""
    v = []
    for (f0, t0, a), (f1, t1, b) in zip(frames[:-1], frames[1:]):
        if not a or not b or t1 <= t0:
            continue
        A = np.array([o.centre_m for o in a])
        B = np.array([o.centre_m for o in b])
        dh = np.linalg.norm(B[None, :, :2] - A[:, None, :2], axis=2)
        dz = (B[None, :, 2] - A[:, None, 2]) / (t1 - t0)
        ok = (dh < max_horizontal_m) & keep(dz)
        if max_log_volume is not None:
            va = np.log([o.volume_m3 for o in a])
            vb = np.log([o.volume_m3 for o in b])
            ok &= np.abs(vb[None] - va[:, None]) < max_log_volume
        v.append(dz[ok])
    return np.concatenate(v) if v else np.zeros(0)


def estimate_rise_speed(frames: list[tuple[int, float, list[dict]]], *, max_horizontal_m: float = 0.004,
                        max_log_volume: float = 0.3, default: float = 0.2) -> float:
    """The stream's typical rise speed (m/s) from the observations themselves: the mode of dz/dt over pairs of
    observations in consecutive frames that are nearly above each other and of similar volume. `default` when
    there are too few pairs. Used as the first-step prediction of a new track."""
    v = _vertical_speeds(frames, max_horizontal_m, max_log_volume, lambda dz: (dz > 0.02) & (dz < 2.0))
    if len(v) < 5:
        return default
    h, e = np.histogram(v, bins=np.arange(0.02, 2.0, 0.01))
    m = 0.5 * (e[h.argmax()] + e[h.argmax() + 1])
    near = v[np.abs(v - m) < 0.05]
    return float(np.median(near))


def rise_speed_spread(frames, prior_m_s: float, *, max_horizontal_m: float = 0.004) -> float:
    """Robust spread (m/s, 1.4826 MAD) of the consecutive-frame vertical speeds within 0.05 m/s of the prior."""
    v = _vertical_speeds(frames, max_horizontal_m, None, lambda dz: np.abs(dz - prior_m_s) < 0.05)
    if len(v) < 5:
        return 0.1 * prior_m_s
    return float(max(1.4826 * np.median(np.abs(v - np.median(v))), 0.005))


def track(frames: list[tuple[int, float, list[dict]]], *, gate_z_m: float = 0.0025, gate_h_m: float = 0.012,
          prior_rise_m_s: float = 0.2, rise_spread_m_s: float = 0.05, max_gap: int = 3,
          max_log_volume_step: float = 0.25) -> list[Track]:
    """frames: (frame index, time s, observations) in time order -> tracks. An observation joins the track
    whose predicted centre (mean velocity) is nearest, within `gate_z_m` vertically (plus 3 `rise_spread_m_s`
    x dt for a track seen once, predicted with the rise prior) and `gate_h_m` horizontally (the zig-zag is not
    predicted), its volume within `max_log_volume_step` of the track's median volume, volume similarity
    breaking ties (minimum total cost per frame, Hungarian);
    tracks unseen for more than `max_gap` frames end. The gates are for a 20 Hz frame interval: at shorter
    steps they shrink with the step (`gate_scale`), so that at 120 Hz a track does not reach a neighbour."""
    active: list[Track] = []
    done: list[Track] = []
    next_id = 0
    for f, t, obs in frames:
        alive = [tr for tr in active if f - tr.frames[-1] <= max_gap + 1]
        done += [tr for tr in active if f - tr.frames[-1] > max_gap + 1]
        active = alive
        pairs = []
        if active and obs:
            C = np.full((len(active), len(obs)), INFEASIBLE)
            X = np.array([o.centre_m for o in obs])
            lv = np.log([o.volume_m3 for o in obs])
            for i, tr in enumerate(active):
                pred = tr.predict(t, prior_rise_m_s)
                dt = t - tr.times[-1]
                gz = gate_z_m * gate_scale(dt, GATE_FLOOR_Z) + (3.0 * rise_spread_m_s * dt if len(tr.obs) < 2
                                                                 else 0.0)
                gh = gate_h_m * gate_scale(dt, GATE_FLOOR_H) * max(1.0, dt / REF_INTERVAL_S) ** 0.5
                ez = np.abs(X[:, 2] - pred[2]) / gz
                eh = np.linalg.norm(X[:, :2] - pred[:2], axis=1) / gh
                dv = np.abs(lv - np.log(_track_volume(tr)))
                ok = (ez <= 1) & (eh <= 1) & (dv <= max_log_volume_step)   # a bubble keeps its volume
                C[i, ok] = np.hypot(ez[ok], eh[ok]) + 0.5 * dv[ok]
            r, k = linear_sum_assignment(C)
            pairs = [(i, j) for i, j in zip(r, k) if C[i, j] < INFEASIBLE]
        used = set()
        for i, j in pairs:
            tr = active[i]
            tr.frames.append(f)
            tr.times.append(t)
            tr.obs.append(obs[j])
            used.add(j)
        for j, o in enumerate(obs):
            if j not in used:
                tr = Track(next_id, [f], [t], [o])
                next_id += 1
                active.append(tr)
    return sorted(done + active, key=lambda tr: tr.id)


def _track_volume(tr: Track) -> float:
    v = [o.volume_m3 for o in tr.obs if o.sized]
    return float(np.median(v if v else [o.volume_m3 for o in tr.obs]))


def merge_fragments(tracks: list[Track], *, prior_rise_m_s: float, max_gap_s: float = 0.5,
                    gate_m: float = 0.004, gate_h_m: float = 0.010, gate_per_s_m: float = 0.02,
                    max_log_volume: float = 0.25) -> list[Track]:
    """Join fragments of one bubble: fragment B starts after fragment A ends (within `max_gap_s`), A's path
    extrapolated linearly in time (its fitted velocity, the rise prior for a one-frame fragment) meets B's
    first centre within `gate_m` (vertically; `gate_h_m` horizontally) + `gate_per_s_m` x gap, B's path extrapolated backwards meets A's last centre
    as well, and their volumes agree within `max_log_volume`; B may begin at A's last frame or two where one of
    each shared pair of observations is weak (`_weak`: a merged silhouette paired twice). Minimum-cost one-to-one joins, repeated until
    none is left. Returns the merged tracks (the earlier fragment's id)."""
    tracks = sorted(tracks, key=lambda tr: tr.times[0])
    while True:
        n = len(tracks)
        if n < 2:
            return tracks
        C = np.full((n, n), INFEASIBLE)
        vol = [np.log(_track_volume(tr)) for tr in tracks]
        for i, a in enumerate(tracks):
            va = a.velocity(prior_rise_m_s, n=8)
            for j, b in enumerate(tracks):
                if i == j:
                    continue
                # b may start at a's last frame(s) where one of the two observations is weak (a merged
                # silhouette paired twice: one pairing ends a, the other starts b); the path is then taken
                # from their observations outside the shared frames
                ia, jb = _boundary(a, b)
                if ia is None:
                    continue
                gap = b.times[jb] - a.times[ia]
                if gap <= 0 or gap > max_gap_s or abs(vol[i] - vol[j]) > max_log_volume:
                    continue
                if len(a.obs) < 2 and len(b.obs) < 2:
                    continue    # two single observations are too weak a path to join
                vb = b.velocity(prior_rise_m_s, n=8) if len(b.obs) >= 2 else va
                gz = gate_m + gate_per_s_m * gap
                # the zig-zag makes a short fragment's horizontal velocity unreliable: its horizontal
                # extrapolation may be off by up to that velocity x gap; the rise is steady (tight in z)
                gh = gate_h_m + gate_per_s_m * gap + np.linalg.norm(va[:2]) * gap
                pa = a.obs[ia]["centre_m"] + va * gap - b.obs[jb]["centre_m"]
                pb = b.obs[jb]["centre_m"] - vb * gap - a.obs[ia]["centre_m"]
                ea = np.hypot(pa[2] / gz, np.linalg.norm(pa[:2]) / gh)
                eb = np.hypot(pb[2] / gz, np.linalg.norm(pb[:2]) / gh)
                if ea <= 1 and eb <= 2:
                    C[i, j] = ea + 0.5 * eb + abs(vol[i] - vol[j])
        if not (C < INFEASIBLE).any():
            return tracks
        r, k = linear_sum_assignment(C)
        joins = {int(i): int(j) for i, j in zip(r, k) if C[i, j] < INFEASIBLE}
        # apply chains: i -> j, j -> l ... become one track
        heads = [i for i in joins if i not in joins.values()]
        merged, gone = [], set()
        for h in heads:
            tr = tracks[h]
            cur = h
            while cur in joins:
                nxt = tracks[joins[cur]]
                tr = _joined(tr, nxt)
                gone.add(cur)
                cur = joins[cur]
                gone.add(cur)
            merged.append(tr)
        tracks = sorted([t for i, t in enumerate(tracks) if i not in gone] + merged, key=lambda tr: tr.times[0])
        if len(tracks) == n:
            return tracks


def _boundary(a: Track, b: Track):
    """(index of a's last, index of b's first observation) outside the frames they share, when b starts after
    a ends or at a's last frames (at most 2) where one of each shared pair is weak (`_weak`); else (None, None)."""
    if b.frames[0] > a.frames[-1]:
        return len(a.obs) - 1, 0
    shared = [f for f in b.frames if f <= a.frames[-1]]
    if len(shared) > 2 or b.frames[0] < a.frames[0] or not set(shared) <= set(a.frames):
        return None, None
    if not all(_weak(a.obs[a.frames.index(f)]) or _weak(b.obs[b.frames.index(f)]) for f in shared):
        return None, None
    ia = a.frames.index(shared[0]) - 1
    jb = len(shared)
    if ia < 0 or jb >= len(b.obs):
        return None, None
    return ia, jb


def _joined(a: Track, b: Track) -> Track:
    """a followed by b; at a frame both hold, the strong observation (a's when both are weak or strong)."""
    rec = {f: (f, t, o) for f, t, o in zip(a.frames, a.times, a.obs)}
    for f, t, o in zip(b.frames, b.times, b.obs):
        if f not in rec or (_weak(rec[f][2]) and not _weak(o)):
            rec[f] = (f, t, o)
    r = sorted(rec.values(), key=lambda x: x[0])
    return Track(a.id, [x[0] for x in r], [x[1] for x in r], [x[2] for x in r])


def rise_speed(tr: Track) -> float:
    """Vertical speed (m/s): least-squares slope of z(t) over the observations that carry a 3D position
    (`positioned`, default True); NaN with fewer than two."""
    sel = [(t, o.centre_m[2]) for t, o in zip(tr.times, tr.obs) if o.positioned]
    if len(sel) < 2:
        return float("nan")
    t, z = np.array(sel).T
    return float(np.polyfit(t, z, 1)[0])


def _weak(o) -> bool:
    """An observation that may be a duplicate of a bubble's: a pairing with a merged silhouette (`overlap`) or a
    part of a split one, neither sized (one silhouette of one view pairs with two of the other)."""
    return bool(getattr(o, "overlap", False) or getattr(o, "split", False) or not getattr(o, "sized", True))


def merge_interleaved(tracks: list[Track], *, gate_z_m: float = 0.003, gate_h_m: float = 0.008,
                      max_log_volume: float = 0.25) -> list[Track]:
    """Join tracks of one bubble that alternate frames (the tracker lost it for a frame, started a second
    track, and the observations then went to either): two tracks overlapping in time, never observed at the
    same frame (or only where one of the two observations is weak, `_weak`: a merged silhouette paired twice;
    the joined track keeps the other), of one volume (within `max_log_volume`), and the shorter one's centres on the longer one's
    path (linear interpolation between its observations: within `gate_z_m` vertically, and horizontally within
    `gate_h_m` or twice the bubble's diameter, the reach of its zig-zag, which a straight line between frames
    does not follow) at >= 80 % of its observations inside the longer one's span. Returns the tracks."""
    while True:
        order = sorted(range(len(tracks)), key=lambda k: -len(tracks[k].obs))
        vol = {k: np.log(_track_volume(tracks[k])) for k in order}
        join = None
        for ia, a in enumerate(order):
            A = tracks[a]
            ta = np.asarray(A.times)
            XA = np.array([o.centre_m for o in A.obs])
            fa = set(A.frames)
            gh = max(gate_h_m, 4.0 * float(np.max(np.median([o.semi_axes_m for o in A.obs], axis=0))))
            for b in order[ia + 1:]:
                B = tracks[b]
                if B.times[-1] < ta[0] or B.times[0] > ta[-1]:
                    continue
                shared = fa.intersection(B.frames)
                # shared frames: at most half of B's (two bubbles side by side are both tracked at every
                # frame), each with a weak observation (a merged silhouette paired twice)
                if shared and (2 * len(shared) > len(B.frames) or not all(
                        _weak(A.obs[A.frames.index(f)]) or _weak(B.obs[B.frames.index(f)]) for f in shared)):
                    continue
                if abs(vol[a] - vol[b]) > max_log_volume:
                    continue
                tb = np.asarray(B.times)
                inside = (tb > ta[0]) & (tb < ta[-1])
                if inside.sum() < 2:
                    continue
                XB = np.array([o.centre_m for o in B.obs])[inside]
                P = np.stack([np.interp(tb[inside], ta, XA[:, c]) for c in range(3)], 1)
                ok = (np.abs(XB[:, 2] - P[:, 2]) < gate_z_m) & (np.linalg.norm(XB[:, :2] - P[:, :2], axis=1) < gh)
                if ok.mean() >= 0.8:
                    join = (a, b)
                    break
            if join:
                break
        if join is None:
            return tracks
        a, b = join
        A, B = tracks[a], tracks[b]
        recs = {}
        for r in zip(A.frames + B.frames, A.times + B.times, A.obs + B.obs):   # a shared frame: the strong one
            if r[0] not in recs or (_weak(recs[r[0]][2]) and not _weak(r[2])):
                recs[r[0]] = r
        rec = sorted(recs.values(), key=lambda r: r[0])
        tracks = [t for k, t in enumerate(tracks) if k not in (a, b)] + [
            Track(min(A.id, B.id), [r[0] for r in rec], [r[1] for r in rec], [r[2] for r in rec])]
        tracks.sort(key=lambda tr: tr.times[0])
