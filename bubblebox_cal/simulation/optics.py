"""Image-formation optics shared by the board renderer (render.py) and the bubble simulator (bubbles.py).

Thin-lens blur circle: a lens of focal length f (pixels) and entrance-pupil diameter A (m), focused at the
distance S_f (m), images a point at the distance S (m) as a disc of diameter

    c = f_px * A * |1/S_f - 1/S|   pixels.

This is the thin-lens circle of confusion A * f / (S_f - f) * |S - S_f| / S with S_f - f ~ S_f: the exact
factor S_f / (S_f - f) needs the focal length in metres (the pixel pitch), which a camera model does not
know; it is ~1.02 for a 4 mm lens focused at 0.2 m. Distances are Euclidean, along the ray in the outer
medium: the apparent distance behind a port is not modelled.

f_px is the paraxial focal length, the scale of the projection at the optical axis (px per unit tan(angle)):
the mean of the lens' fx and fy. It is exact for every lens with a pinhole core (distortion vanishes on the
axis); a numeric derivative of the projection would only approximate it.

Kernels are normalized (they keep the integrated signal): `disc_kernel` (pillbox, defocus), `line_kernel`
(linear motion blur), and a per-pixel Gaussian blur (`blur_per_pixel`).
"""
from __future__ import annotations

import math

import numpy as np


def focal_px(lens) -> float:
    """Paraxial focal length (px) of a lens model: mean of fx and fy."""
    fx, fy = (float(v) for v in lens.intrinsics()[:2])
    return (fx + fy) / 2


def blur_circle_px(f_px: float, aperture_m: float, focus_m: float, distance_m) -> np.ndarray:
    """Thin-lens blur-circle diameter (px) of points at `distance_m` (m, array; the result has its float
    dtype) for a lens of focal length `f_px` (px), entrance pupil `aperture_m` (m), focused at `focus_m` (m).
    A point at infinity gives f_px * aperture / focus; distance 0 gives inf."""
    d = np.asarray(distance_m)
    if not np.issubdtype(d.dtype, np.floating):
        d = d.astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return f_px * aperture_m * np.abs(1.0 / focus_m - 1.0 / d)


def disc_kernel(diameter_px: float, s: int = 8) -> np.ndarray:
    """Normalized pillbox (uniform disc) of `diameter_px` (px), float64, odd size 2 * ceil(d/2) + 1; each
    pixel's weight is the fraction of its s x s sample points inside the disc."""
    r = diameter_px / 2
    n = int(math.ceil(r))
    ax = (np.arange((2 * n + 1) * s) + 0.5) / s - (n + 0.5)
    x, y = np.meshgrid(ax, ax)
    k = (x * x + y * y <= r * r).astype(float).reshape(2 * n + 1, s, 2 * n + 1, s).sum((1, 3))
    return k / k.sum()


def line_kernel(length_px: float, angle_rad: float) -> np.ndarray:
    """Normalized linear motion-blur kernel (float32): a box of `length_px` pixels along the direction
    `angle_rad` from the +u axis, anti-aliased ends and one pixel wide across."""
    n = int(np.ceil(length_px)) | 1
    n = max(n + 2, 3)
    c = (n - 1) / 2
    yy, xx = np.mgrid[0:n, 0:n] - c
    ux, uy = np.cos(angle_rad), np.sin(angle_rad)
    along = xx * ux + yy * uy
    across = -xx * uy + yy * ux
    k = np.clip(length_px / 2 + 0.5 - np.abs(along), 0, 1) * np.clip(1 - np.abs(across), 0, 1)
    return (k / k.sum()).astype(np.float32)


GAUSSIAN_LEVELS_PX = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0)


def blur_per_pixel(image: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Blur each pixel of a float32 image (H, W) by its own Gaussian sigma (px, (H, W)): linear interpolation
    between copies blurred at the sigmas GAUSSIAN_LEVELS_PX (larger sigmas are clipped to the last)."""
    import cv2

    levels = np.array(GAUSSIAN_LEVELS_PX)
    sig = np.clip(sigma, 0, levels[-1]).astype(np.float32)
    k = np.clip(np.searchsorted(levels, sig, side="right") - 1, 0, len(levels) - 2)
    frac = (sig - levels[k]) / (levels[k + 1] - levels[k])
    out = np.zeros_like(image)
    for i in range(int(k.min()), int(k.max()) + 2):
        w = np.where(k == i, 1.0 - frac, 0.0) + np.where(k == i - 1, frac, 0.0)
        if not np.any(w > 0):
            continue
        img = image if levels[i] == 0 else cv2.GaussianBlur(image, (0, 0), levels[i], borderType=cv2.BORDER_REFLECT)
        out += (w * img).astype(np.float32)
    return out


# ------------------------------------------------------------------------------------------------ bubble optics
N_WATER, N_GAS = 1.34, 1.0


def fresnel_reflectance(cos_i: np.ndarray, n1: float, n2: float) -> tuple[np.ndarray, np.ndarray]:
    """Unpolarized Fresnel reflectance R (0..1) of light going from index `n1` into `n2` at incidence cos_i (>= 0)
    and cos of the refraction angle (NaN under total internal reflection, where R = 1)."""
    cos_i = np.clip(cos_i, 0.0, 1.0)
    sin2_t = (n1 / n2) ** 2 * (1.0 - cos_i * cos_i)
    tir = sin2_t >= 1.0
    cos_t = np.sqrt(np.clip(1.0 - sin2_t, 0.0, 1.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        rs = (n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t)
        rp = (n1 * cos_t - n2 * cos_i) / (n1 * cos_t + n2 * cos_i)
    R = np.where(tir, 1.0, 0.5 * (rs * rs + rp * rp))
    return np.nan_to_num(R, nan=1.0), np.where(tir, np.nan, cos_t)


def refract(d: np.ndarray, nrm: np.ndarray, eta: float) -> np.ndarray:
    """Refracted unit directions (N,3) of unit rays `d` at surfaces with unit normals `nrm` facing against `d`,
    eta = n_from / n_to; rows under total internal reflection are NaN."""
    cos_i = -np.einsum("ij,ij->i", d, nrm)
    sin2_t = eta * eta * (1.0 - cos_i * cos_i)
    with np.errstate(invalid="ignore"):
        cos_t = np.sqrt(1.0 - sin2_t)
    return eta * d + (eta * cos_i - cos_t)[:, None] * nrm


def reflect(d: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """Mirror directions of rays `d` (N,3) at unit normals `nrm`."""
    return d - 2.0 * np.einsum("ij,ij->i", d, nrm)[:, None] * nrm


def backlight_radiance(cos_angle: np.ndarray, half_angle_rad: float, edge: float = 0.15) -> np.ndarray:
    """Relative radiance (0..1) of a back-light of angular radius `half_angle_rad` seen along a direction at the
    angle acos(cos_angle) from the undeviated line of sight: 1 inside, 0 outside, a linear edge of relative
    width `edge` (a diffuser's soft border)."""
    th = np.arccos(np.clip(cos_angle, -1.0, 1.0))
    w = max(edge * half_angle_rad, 1e-6)
    return np.clip((half_angle_rad + 0.5 * w - th) / w, 0.0, 1.0)
