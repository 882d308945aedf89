"""Per-image bubble detection on back-lit images, independent of the bubbles' contrast: a seed mask of everything
clearly darker than the back-light (its level, or a per-pixel background model for uneven light) -> outer
contours -> per blob, the silhouette edge threshold halfway between the back-light and the blob's own darkest
level (never above the dark-rim default) -> outer contours again (inner contours, i.e. bright cores, are
ignored: the silhouette is the region inside the outer edge whatever its core brightness) -> ellipse fit; the
filled silhouette's pixels are kept for the 3D size. Touching bubbles (one silhouette, two bodies) are split
along the saddle of their distance transform (`split_touching`)."""
from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

DARK_LEVEL = 26.0   # 8-bit level of a back-lit bubble's rim (the silhouette threshold is halfway to the back-light)
SEED_CONTRAST = 0.06  # a blob must be this much (fraction of the back-light, and >= SEED_MIN_DN) darker to seed
SEED_MIN_DN = 8.0
MIN_CONTRAST = 0.2    # a blob whose darkest level is not this much below the back-light is noise, ringing or haze


@dataclasses.dataclass
class Detection:
    """One bubble silhouette in one image (pixels, x right / y down)."""
    centre_px: np.ndarray          # (2,) silhouette centroid
    area_px: float
    ellipse: tuple                 # cv2.fitEllipse: ((cx, cy), (major, minor), angle_deg)
    contour: np.ndarray            # (K, 2) outer contour pixels
    pixels: np.ndarray             # (M, 2) filled silhouette pixel centres
    touches_edge: bool
    threshold: float = math.nan    # the silhouette edge level used (8-bit)
    contrast: float = math.nan     # 1 - darkest level / back-light level at the blob
    edge_width_px: float = math.nan   # mean 25-75 % edge width across the contour (blur), px
    split: bool = False            # one part of a silhouette split along its distance-transform saddle


def background_level(img: np.ndarray) -> float:
    """The back-light level: the median of every 4th pixel in both directions (bubbles cover a small share
    of a frame). 8-bit images: exact median from a 256-bin histogram (same value as np.median)."""
    sub = img[::4, ::4]
    if sub.dtype != np.uint8 or sub.size == 0:
        return float(np.median(sub))
    c = np.cumsum(cv2.calcHist([np.ascontiguousarray(sub)], [0], None, [256], [0, 256]).ravel())
    n = sub.size
    # k-th smallest value (0-based) = first grey level whose cumulative count exceeds k
    lo = int(np.searchsorted(c, (n - 1) // 2, side="right"))
    hi = int(np.searchsorted(c, n // 2, side="right"))
    return 0.5 * (lo + hi)


def dark_mask(img: np.ndarray, thr: float) -> np.ndarray:
    """uint8 mask, 1 where img < thr. For 8-bit images img < thr <=> img <= ceil(thr) - 1 (cv2.threshold)."""
    if img.dtype == np.uint8:
        t = math.ceil(thr) - 1
        if t < 0:
            return np.zeros(img.shape, np.uint8)
        return cv2.threshold(img, min(t, 255), 1, cv2.THRESH_BINARY_INV)[1]
    return (img < thr).astype(np.uint8)


def detect(img: np.ndarray, *, min_area_px: int = 12, threshold: float | None = None,
           dark_level: float | None = None, background=None, adaptive: bool = True) -> list[Detection]:
    """Bubbles in an 8-bit grey back-lit image.

    `threshold` given: one fixed silhouette threshold for the whole image (the original detector). Otherwise,
    `adaptive` (default): blobs darker than the back-light by SEED_CONTRAST are found first; each blob's
    edge threshold is halfway between the back-light and max(its darkest level, `dark_level`), so a pale bubble
    (low contrast, turbid water) or a dark disc is cut at its own half-contrast edge, and a bubble with the
    usual dark rim at exactly the original threshold; blobs less than MIN_CONTRAST darker than the light at
    their darkest are not bubbles (noise, deconvolution ringing, haze). `adaptive=False`: the fixed threshold halfway between
    the back-light and `dark_level` (DARK_LEVEL). `background`: the back-light, a level or a per-pixel
    model (H, W) of an uneven light (`background_model`); default the image's median."""
    img = np.asarray(img)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    field = background is not None and np.ndim(background) == 2
    bg = (float(background) if background is not None and not field else background_level(img)) \
        if not field else float(np.median(background[::8, ::8]))
    dark_level = DARK_LEVEL if dark_level is None else dark_level
    if threshold is not None or not adaptive:
        thr = threshold if threshold is not None else 0.5 * (bg + dark_level)
        return _detect_fixed(img, dark_mask(img, thr), thr, bg, min_area_px)
    delta = max(SEED_CONTRAST * bg, SEED_MIN_DN)
    if field:
        ref = np.clip(np.asarray(background, float) - delta, 0, 255)
        seed = (img < ref).astype(np.uint8)
    else:
        seed = dark_mask(img, bg - delta)
    contours, _ = cv2.findContours(seed, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    H, W = img.shape
    out = []
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        if w * h < min_area_px:
            continue
        patch = img[y:y + h, x:x + w]
        sub = np.zeros((h, w), np.uint8)
        cv2.drawContours(sub, [c - np.array([x, y], c.dtype)], -1, 1, thickness=cv2.FILLED)
        lo = float(cv2.minMaxLoc(patch, mask=sub)[0])
        bgk = float(background[y + h // 2, x + w // 2]) if field else bg
        dk = max(lo, dark_level)
        thr = 0.5 * (bgk + dk)
        if not lo < thr or lo > (1.0 - MIN_CONTRAST) * bgk:
            continue
        m = dark_mask(patch, thr) & sub
        a_seed = float(cv2.countNonZero(sub))
        ds = [_detection(c2 + np.array([x, y], c2.dtype), thr, bgk, min_area_px, W, H)
              for c2 in cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]]
        ds = [d for d in ds if d is not None]
        if not ds:
            continue
        # edge width: the seed level lies a fraction f of the step from the back-light, the silhouette edge at
        # one half; on a ramp of width w they are (1/2 - f) w apart along the whole perimeter
        f = min(delta / max(bgk - lo, 1e-9), 0.45)
        per = sum(cv2.arcLength(d.contour.reshape(-1, 1, 2), True) for d in ds)
        w_edge = max(a_seed - sum(d.area_px for d in ds), 0.0) / max(per, 1.0) / (0.5 - f)
        for d in ds:
            d.contrast = 1.0 - lo / max(bgk, 1e-9)
            d.edge_width_px = float(w_edge)
            out.append(d)
    return out


def _detection(c, thr, bg, min_area_px, W, H):
    """A Detection from an outer contour (image coordinates), or None when too small."""
    if len(c) < 5:
        return None
    x, y, w, h = cv2.boundingRect(c)
    if w * h < min_area_px:
        return None  # the filled silhouette has at most w*h pixels
    # fill the contour in its bounding box only (not a full-size mask per contour)
    sub = np.zeros((h, w), np.uint8)
    cv2.drawContours(sub, [c - np.array([x, y], c.dtype)], -1, 1, thickness=cv2.FILLED)
    vv, uu = np.nonzero(sub)
    if vv.size < min_area_px:
        return None
    px = np.empty((vv.size, 2))
    px[:, 0] = uu + x
    px[:, 1] = vv + y
    return Detection(px.mean(0), float(vv.size), cv2.fitEllipse(c), c.reshape(-1, 2), px,
                     bool(x <= 0 or y <= 0 or x + w >= W or y + h >= H), threshold=float(thr),
                     contrast=1.0 - DARK_LEVEL / max(bg, 1e-9))


def _detect_fixed(img, mask, thr, bg, min_area_px):
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    H, W = img.shape
    out = []
    for c in contours:
        d = _detection(c, thr, bg, min_area_px, W, H)
        if d is not None:
            out.append(d)
    return out


def background_model(frames, *, percentile: float = 75.0, uniform_tol: float = 0.04):
    """The back-light from frames of a sequence (bubbles move, the light does not): per 8 x 8 block the mean,
    its `percentile` over the frames, the largest of each 3 x 3 blocks (bubbles are dark) smoothed, back to
    full size. Returns (model (H, W) float32, or None when the light is uniform within `uniform_tol`; the
    relative spread (p98 - p2) / median of the model)."""
    frames = [np.asarray(f) for f in frames]
    H, W = frames[0].shape[:2]
    small = np.stack([cv2.resize(f.astype(np.float32), (max(W // 8, 1), max(H // 8, 1)),
                                 interpolation=cv2.INTER_AREA) for f in frames])
    m = np.percentile(small, percentile, axis=0).astype(np.float32)
    m = cv2.GaussianBlur(cv2.dilate(m, np.ones((3, 3), np.uint8)), (0, 0), 2.0)
    med = float(np.median(m))
    lo, hi = np.percentile(m, [2, 98])
    spread = float((hi - lo) / max(med, 1e-9))
    if spread <= uniform_tol:
        return None, spread
    return cv2.resize(m, (W, H), interpolation=cv2.INTER_LINEAR), spread


def split_touching(det: Detection, *, min_core_ratio: float = 0.35, min_area_px: int = 12) -> list[Detection]:
    """The parts of a silhouette of touching bubbles: the distance transform of the filled silhouette has one
    peak per body; the cores (distance > `min_core_ratio` x the largest, cut at the saddle between the bodies)
    are the bodies; each pixel goes to the body whose inscribed circle it lies deepest in. Returns [det] when it has one core; otherwise one Detection per
    part (`split` = True: its contour runs along the cut for part of its length)."""
    x0, y0 = det.pixels.min(0).astype(int)
    x1, y1 = det.pixels.max(0).astype(int)
    h, w = y1 - y0 + 3, x1 - x0 + 3
    m = np.zeros((h, w), np.uint8)
    m[det.pixels[:, 1].astype(int) - y0 + 1, det.pixels[:, 0].astype(int) - x0 + 1] = 1
    dist = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    dmax = float(dist.max())
    best = None
    for r in (0.7, 0.6, 0.5, 0.4, min_core_ratio):   # the highest cut that separates the bodies
        n, lab = cv2.connectedComponents((dist > r * dmax).astype(np.uint8), connectivity=8)
        sizes = np.bincount(lab.ravel())[1:]
        if n - 1 >= 2 and np.sort(sizes)[-2] >= 4:
            best = lab
            break
    if best is None:
        return [det]
    # each body: its core's peak (centre) and peak distance (radius); a pixel goes to the body whose circle it
    # is deepest in (|p - c_k| - r_k smallest): the cut runs through the neck between the two
    K = int(best.max())
    yy, xx = np.nonzero(m)
    dd = dist[yy, xx]
    lab = best[yy, xx]
    cen, rad = [], []
    for k in range(1, K + 1):
        sel = lab == k
        j = int(np.argmax(np.where(sel, dd, -1.0)))
        cen.append((xx[j], yy[j]))
        rad.append(float(dd[j]))
    cen, rad = np.array(cen, float), np.array(rad)
    score = np.hypot(xx[:, None] - cen[None, :, 0], yy[:, None] - cen[None, :, 1]) - rad[None, :]
    own = np.argmin(score, axis=1) + 1
    ws = np.zeros_like(best)
    ws[yy, xx] = own
    parts = []
    for k in range(1, int(best.max()) + 1):
        pm = ((ws == k) & (m > 0)).astype(np.uint8)
        if int(pm.sum()) < min_area_px:
            continue
        cs = cv2.findContours(pm, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]
        if not cs:
            continue
        c = max(cs, key=cv2.contourArea) + np.array([x0 - 1, y0 - 1], np.int32)
        vv, uu = np.nonzero(pm)
        if len(c) < 5:
            continue
        px = np.c_[uu + x0 - 1, vv + y0 - 1].astype(float)
        parts.append(Detection(px.mean(0), float(vv.size), cv2.fitEllipse(c), c.reshape(-1, 2), px,
                               det.touches_edge, threshold=det.threshold, contrast=det.contrast,
                               edge_width_px=det.edge_width_px, split=True))
    return parts if len(parts) >= 2 else [det]
