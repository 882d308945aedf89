"""Per-image bubble detection on back-lit images: threshold -> outer contours (inner contours, i.e. the bright
cores, are ignored) -> ellipse fit; the filled silhouette's pixels are kept for the 3D size."""
from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

DARK_LEVEL = 26.0   # 8-bit level of a back-lit bubble's rim (the silhouette threshold is halfway to the back-light)


@dataclasses.dataclass
class Detection:
    """One bubble silhouette in one image (pixels, x right / y down)."""
    centre_px: np.ndarray          # (2,) silhouette centroid
    area_px: float
    ellipse: tuple                 # cv2.fitEllipse: ((cx, cy), (major, minor), angle_deg)
    contour: np.ndarray            # (K, 2) outer contour pixels
    pixels: np.ndarray             # (M, 2) filled silhouette pixel centres
    touches_edge: bool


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
           dark_level: float | None = None) -> list[Detection]:
    """Bubbles in an 8-bit grey back-lit image. `threshold` defaults to halfway between the background and
    the bubble rim level `dark_level` (an unbiased silhouette edge for anti-aliased edges)."""
    img = np.asarray(img)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    bg = background_level(img)
    dark_level = DARK_LEVEL if dark_level is None else dark_level
    thr = threshold if threshold is not None else 0.5 * (bg + dark_level)
    mask = dark_mask(img, thr)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    H, W = img.shape
    out = []
    for c in contours:
        if len(c) < 5:
            continue
        x, y, w, h = cv2.boundingRect(c)
        if w * h < min_area_px:
            continue  # the filled silhouette has at most w*h pixels
        # fill the contour in its bounding box only (not a full-size mask per contour)
        sub = np.zeros((h, w), np.uint8)
        cv2.drawContours(sub, [c - np.array([x, y], c.dtype)], -1, 1, thickness=cv2.FILLED)
        vv, uu = np.nonzero(sub)
        if vv.size < min_area_px:
            continue
        px = np.empty((vv.size, 2))
        px[:, 0] = uu + x
        px[:, 1] = vv + y
        out.append(Detection(px.mean(0), float(vv.size), cv2.fitEllipse(c), c.reshape(-1, 2), px,
                             bool(x <= 0 or y <= 0 or x + w >= W or y + h >= H)))
    return out
