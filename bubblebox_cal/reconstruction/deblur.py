"""Bubble deblurring (paper §3.2, §4.1): a blind PSF estimate from back-lit bubble images, non-blind
deconvolution, and the paper's hybrid scheme (`Deblurrer`: estimate the PSF once on the first frames, then
deconvolve every later frame with it).

Pixels: x right, y down. A PSF is a float64 kernel of odd size, sum 1, centred (cv2.filter2D convention).
Motion angles are in radians in the pixel frame, measured from +x towards +y, modulo pi (vertical rise = pi/2).

Blind estimate. Back-lit bubbles are dark silhouettes on a flat back-light, and that is the prior used here:
outside its silhouettes the sharp image IS the back-light. For a candidate PSF K the image is deconvolved
(Wiener), the result is projected onto the prior (pixels outside the deconvolved silhouettes set to the
back-light level, the rest clipped to [0, back-light]) and blurred again with K; the candidate whose re-blurred
projection best explains the observed image wins. Too small a K leaves a blurred fringe outside the silhouettes
that the projection removes, too large a K rings and overshoots: both leave a residual. The search is
parametric (disc of radius R for defocus, a line of length L and angle theta for motion) on small crops around
the largest isolated bubbles, so it costs a few hundred small FFTs.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import scipy.fft as sfft
import scipy.ndimage as ndi
import scipy.optimize as sopt

from bubblebox_core.errors import InputError

KINDS = ("auto", "defocus", "gaussian", "motion")


class DeblurError(InputError):
    """An image the PSF cannot be estimated from (message names the reason and the fix)."""


# ---------------------------------------------------------------- parametric kernels

def _odd(size: int) -> int:
    size = int(size)
    if size < 3 or size % 2 == 0:
        raise InputError(f"PSF size must be odd and >= 3, got {size}")
    return size


def disc_psf(radius_px: float, size: int = 15, *, supersample: int = 8) -> np.ndarray:
    """Defocus PSF: a uniform disc of `radius_px` (pixel coverage by supersampling), normalized."""
    size = _odd(size)
    s = supersample
    h = size // 2
    g = (np.arange(size * s) + 0.5) / s - 0.5 - h
    X, Y = np.meshgrid(g, g)
    cov = (X * X + Y * Y <= max(radius_px, 0.0) ** 2).reshape(size, s, size, s).mean((1, 3))
    if cov.sum() <= 0 or radius_px < 0.5:
        cov = np.zeros((size, size))
        cov[h, h] = 1.0
    return cov / cov.sum()


def gaussian_psf(sigma_px: float, size: int = 15) -> np.ndarray:
    """Gaussian PSF of standard deviation `sigma_px`, integrated over each pixel (erf), normalized."""
    from scipy.special import erf

    size = _odd(size)
    h = size // 2
    x = np.arange(-h, h + 1, dtype=float)
    s = max(float(sigma_px), 1e-3) * np.sqrt(2.0)
    g = 0.5 * (erf((x + 0.5) / s) - erf((x - 0.5) / s))
    k = np.outer(g, g)
    return k / k.sum()


def motion_psf(length_px: float, angle_rad: float, size: int = 15) -> np.ndarray:
    """Linear motion PSF: a centred segment of `length_px` at `angle_rad` (from +x towards +y), bilinear
    splatting of dense samples along it, normalized."""
    size = _odd(size)
    h = size // 2
    L = float(np.clip(length_px, 0.0, size - 1))
    n = max(int(np.ceil(L * 8)) + 1, 2)
    t = np.linspace(-L / 2, L / 2, n)
    x = h + t * np.cos(angle_rad)
    y = h + t * np.sin(angle_rad)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    k = np.zeros((size + 1, size + 1))
    np.add.at(k, (y0, x0), (1 - fx) * (1 - fy))
    np.add.at(k, (y0, x0 + 1), fx * (1 - fy))
    np.add.at(k, (y0 + 1, x0), (1 - fx) * fy)
    np.add.at(k, (y0 + 1, x0 + 1), fx * fy)
    k = k[:size, :size]
    return k / k.sum()


@dataclasses.dataclass
class PsfFit:
    """A blind PSF estimate. `kind` is "none" (no significant blur), "defocus" (disc, `radius_px`) or
    "motion" (segment, `length_px`, `angle_rad`) or "gaussian" (`sigma_px`). `residual` is the RMS (grey levels) of the prior-projected
    re-blur; `residuals` holds the best residual of each family tried; `blobs` the number of bubbles used."""
    kind: str
    kernel: np.ndarray
    radius_px: float | None = None
    length_px: float | None = None
    angle_rad: float | None = None
    sigma_px: float | None = None
    residual: float = float("nan")
    residuals: dict = dataclasses.field(default_factory=dict)
    blobs: int = 0
    background: float = float("nan")

    def summary(self) -> dict:
        """JSON-ready description (degrees for the angle: a report surface)."""
        return {"kind": self.kind, "size_px": int(self.kernel.shape[0]),
                "radius_px": None if self.radius_px is None else round(float(self.radius_px), 3),
                "length_px": None if self.length_px is None else round(float(self.length_px), 3),
                "sigma_px": None if self.sigma_px is None else round(float(self.sigma_px), 3),
                "angle_deg": None if self.angle_rad is None else round(float(np.degrees(self.angle_rad)), 2),
                "residual_rms": round(float(self.residual), 4),
                "family_residuals_rms": {k: round(float(v), 4) for k, v in self.residuals.items()},
                "bubbles_used": int(self.blobs)}


# ---------------------------------------------------------------- non-blind deconvolution

def _otf(psf: np.ndarray, shape) -> np.ndarray:
    """rfft2 of `psf` zero-padded to `shape` with its centre moved to pixel (0, 0)."""
    k = np.zeros(shape)
    kh, kw = psf.shape
    k[:kh, :kw] = psf
    k = np.roll(k, (-(kh // 2), -(kw // 2)), axis=(0, 1))
    return sfft.rfft2(k)


def _fft_shape(h, w):
    return sfft.next_fast_len(h, real=True), sfft.next_fast_len(w, real=True)


def _pad(img, p, shape):
    """Pad by `p` (edge replicate), then to `shape` (edge replicate): keeps the circular FFT wrap on the
    (flat) back-light instead of across the image."""
    H, W = shape
    h, w = img.shape
    return cv2.copyMakeBorder(img, p, H - h - p, p, W - w - p, cv2.BORDER_REPLICATE)


def wiener(img: np.ndarray, psf: np.ndarray, *, nsr: float = 1e-2) -> np.ndarray:
    """Wiener deconvolution with a constant noise-to-signal power ratio `nsr` (float64 out, same shape)."""
    img = np.asarray(img, np.float64)
    p = psf.shape[0]
    shape = _fft_shape(img.shape[0] + 2 * p, img.shape[1] + 2 * p)
    K = _otf(psf, shape)
    F = sfft.rfft2(_pad(img, p, shape))
    out = sfft.irfft2(F * np.conj(K) / (np.abs(K) ** 2 + nsr), s=shape)
    return out[p:p + img.shape[0], p:p + img.shape[1]]


def richardson_lucy(img: np.ndarray, psf: np.ndarray, *, iterations: int = 30, eps: float = 1e-6) -> np.ndarray:
    """Richardson-Lucy deconvolution (non-negative images; FFT convolutions), float64 out."""
    img = np.asarray(img, np.float64)
    p = psf.shape[0]
    shape = _fft_shape(img.shape[0] + 2 * p, img.shape[1] + 2 * p)
    K = _otf(psf, shape)
    Kc = np.conj(K)
    O = np.maximum(_pad(img, p, shape), 0.0)
    S = O.copy()
    for _ in range(iterations):
        blur = sfft.irfft2(sfft.rfft2(S) * K, s=shape)
        S = S * sfft.irfft2(sfft.rfft2(O / np.maximum(blur, eps)) * Kc, s=shape)
    return S[p:p + img.shape[0], p:p + img.shape[1]]


def deconvolve(img: np.ndarray, psf: np.ndarray, *, method: str = "wiener", nsr: float = 1e-2,
               iterations: int = 30) -> np.ndarray:
    """Non-blind deconvolution of `img` by `psf`: "wiener" (one FFT pair, `nsr`) or "richardson-lucy"
    (`iterations`). Returns float64 in the input's grey scale (not clipped)."""
    if method == "wiener":
        return wiener(img, psf, nsr=nsr)
    if method in ("richardson-lucy", "rl"):
        return richardson_lucy(img, psf, iterations=iterations)
    raise InputError(f"deconvolution method {method!r}: use 'wiener' or 'richardson-lucy'")


# ---------------------------------------------------------------- blind estimate

def _levels(img: np.ndarray):
    """(back-light level, robust noise sigma, silhouette threshold) of a back-lit image."""
    sub = img[::2, ::2]
    bg = float(np.median(sub))
    sigma = 1.4826 * float(np.median(np.abs(sub - bg))) + 1e-6
    dev = img[img < bg - max(8 * sigma, 0.08 * bg)]
    if dev.size < 20:
        return bg, sigma, None
    dark = float(np.percentile(dev, 5))
    return bg, sigma, 0.5 * (bg + dark)


def _crops(imgs, size, max_blobs, mask=None):
    """Crops (float64) around the largest isolated bubbles of `imgs`, padded by `size` so that the circular
    FFT wrap stays on the back-light. Returns (crops, background level, threshold)."""
    out = []
    bg_all, thr_all = [], []
    for img in imgs:
        img = np.asarray(img, np.float64)
        bg, sigma, thr = _levels(img)
        if thr is None:
            continue
        m = (img < thr).astype(np.uint8)
        if mask is not None:
            m &= mask
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        H, W = img.shape
        order = np.argsort(-stats[1:, cv2.CC_STAT_AREA]) + 1
        pad = size + 2
        for k in order:
            x, y, w, h, a = stats[k]
            if a < 20:
                break
            x0, y0, x1, y1 = x - pad, y - pad, x + w + pad, y + h + pad
            if x0 < 0 or y0 < 0 or x1 > W or y1 > H:
                continue
            out.append(img[y0:y1, x0:x1])
            bg_all.append(bg)
            thr_all.append(thr)
            if len(out) >= max_blobs:
                break
        if len(out) >= max_blobs:
            break
    if not out:
        raise DeblurError("no isolated bubble silhouette found to estimate the PSF from (need dark bubbles on "
                          "a bright back-light, away from the image border): give frames with bubbles")
    return out, float(np.median(bg_all)), float(np.median(thr_all))


class _Objective:
    """RMS residual of the prior-projected re-blur for a candidate PSF over all crops (one batched FFT)."""

    _FILL = np.zeros((3, 3, 3), bool)
    _FILL[1] = [[0, 1, 0], [1, 1, 1], [0, 1, 0]]   # hole filling within each crop, not across the stack

    def __init__(self, crops, bg, thr, nsr):
        self.bg, self.thr, self.nsr = bg, thr, nsr
        H = max(c.shape[0] for c in crops)
        W = max(c.shape[1] for c in crops)
        self.shape = _fft_shape(H, W)
        self.O = np.stack([cv2.copyMakeBorder(c, 0, self.shape[0] - c.shape[0], 0, self.shape[1] - c.shape[1],
                                              cv2.BORDER_REPLICATE) for c in crops])
        self.F = sfft.rfft2(self.O)
        self.valid = np.zeros(self.O.shape, bool)
        for k, c in enumerate(crops):
            self.valid[k, :c.shape[0], :c.shape[1]] = True

    def __call__(self, psf: np.ndarray) -> float:
        K = _otf(psf, self.shape)
        S = sfft.irfft2(self.F * (np.conj(K) / (np.abs(K) ** 2 + self.nsr)), s=self.shape)
        # silhouette threshold halfway between the back-light and the darkest deconvolved rim: under heavy
        # blur the observed image's own dark level is far too bright
        dark = min(float(np.percentile(S[self.valid], 1.0)), self.thr)
        thr = 0.5 * (self.bg + max(dark, 0.0))
        sil = ndi.binary_fill_holes(S < thr, structure=self._FILL)  # a bright core is inside its bubble
        P = np.where(sil, np.clip(S, 0.0, self.bg), self.bg)
        R = sfft.irfft2(sfft.rfft2(P) * K, s=self.shape)
        d = (R - self.O)[self.valid]
        return float(np.sqrt(np.mean(d * d)))


def _fit_defocus(obj, size, make=disc_psf, step=0.5, top=None):
    rs = np.arange(0.0, (size / 2 - 0.49) if top is None else top, step)
    vals = np.array([obj(make(r, size)) for r in rs])
    k = int(vals.argmin())
    lo, hi = rs[max(k - 1, 0)], rs[min(k + 1, len(rs) - 1)]
    if hi > lo:
        res = sopt.minimize_scalar(lambda r: obj(make(r, size)), bounds=(lo, hi), method="bounded",
                                   options={"xatol": 0.05})
        if res.fun < vals[k]:
            return float(res.x), float(res.fun)
    return float(rs[k]), float(vals[k])


def _fit_motion(obj, size):
    angles = np.radians(np.arange(0, 180, 15.0))
    lengths = np.arange(2.0, size - 0.5, 2.0)
    best = (np.inf, 0.0, 0.0)
    for L in lengths:
        for a in angles:
            v = obj(motion_psf(L, a, size))
            if v < best[0]:
                best = (v, L, a)
    v0, L0, a0 = best
    res = sopt.minimize(lambda q: obj(motion_psf(q[0], q[1], size)), x0=[L0, a0], method="Nelder-Mead",
                        options={"xatol": 0.02, "fatol": 1e-4, "initial_simplex":
                                 [[L0, a0], [L0 + 1.5, a0], [L0, a0 + np.radians(8)]], "maxiter": 120})
    if res.fun < v0:
        L, a = float(np.clip(res.x[0], 0, size - 1)), float(res.x[1]) % np.pi
        return L, a, float(res.fun)
    return float(L0), float(a0), float(v0)


def fit_psf(images, *, size: int = 15, kind: str = "auto", max_blobs: int = 8, nsr: float = 3e-3,
            mask: np.ndarray | None = None, min_gain: float = 0.9) -> PsfFit:
    """Blind PSF estimate from one back-lit image or a list of them (the first frames of a sequence).

    `kind`: "defocus" (disc), "gaussian", "motion" (segment) or "auto": the isotropic family (disc or
    Gaussian) with the lower residual, motion only when it beats that by the factor `min_gain`; a disc below
    0.75 px radius, a Gaussian below 0.5 px sigma or a segment below 1.5 px is reported as "none".
    `mask` (uint8, 1 = use) restricts the bubbles used, e.g. to the motion ROI: a static marker is not motion
    blurred and must not vote."""
    size = _odd(size)
    if kind not in KINDS:
        raise InputError(f"PSF kind {kind!r}: use one of {KINDS}")
    imgs = [images] if isinstance(images, np.ndarray) and images.ndim == 2 else list(images)
    crops, bg, thr = _crops(imgs, size, max_blobs, mask)
    obj = _Objective(crops, bg, thr, nsr)
    res = {}
    common = dict(residuals=res, blobs=len(crops), background=bg)
    if kind in ("auto", "defocus"):
        r, res["defocus"] = _fit_defocus(obj, size)
    if kind in ("auto", "gaussian"):
        sg, res["gaussian"] = _fit_defocus(obj, size, gaussian_psf, 0.4, size / 4)
    if kind in ("auto", "motion"):
        L, a, res["motion"] = _fit_motion(obj, size)
    iso = min((v, k) for k, v in res.items() if k != "motion")[1] if kind != "motion" else None
    if kind == "motion" or (kind == "auto" and res["motion"] < min_gain * res[iso]):
        if kind == "auto" and L < 1.5:
            return PsfFit("none", disc_psf(0.0, size), length_px=L, angle_rad=a, residual=res["motion"], **common)
        return PsfFit("motion", motion_psf(L, a, size), length_px=L, angle_rad=a, residual=res["motion"], **common)
    if iso == "gaussian":
        if kind == "auto" and sg < 0.5:
            return PsfFit("none", disc_psf(0.0, size), sigma_px=sg, residual=res[iso], **common)
        return PsfFit("gaussian", gaussian_psf(sg, size), sigma_px=sg, residual=res[iso], **common)
    if kind == "auto" and r < 0.75:
        return PsfFit("none", disc_psf(0.0, size), radius_px=r, residual=res[iso], **common)
    return PsfFit("defocus", disc_psf(r, size), radius_px=r, residual=res[iso], **common)


def estimate_psf(img, *, size: int = 15, kind: str = "auto", **kw) -> np.ndarray:
    """Blind PSF (normalized, `size` x `size`, odd) from a back-lit bubble image (see `fit_psf`)."""
    return fit_psf(img, size=size, kind=kind, **kw).kernel


class Deblurrer:
    """The paper's hybrid scheme: `fit` the PSF blind once on the first frames, then `apply` non-blind
    deconvolution to every frame (integer images come back in their dtype, clipped; float stays float).

    `to_json()` / `from_json()` carry the fitted PSF parameters, so a fit made on deck can be applied on the
    box without refitting."""

    def __init__(self, fit: PsfFit, *, method: str = "wiener", nsr: float = 1e-2, iterations: int = 30):
        if method not in ("wiener", "richardson-lucy", "rl"):
            raise InputError(f"deconvolution method {method!r}: use 'wiener' or 'richardson-lucy'")
        self.psf_fit, self.method, self.nsr, self.iterations = fit, method, nsr, iterations
        self._filters = {}

    @classmethod
    def fit(cls, frames, *, size: int = 15, kind: str = "auto", method: str = "wiener", nsr: float = 1e-2,
            iterations: int = 30, mask=None, max_blobs: int = 8) -> "Deblurrer":
        """Blind fit (`fit_psf`, its own nsr 3e-3) on `frames`; `nsr` is the Wiener ratio for `apply`."""
        return cls(fit_psf(frames, size=size, kind=kind, mask=mask, max_blobs=max_blobs), method=method, nsr=nsr,
                   iterations=iterations)

    def _wiener(self, img):
        """Wiener with the filter cached per frame size (every frame of a camera has the same size): one FFT
        pair per frame."""
        p = self.psf.shape[0]
        shape = _fft_shape(img.shape[0] + 2 * p, img.shape[1] + 2 * p)
        G = self._filters.get(shape)
        if G is None:
            K = _otf(self.psf, shape)
            G = self._filters[shape] = np.conj(K) / (np.abs(K) ** 2 + self.nsr)
        out = sfft.irfft2(sfft.rfft2(_pad(img, p, shape)) * G, s=shape)
        return out[p:p + img.shape[0], p:p + img.shape[1]]

    def to_json(self) -> dict:
        return {"psf": self.psf_fit.summary(), "method": self.method, "nsr": self.nsr,
                "iterations": self.iterations}

    @classmethod
    def from_json(cls, doc: dict) -> "Deblurrer":
        """Rebuild from `to_json()` (the kernel is regenerated from its parameters)."""
        p = doc["psf"]
        kind, size = p["kind"], int(p["size_px"])
        if kind == "defocus":
            k = disc_psf(p["radius_px"], size)
        elif kind == "gaussian":
            k = gaussian_psf(p["sigma_px"], size)
        elif kind == "motion":
            k = motion_psf(p["length_px"], np.radians(p["angle_deg"]), size)
        elif kind == "none":
            k = disc_psf(0.0, size)
        else:
            raise InputError(f"PSF kind {kind!r} in the JSON: expected none, defocus, gaussian or motion")
        fit = PsfFit(kind, k, radius_px=p.get("radius_px"), length_px=p.get("length_px"),
                     angle_rad=None if p.get("angle_deg") is None else float(np.radians(p["angle_deg"])),
                     sigma_px=p.get("sigma_px"), residual=p.get("residual_rms", float("nan")),
                     residuals=dict(p.get("family_residuals_rms", {})), blobs=p.get("bubbles_used", 0))
        return cls(fit, method=doc.get("method", "wiener"), nsr=doc.get("nsr", 1e-2),
                   iterations=doc.get("iterations", 30))

    @property
    def psf(self) -> np.ndarray:
        return self.psf_fit.kernel

    @property
    def active(self) -> bool:
        return self.psf_fit.kind != "none"

    def apply(self, img: np.ndarray) -> np.ndarray:
        if self.method == "wiener":
            out = self._wiener(np.asarray(img, np.float64))
        else:
            out = deconvolve(img, self.psf, method=self.method, nsr=self.nsr, iterations=self.iterations)
        dt = np.asarray(img).dtype
        if dt.kind in "ui":
            info = np.iinfo(dt)
            return np.clip(np.rint(out), info.min, info.max).astype(dt)
        return out
