"""Flash-sync of two unsynchronized videos (GoPro variant): find the trigger box's coded sync flash in both.

The firmware's sync flash is an on/off pattern over whole frames. GoPros have rolling shutters, so at an edge
of the pattern a frame is lit only in its lower (flash turned on) or upper (turned off) rows. Each frame is
reduced to the mean brightness of `bands` horizontal bands; band b of frame i is a sample at time

    t = i + readout * (b + 0.5) / bands          (frames; readout = sensor readout time / frame period)

so the bands of all frames form one brightness signal sampled `bands` times per frame. Every on/off edge of
the pattern is located where the normalized signal crosses 1/2 (linear interpolation): a sub-frame time.
The offset is the mean of the edge-time differences RIGHT - LEFT; their spread and the flash contrast give the
confidence. `frame_offset` = floor(first edge in RIGHT) - floor(first edge in LEFT): the index of the frame
during whose readout the flash came on, RIGHT minus LEFT. Synchronized pairs are LEFT frame i with RIGHT frame
i + round(subframe_offset).

Times are in frames of the (common) frame rate; `offset_s` gives the same in seconds.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from bubblebox_core.errors import CheckFailed, InputError
from bubblebox_core.session import CameraInfo, SessionWriter


class VideoSyncError(CheckFailed):
    """The flash could not be found, or was ambiguous; the message says which video and why (exit 1)."""


class VideoInputError(InputError):
    """A video is unreadable or the two cannot be compared (exit 2)."""


@dataclasses.dataclass
class Brightness:
    """Per-frame band brightness of one video: `bands[i, b]` mean gray level of band b (top to bottom)."""
    path: str
    fps: float
    width: int
    height: int
    bands: np.ndarray  # (n_frames, n_bands) float64

    @property
    def frame_mean(self) -> np.ndarray:
        return self.bands.mean(axis=1)


@dataclasses.dataclass
class Flash:
    """The flash found in one video: frames it spans, edge times (frames), contrast in sigmas."""
    first_frame: int
    last_frame: int
    rising: np.ndarray
    falling: np.ndarray
    contrast_sigma: float
    amplitude: float

    @property
    def edges(self) -> np.ndarray:
        return np.sort(np.concatenate([self.rising, self.falling]))

    @property
    def onset(self) -> float:
        return float(self.rising[0])


def read_brightness(path: str | Path, *, bands: int = 64, max_frames: int | None = None,
                    progress=None) -> Brightness:
    """Decode `path` and reduce every frame to `bands` row-band means (gray levels).

    progress(total_frames_or_None) is called once and returns a callable invoked once per decoded frame.
    """
    import cv2

    p = Path(path)
    if not p.is_file():
        raise VideoInputError(f"{p}: no such video file")
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        raise VideoInputError(f"{p}: OpenCV/FFmpeg cannot open this video (codec or container unsupported)")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    tick = progress(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None) if progress else None
    rows = []
    w = h = 0
    try:
        while max_frames is None or len(rows) < max_frames:
            ok, frame = cap.read()
            if not ok:
                break
            h, w = frame.shape[:2]
            gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
            rows.append(cv2.resize(gray, (1, bands), interpolation=cv2.INTER_AREA).reshape(-1)
                        if h >= bands else _band_means(gray, bands))
            if tick:
                tick()
    finally:
        cap.release()
    if len(rows) < 3:
        raise VideoInputError(f"{p}: only {len(rows)} frames could be decoded")
    if not (fps > 0 and math.isfinite(fps)):
        raise VideoInputError(f"{p}: the container reports no frame rate")
    return Brightness(str(p), fps, w, h, np.asarray(rows, dtype=np.float64))


def _band_means(gray, bands):
    idx = np.linspace(0, gray.shape[0], bands + 1).astype(int)
    m = gray.mean(axis=1)
    return np.array([m[a:max(b, a + 1)].mean() for a, b in zip(idx[:-1], idx[1:])])


def restrict(b: Brightness, first: int | None, last: int | None) -> Brightness:
    """A copy of `b` where frames outside [first, last] are replaced by the median (frame indices kept)."""
    if first is None and last is None:
        return b
    bands = b.bands.copy()
    keep = np.zeros(len(bands), bool)
    keep[(first or 0):(None if last is None else last + 1)] = True
    if keep.sum() < 3:
        raise VideoInputError(f"{b.path}: the search range {first}..{last} holds fewer than 3 frames")
    bands[~keep] = np.median(bands[keep], axis=0)
    return dataclasses.replace(b, bands=bands)


def find_flash(b: Brightness, *, readout: float = 1.0, max_gap_frames: int = 12, max_flash_frames: int = 60,
               min_contrast: float = 8.0, min_amplitude: float = 4.0, ambiguity_ratio: float = 0.5) -> Flash:
    """Locate the one flash in `b`; raise VideoSyncError if there is none or more than one of similar strength.

    The baseline is a grey opening of each band's brightness over `2 * max_flash_frames + 1` frames, so scene
    changes (a board moved in, lights switched: steps) stay in the baseline and only short positive bursts
    remain (top-hat). A flash is a cluster of frames at least `min_contrast` robust sigmas and `min_amplitude`
    gray levels above it; frames less than `max_gap_frames` apart belong to the same coded pattern.
    """
    from scipy.ndimage import grey_opening

    m = b.frame_mean
    sigma = 1.4826 * float(np.median(np.abs(np.diff(m)))) / math.sqrt(2) + 1e-6  # frame-to-frame noise
    base = grey_opening(b.bands, size=(2 * max_flash_frames + 1, 1), mode="nearest")
    hat = b.bands - base                                   # >= 0: light above the local baseline, per band
    mean_hat = hat.mean(axis=1)
    amp = float(mean_hat.max())
    noise = max(sigma, 1.4826 * float(np.median(np.abs(mean_hat - np.median(mean_hat)))))
    if amp < min_amplitude or float(mean_hat.max()) < min_contrast * noise:
        raise VideoSyncError(f"{b.path}: no sync flash found (brightest burst only {amp:.1f} gray levels, "
                             f"{mean_hat.max() / noise:.1f} sigma above the local baseline); was the flash in "
                             "view?")
    # clusters from the whole-frame mean (scene content in single bands averages out); partially lit
    # rolling-shutter frames next to a cluster are picked up by the edge search window below
    lit = np.flatnonzero(mean_hat > 0.25 * float(mean_hat.max()))
    clusters = np.split(lit, np.flatnonzero(np.diff(lit) > max_gap_frames) + 1)
    strengths = [float(mean_hat[c].max()) for c in clusters]
    order = np.argsort(strengths)[::-1]
    if len(clusters) > 1 and strengths[order[1]] >= ambiguity_ratio * strengths[order[0]]:
        at = ", ".join(f"frames {clusters[k][0]}-{clusters[k][-1]}" for k in sorted(order[:2]))
        raise VideoSyncError(f"{b.path}: two flashes of similar strength ({at}); cut the video to the one "
                             "sync flash, or pass --search-from/--search-to to select it")
    c = clusters[order[0]]
    lo, hi = int(c[0]), int(c[-1])
    i0, i1 = max(0, lo - 2), min(len(m), hi + 3)
    top = np.percentile(hat[lo:hi + 1], 95, axis=0)
    span = np.where(top > 0.25 * amp, top, np.nan)
    v = hat[i0:i1] / span                                  # 0 dark .. 1 lit, per band
    nb = b.bands.shape[1]
    t = (np.arange(i0, i1)[:, None] + readout * (np.arange(nb)[None, :] + 0.5) / nb)
    ok = np.isfinite(v)
    tt, vv = t[ok], v[ok]
    order_t = np.argsort(tt, kind="stable")
    tt, vv = tt[order_t], vv[order_t]
    rising, falling = _crossings(tt, vv, 0.5)
    if len(rising) == 0 or len(falling) == 0:
        raise VideoSyncError(f"{b.path}: flash at frames {lo}-{hi} has no clean on/off edge")
    return Flash(lo, hi, rising, falling, contrast_sigma=float(mean_hat.max()) / noise, amplitude=amp)


def _crossings(t, v, level):
    """Times where v crosses `level` upwards / downwards, with hysteresis (0.3/0.7) against noise."""
    state = v[0] > level
    rising, falling = [], []
    for k in range(1, len(v)):
        if state and v[k] < 0.3:
            j = k
            while j > 0 and v[j - 1] < level:
                j -= 1
            falling.append(_interp(t, v, j, level))
            state = False
        elif not state and v[k] > 0.7:
            j = k
            while j > 0 and v[j - 1] > level:
                j -= 1
            rising.append(_interp(t, v, j, level))
            state = True
    return np.array(rising), np.array(falling)


def _interp(t, v, j, level):
    """Time between samples j-1 and j where v crosses level (j is the first sample past the level)."""
    if j <= 0:
        return float(t[0])
    a, bv = v[j - 1], v[j]
    f = 0.5 if bv == a else (level - a) / (bv - a)
    return float(t[j - 1] + np.clip(f, 0, 1) * (t[j] - t[j - 1]))


@dataclasses.dataclass
class SyncResult:
    frame_offset: int
    subframe_offset: float
    confidence: float
    offset_s: float
    fps: float
    left_flash_frame: int
    right_flash_frame: int
    left_flash_last_frame: int
    left_onset: float
    right_onset: float
    edges_matched: int
    edge_spread_frames: float
    contrast_sigma: tuple[float, float]

    @property
    def pair_offset(self) -> int:
        """RIGHT frame = LEFT frame + pair_offset for the pairs closest in time."""
        return int(round(self.subframe_offset))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["pair_offset"] = self.pair_offset
        d["contrast_sigma"] = list(self.contrast_sigma)
        return d


def pattern_edges(code: str) -> np.ndarray:
    """Edge positions of an on/off code in bit units ('1101' -> rising 0, falling 2, rising 3, falling 4)."""
    if not code or set(code) - {"0", "1"} or "1" not in code:
        raise VideoInputError(f"--pattern {code!r}: give the sync code as a string of 0 and 1 with at least one 1")
    bits = np.array([0] + [int(c) for c in code] + [0])
    return np.flatnonzero(np.diff(bits) != 0).astype(np.float64)


def check_pattern(f: Flash, code: str, path: str) -> tuple[float, float]:
    """Fit edge times = onset + bit_period * code edges; returns (bit_period in frames, rms residual in frames)."""
    want = pattern_edges(code)
    got = f.edges
    if len(got) != len(want):
        raise VideoSyncError(f"{path}: the flash at frames {f.first_frame}-{f.last_frame} has {len(got)} on/off "
                             f"edges, the pattern {code} has {len(want)}; wrong --pattern, or the flash is "
                             "clipped or out of view")
    A = np.stack([np.ones_like(want), want], axis=1)
    (t0, period), *_ = np.linalg.lstsq(A, got, rcond=None)
    resid = float(np.sqrt(np.mean((A @ [t0, period] - got) ** 2)))
    if period <= 0 or resid > 0.25 * period:
        raise VideoSyncError(f"{path}: the flash at frames {f.first_frame}-{f.last_frame} does not follow the "
                             f"pattern {code} (edge residual {resid:.2f} frames for a bit of {period:.2f} frames)")
    return float(period), resid


def synchronize(left: Brightness, right: Brightness, *, readout: float = 1.0, pattern: str | None = None,
                **kw) -> SyncResult:
    """Offset of RIGHT relative to LEFT from their sync flashes (frames; positive: the flash is later in RIGHT).

    `pattern` (e.g. the firmware's SYNC:PATTern "1111100110101"): when given, each flash must show exactly
    that code's edges, evenly spaced by one bit period; this rejects stray light and checks the sub-frame fit.
    """
    if abs(left.fps - right.fps) > 1e-3 * max(left.fps, right.fps):
        raise VideoInputError(f"{left.path} runs at {left.fps:g} fps and {right.path} at {right.fps:g} fps; "
                              "record both at the same frame rate (or resample one) before syncing")
    fl = find_flash(left, readout=readout, **kw)
    fr = find_flash(right, readout=readout, **kw)
    c_pattern = 1.0
    if pattern:
        (_, rl), (_, rr) = check_pattern(fl, pattern, left.path), check_pattern(fr, pattern, right.path)
        c_pattern = math.exp(-((max(rl, rr) / 0.15) ** 2))
    el, er = fl.edges, fr.edges
    if len(el) == len(er) and len(fl.rising) == len(fr.rising):
        d = er - el
        matched = len(d)
        c_match = 1.0
    else:  # different edge counts (a clipped or merged pulse): fall back to the first rising edge only
        d = np.array([fr.onset - fl.onset])
        matched = 1
        c_match = 0.5
    offset = float(np.mean(d))
    spread = float(np.std(d)) if len(d) > 1 else 0.25
    c_spread = math.exp(-((spread / 0.15) ** 2))
    c_contrast = 1.0 - math.exp(-((min(fl.contrast_sigma, fr.contrast_sigma) / 6.0) ** 2))
    confidence = round(c_match * c_spread * c_contrast * c_pattern, 4)
    return SyncResult(
        frame_offset=int(math.floor(fr.onset) - math.floor(fl.onset)), subframe_offset=round(offset, 4),
        confidence=confidence, offset_s=round(offset / left.fps, 6), fps=left.fps,
        left_flash_frame=int(math.floor(fl.onset)), right_flash_frame=int(math.floor(fr.onset)),
        left_flash_last_frame=fl.last_frame,
        left_onset=round(fl.onset, 4), right_onset=round(fr.onset, 4), edges_matched=matched,
        edge_spread_frames=round(spread, 4), contrast_sigma=(round(fl.contrast_sigma, 1),
                                                             round(fr.contrast_sigma, 1)))


def extract_pairs(left_path, right_path, sync: SyncResult, out, *, every: int = 1, start: int = 0,
                  max_pairs: int | None = None, skip_flash: bool = True, progress=None) -> dict:
    """Write synchronized pairs (LEFT i, RIGHT i + pair_offset) into a session at `out` (cam0 = LEFT).

    Session frame index = LEFT frame index. Frames of the flash itself are skipped unless skip_flash=False.
    """
    import cv2

    k = sync.pair_offset
    caps = [cv2.VideoCapture(str(left_path)), cv2.VideoCapture(str(right_path))]
    sizes = [(int(c.get(cv2.CAP_PROP_FRAME_WIDTH)), int(c.get(cv2.CAP_PROP_FRAME_HEIGHT))) for c in caps]
    cams = [CameraInfo("cam0", *sizes[0], pixel_format="BGR8"), CameraInfo("cam1", *sizes[1], pixel_format="BGR8")]
    meta = {"videos": {"cam0": str(left_path), "cam1": str(right_path)}, "sync": sync.to_dict(), "every": every}
    written = 0
    batch = {"cam0": [], "cam1": []}
    with SessionWriter(out, cams, source="video-sync", meta=meta) as w:
        i = max(start, -k, 0)  # first LEFT index whose partner exists
        pos = [0, 0]  # frames consumed so far, per video (decoded sequentially: seeking is unreliable)
        while max_pairs is None or written < max_pairs:
            imgs = []
            for n, (c, tgt) in enumerate(zip(caps, (i, i + k))):
                while pos[n] < tgt:
                    if not c.grab():
                        imgs = None
                        break
                    pos[n] += 1
                if imgs is None:
                    break
                ok, img = c.read()
                if not ok:
                    imgs = None
                    break
                pos[n] += 1
                imgs.append(img)
            if imgs is None:
                break
            if not (skip_flash and _in_flash(i, sync)):
                t = i / sync.fps
                batch["cam0"].append((i, imgs[0], {"video_frame": i, "time_s": t}))
                batch["cam1"].append((i, imgs[1], {"video_frame": i + k, "time_s": (i + k) / sync.fps,
                                                    "subframe_residual": round(sync.subframe_offset - k, 4)}))
                written += 1
                if progress:
                    progress(written)
                if len(batch["cam0"]) >= 16:
                    _flush(w, batch)
            i += every
        _flush(w, batch)
        w.set_meta(pairs_written=written)
    for c in caps:
        c.release()
    return {"pairs_written": written, "session": str(out)}


def _in_flash(i, sync, margin=2):
    return sync.left_flash_frame - margin <= i <= sync.left_flash_last_frame + margin


def _flush(w, batch):
    for cam, items in batch.items():
        if items:
            w.write_frames(cam, items)
            items.clear()
