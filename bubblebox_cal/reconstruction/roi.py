"""Region of interest from motion (paper §3.1, Fig. 7): only the bubbles move, so per-pixel motion accumulated
over a subsample of the sequence (a heat map) outlines the plume; its surrounding rectangle is the ROI.
Static structure (markers on the back-lit plate, dirt, a fixed dark blob) does not move and stays out.

Pixels: x right, y down. An ROI is (x, y, w, h) in pixels of the full image (cv2.boundingRect convention).
A heat map is float64 H x W: the fraction of the analysed frames (or frame pairs) in which a pixel moved.
"""
from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np

from bubblebox_core.atomic import atomic_write_bytes
from bubblebox_core.errors import InputError

METHODS = ("flow", "background")


def _gray(f, gain: float | None = None) -> np.ndarray:
    """8-bit grey. Other depths (Mono12/16 in uint16, float) are scaled by `gain` (one factor for the whole
    sequence, so that scaling cannot look like flicker); default: 255 / the frame's maximum."""
    f = np.asarray(f)
    if f.ndim == 3:
        f = cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)
    if f.dtype != np.uint8:
        g = gain if gain is not None else 255.0 / max(float(f.max()), 1e-12)
        f = np.clip(np.rint(f.astype(np.float64) * g), 0, 255).astype(np.uint8)
    return f


def _gain(f) -> float | None:
    f = np.asarray(f)
    return None if f.dtype == np.uint8 else 255.0 / max(float(f.max()), 1e-12)


def _small(f, scale):
    return f if scale == 1 else cv2.resize(f, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)


def farneback(prev: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    """Dense optical flow (H x W x 2, pixels per frame pair) with parameters for bubbles that move many pixels
    per frame (4 pyramid levels, 15 px window)."""
    return cv2.calcOpticalFlowFarneback(prev, nxt, None, 0.5, 4, 15, 3, 5, 1.1, 0)


def _noise_sigma(f: np.ndarray) -> float:
    """Robust per-pixel noise (grey levels) from the Laplacian-like residual of a frame (MAD)."""
    f = f.astype(np.float32)
    r = f[1:-1:2, 1:-1:2] - 0.25 * (f[:-2:2, 1:-1:2] + f[2::2, 1:-1:2] + f[1:-1:2, :-2:2] + f[1:-1:2, 2::2])
    return 1.4826 * float(np.median(np.abs(r - np.median(r)))) / np.sqrt(1.25) + 0.5


def motion_heat_map(frames, *, method: str = "background", stride: int = 1, max_frames: int = 40, scale: float = 0.5,
                    min_flow_px: float = 1.0, k_sigma: float = 5.0) -> np.ndarray:
    """Per-pixel motion accumulated over `frames` (iterable of 2D arrays, same size; uint8, or deeper data scaled
    to 8 bits by one factor from the first frame), float64 H x W in
    [0, 1]: the fraction of the analysed frames in which the pixel moved.

    method "flow": Farneback optical flow between consecutive frames (every `stride`-th pair), moving =
    |flow| > `min_flow_px` (full-resolution pixels). method "background": the per-pixel temporal median of the
    (every `stride`-th) frames is the background; moving = |frame - median| > `k_sigma` robust sigma of the
    residual (MAD over the image). Both run on images scaled by `scale` (speed) and use at most `max_frames`
    frames."""
    if method not in METHODS:
        raise InputError(f"heat-map method {method!r}: use one of {METHODS}")
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise InputError("motion_heat_map: no frames")
    gain = _gain(first)
    first = _gray(first, gain)
    H, W = first.shape
    stride = max(int(stride), 1)

    def check(f):
        f = _gray(f, gain)
        if f.shape != (H, W):
            raise InputError(f"motion_heat_map: frame of {f.shape[1]}x{f.shape[0]} in a sequence of {W}x{H}")
        return f

    if method == "flow":
        acc, n = None, 0
        prev = _small(first, scale)
        sigma = _noise_sigma(prev)
        grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
        for k, f in enumerate(itertools.islice(it, max(max_frames - 1, 1) * stride)):
            cur = _small(check(f), scale)
            if k % stride == 0:
                flow = farneback(prev, cur)
                mag = np.hypot(flow[..., 0], flow[..., 1]) / scale
                # flow without a change of brightness is the aperture problem on noise (flat dark markers):
                # a pixel moves only where the frame difference says something changed near it
                d = cv2.absdiff(cur, prev)
                changed = cv2.dilate((d > k_sigma * sigma * np.sqrt(2)).astype(np.uint8), grow)
                m = ((mag > min_flow_px) & (changed > 0)).astype(np.float64)
                acc = m if acc is None else acc + m
                n += 1
            prev = cur
        if n == 0:
            raise InputError("motion_heat_map(method='flow') needs at least two frames")
        heat = acc / n
    else:
        stack = [_small(first, scale)]
        for k, f in enumerate(itertools.islice(it, (max_frames - 1) * stride)):
            if (k + 1) % stride == 0:
                stack.append(_small(check(f), scale))
        if len(stack) < 3:
            raise InputError("motion_heat_map(method='background') needs at least three frames")
        S = np.stack(stack).astype(np.float32)
        med = np.median(S, axis=0)
        res = S - med
        res = np.abs(res - np.median(res[:, ::4, ::4], axis=(1, 2))[:, None, None])  # global light flicker
        sigma = 1.4826 * float(np.median(res[:, ::2, ::2])) + 0.5
        heat = (res > k_sigma * sigma).mean(0, dtype=np.float64)
    if scale != 1:
        heat = cv2.resize(heat, (W, H), interpolation=cv2.INTER_LINEAR)
    return heat


def roi_from_heat_map(heat: np.ndarray, *, margin_px: int = 16, min_fraction: float = 0.02,
                      min_area_px: int = 64, open_px: int = 3):
    """The rectangle (x, y, w, h) surrounding the significant motion of `heat`, grown by `margin_px` and
    clipped to the image, or None when nothing moved.

    Significant: heat >= `min_fraction` (fraction of analysed frames), after a morphological opening of
    `open_px` (isolated flickering pixels go) and keeping only connected regions of >= `min_area_px` pixels."""
    heat = np.asarray(heat, np.float64)
    H, W = heat.shape
    m = (heat >= max(min_fraction, 1e-9)).astype(np.uint8)
    if open_px > 1:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (open_px, open_px)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    keep = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_area_px) + 1
    if keep.size == 0:
        return None
    x0 = int(stats[keep, cv2.CC_STAT_LEFT].min())
    y0 = int(stats[keep, cv2.CC_STAT_TOP].min())
    x1 = int((stats[keep, cv2.CC_STAT_LEFT] + stats[keep, cv2.CC_STAT_WIDTH]).max())
    y1 = int((stats[keep, cv2.CC_STAT_TOP] + stats[keep, cv2.CC_STAT_HEIGHT]).max())
    x0, y0 = max(x0 - margin_px, 0), max(y0 - margin_px, 0)
    x1, y1 = min(x1 + margin_px, W), min(y1 + margin_px, H)
    return (x0, y0, x1 - x0, y1 - y0)


def roi_mask(shape, roi) -> np.ndarray:
    """uint8 mask (1 inside `roi`) of an image of `shape` (H, W)."""
    m = np.zeros(shape[:2], np.uint8)
    x, y, w, h = roi
    m[y:y + h, x:x + w] = 1
    return m


def touches_roi_border(bbox, roi, *, tol_px: int = 1) -> bool:
    """True when the box `bbox` (x, y, w, h; e.g. cv2.boundingRect of a contour) reaches within `tol_px` of the
    ROI border (a bubble the ROI may have cut), or lies outside the ROI."""
    x, y, w, h = bbox
    rx, ry, rw, rh = roi
    return bool(x - rx < tol_px or y - ry < tol_px or (rx + rw) - (x + w) < tol_px or (ry + rh) - (y + h) < tol_px)


def mean_flow(prev: np.ndarray, nxt: np.ndarray, roi=None, *, min_flow_px: float = 0.5):
    """First motion prediction (paper §3.1): the median optical flow (dx, dy) in pixels per frame pair over the
    moving pixels of `roi` (whole image if None), and the number of moving pixels. (nan, nan), 0 when nothing
    moves. Large displacements (more than ~ a bubble diameter per frame) make it an underestimate."""
    g = _gain(prev)
    a, b = _gray(prev, g), _gray(nxt, g)
    if roi is not None:
        x, y, w, h = roi
        a, b = a[y:y + h, x:x + w], b[y:y + h, x:x + w]
    flow = farneback(a, b)
    mag = np.hypot(flow[..., 0], flow[..., 1])
    mv = mag > min_flow_px
    if not mv.any():
        return np.array([np.nan, np.nan]), 0
    return np.median(flow[mv], axis=0), int(mv.sum())


def heat_map_image(heat: np.ndarray, roi, *, background: np.ndarray | None = None, label: str = "") -> np.ndarray:
    """BGR uint8 picture: the heat map (inferno colours) blended over `background` (a grey frame), the ROI as a
    white rectangle, a caption with the ROI."""
    heat = np.asarray(heat, np.float64)
    hv = np.clip(heat / max(float(heat.max()), 1e-12), 0, 1)
    col = cv2.applyColorMap(np.rint(255 * hv).astype(np.uint8), cv2.COLORMAP_INFERNO)
    if background is not None:
        g = cv2.cvtColor(_gray(background), cv2.COLOR_GRAY2BGR)
        a = (0.35 + 0.65 * hv)[..., None]
        col = np.clip(a * col + (1 - a) * g, 0, 255).astype(np.uint8)
    H, W = heat.shape
    t = max(1, W // 400)
    if roi is not None:
        x, y, w, h = roi
        cv2.rectangle(col, (x, y), (x + w - 1, y + h - 1), (255, 255, 255), t + 1)
    txt = (label + "  " if label else "") + (f"ROI x={roi[0]} y={roi[1]} w={roi[2]} h={roi[3]}" if roi is not None
                                             else "no motion: no ROI")
    fs = max(0.5, W / 1600)
    cv2.putText(col, txt, (8, int(28 * fs) + 4), cv2.FONT_HERSHEY_SIMPLEX, fs, (0, 0, 0), 3 * t, cv2.LINE_AA)
    cv2.putText(col, txt, (8, int(28 * fs) + 4), cv2.FONT_HERSHEY_SIMPLEX, fs, (255, 255, 255), t, cv2.LINE_AA)
    return col


def save_heat_map_png(heat: np.ndarray, roi, path, *, background: np.ndarray | None = None, label: str = "") -> Path:
    """Write `heat_map_image` as a PNG, atomically (temp + fsync + rename)."""
    ok, buf = cv2.imencode(".png", heat_map_image(heat, roi, background=background, label=label))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    return atomic_write_bytes(path, buf.tobytes())
