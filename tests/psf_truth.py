"""Blur kernels drawn with OpenCV, independent of `deblur`'s own PSF models: the truth the PSF estimates and
deconvolutions are compared with (tests and benchmarks/bench_roi_deblur.py). Supersampled `ss` x, area-averaged
to `size` x `size`, normalised to sum 1."""
import cv2
import numpy as np


def truth_disc(r_px, size=15, ss=8):
    """Defocus: a disc of radius `r_px` pixels."""
    c = np.zeros((size * ss, size * ss), np.uint8)
    cv2.circle(c, ((size * ss) // 2, (size * ss) // 2), int(round(r_px * ss)), 255, -1)
    k = cv2.resize(c.astype(float), (size, size), interpolation=cv2.INTER_AREA)
    return k / k.sum()


def truth_line(length_px, angle_rad, size=15, ss=8):
    """Linear motion: a line of `length_px` pixels at `angle_rad` from +x towards +y (pi/2: vertical)."""
    c = np.zeros((size * ss, size * ss))
    cc = (size * ss) / 2
    dx, dy = np.cos(angle_rad) * length_px * ss / 2, np.sin(angle_rad) * length_px * ss / 2
    cv2.line(c, (int(round(cc - dx)), int(round(cc - dy))), (int(round(cc + dx)), int(round(cc + dy))), 1.0,
             thickness=ss // 2)
    k = cv2.resize(c, (size, size), interpolation=cv2.INTER_AREA)
    return k / k.sum()
