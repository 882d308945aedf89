"""Bubble simulator: back-lit ellipsoid bubbles rising on zig-zag paths, rendered through a rig's real cameras.

Rig frame (metres, +z up). Every bubble keeps its volume; its horizontal/vertical axis ratio oscillates frame to
frame and its symmetry axis wobbles a few degrees off vertical. Pixels are rendered by back-projecting them
through the camera model (housing included: `Rig.backproject`) and intersecting the rays with the ellipsoids,
only inside each bubble's projected bounding box (exact rays, no ray-map interpolation; `RayCache` keeps the
exact rays of the pixel tiles already used). Scenes: `random_bubbles` (every bubble in view for the whole
sequence) and `paper_table1_bubbles` (Jordt et al. 2015 Table 1: 300 bubbles born below the view over 100
frames in three plumes). Optional motion blur (sub-exposure renders averaged) and defocus blur (thin-lens
circle of confusion per bubble). Ground truth: docs/bubble-simulator.md.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.ray_cache import RayCache, subpixel_offsets
from bubblebox_cal.simulation import optics
from bubblebox_cal.simulation.sessions import SimulatedSession, with_options
from bubblebox_core.errors import InputError
from bubblebox_core.session import CameraInfo

BACKGROUND = 0.90   # back-light level (fraction of full scale)
RIM = 0.10          # bubble rim (grazing incidence: the light is refracted/reflected away)
CORE = 0.80         # bubble core at normal incidence
D_MIN_M, D_MAX_M = 0.0002, 0.020   # equivalent diameters drawn outside this range are drawn again



@dataclasses.dataclass(frozen=True)
class Shading:
    """How a bubble looks against the back-light (levels are fractions of full scale, the back-light is
    BACKGROUND).

    kind "texture": RIM at grazing incidence rising to CORE at normal incidence as cos^`exponent` of the angle of
    incidence (the project's original look: `rim`, `core`). kind "physical": every sample ray is traced through
    the bubble as a refracting and reflecting ellipsoid of gas (`n_gas`) in water (`n_water`) with Fresnel
    terms: the external reflection, and the ray transmitted into the gas, refracted out at the far side (the
    internal reflection there is dropped: <= 2 % at the angles that reach it); each outgoing direction sees a
    back-light of angular radius `backlight_half_angle_rad` around the undeviated line of sight
    (`optics.backlight_radiance`). A wide back-light (diffuser, tens of degrees) gives a bright core inside a
    dark ring; a narrow (collimated) one gives a dark disc with a small bright spot. Rim and core come out of
    the optics."""
    kind: str = "texture"
    rim: float = 0.10
    core: float = 0.80
    exponent: float = 4.0
    backlight_half_angle_rad: float = math.radians(30.0)
    n_water: float = optics.N_WATER
    n_gas: float = optics.N_GAS

    def __post_init__(self):
        if self.kind not in ("texture", "physical"):
            raise InputError(f"shading kind {self.kind!r}: use 'texture' or 'physical'")
        if not (0 <= self.rim <= 1 and 0 <= self.core <= 1):
            raise InputError(f"shading rim {self.rim} / core {self.core}: give levels in 0..1 (full scale)")
        if not (0 < self.backlight_half_angle_rad <= math.pi / 2):
            raise InputError(f"back-light half angle {math.degrees(self.backlight_half_angle_rad):g} deg: "
                             "give 0 < angle <= 90 deg")

    def to_dict(self) -> dict:
        if self.kind == "texture":
            return {"kind": "texture", "rim": self.rim, "core": self.core, "exponent": self.exponent,
                    "background": BACKGROUND}
        return {"kind": "physical", "backlight_half_angle_deg": math.degrees(self.backlight_half_angle_rad),
                "n_water": self.n_water, "n_gas": self.n_gas, "background": BACKGROUND,
                "model": "Fresnel external reflection + refraction in and out of the gas ellipsoid against a "
                         "back-light of the given angular radius around the undeviated line of sight"}


# named appearances of real back-lit bubbles (docs/bubble-simulator.md)
SHADINGS = {
    "ring": Shading(),                                           # dark rim, core nearly as bright as the light
    "dark": Shading(rim=0.12 * BACKGROUND, core=0.27 * BACKGROUND, exponent=1.0),   # dark almost throughout
    "low-contrast": Shading(rim=0.62, core=0.82, exponent=2.0),  # turbid water / stray light: rim 69 % of bg
    "physical": Shading("physical", backlight_half_angle_rad=math.radians(20.0)),       # diffuser: bright core
    "physical-narrow": Shading("physical", backlight_half_angle_rad=math.radians(4.0)),  # collimated: dark disc
}


def shading_from(spec) -> Shading:
    """A `Shading` from itself, None (the default ring) or a name in SHADINGS."""
    if spec is None:
        return SHADINGS["ring"]
    if isinstance(spec, Shading):
        return spec
    if isinstance(spec, str) and spec in SHADINGS:
        return SHADINGS[spec]
    raise InputError(f"shading {spec!r}: use one of {', '.join(SHADINGS)} or a Shading")


@dataclasses.dataclass(frozen=True)
class Illumination:
    """Back-light unevenness and what the water holds, applied to the float image of every frame:
    `gradient` (relative change of the back-light across the image, linear along `gradient_angle_rad` from
    +u), `vignetting` (relative drop at the image corners, quadratic in the radius), `particles` per frame
    (dark Gaussian specks of `particle_sigma_px` sigma drawn uniformly in the image, independently per camera
    and frame: suspended matter out of the bubbles' depth, never a bubble), `particle_depth` (their darkest
    relative drop), drawn from `seed` and the frame index."""
    gradient: float = 0.0
    gradient_angle_rad: float = 0.0
    vignetting: float = 0.0
    particles: int = 0
    particle_sigma_px: tuple = (0.7, 1.8)
    particle_depth: float = 0.6
    seed: int = 0

    @property
    def active(self) -> bool:
        return bool(self.gradient or self.vignetting or self.particles)

    def to_dict(self) -> dict:
        return {"gradient": self.gradient, "gradient_angle_deg": math.degrees(self.gradient_angle_rad),
                "vignetting": self.vignetting, "particles_per_frame": self.particles,
                "particle_sigma_px": list(self.particle_sigma_px), "particle_depth": self.particle_depth}

    def field(self, W: int, H: int) -> np.ndarray:
        """The relative back-light field (H, W), 1 at the image centre."""
        v, u = np.mgrid[0:H, 0:W].astype(float)
        x = (u - (W - 1) / 2) / max(W - 1, 1)
        y = (v - (H - 1) / 2) / max(H - 1, 1)
        g = 1.0 + self.gradient * (x * math.cos(self.gradient_angle_rad) + y * math.sin(self.gradient_angle_rad))
        return g * (1.0 - self.vignetting * (x * x + y * y) / 0.5)

    def apply(self, img: np.ndarray, cam_index: int, frame: int, field: np.ndarray | None = None) -> np.ndarray:
        """`img` (float, full scale 1) under this illumination (the bubbles' light comes from the back-light:
        the whole image is scaled) with this frame's particles."""
        H, W = img.shape
        if self.gradient or self.vignetting:
            img = img * (self.field(W, H) if field is None else field)
        if self.particles:
            rng = np.random.default_rng([self.seed, 31, cam_index, frame])
            P = rng.uniform([0, 0], [W - 1, H - 1], size=(self.particles, 2))
            sig = rng.uniform(*self.particle_sigma_px, size=self.particles)
            dep = rng.uniform(0.3, 1.0, size=self.particles) * self.particle_depth
            img = img.copy()
            for (pu, pv), s, a in zip(P, sig, dep):     # a loop over specks (tens), each a small patch
                r = int(math.ceil(3 * s))
                u0, u1 = max(int(pu) - r, 0), min(int(pu) + r + 1, W)
                v0, v1 = max(int(pv) - r, 0), min(int(pv) + r + 1, H)
                vv, uu = np.mgrid[v0:v1, u0:u1]
                img[v0:v1, u0:u1] *= 1.0 - a * np.exp(-((uu - pu) ** 2 + (vv - pv) ** 2) / (2 * s * s))
        return img


# Jordt et al. 2015 Table 1 ground truth (mean volume, mean rise speed), for comparisons
PAPER_TABLE1 = {"bubbles": 300, "frames": 100, "plumes": 3, "mean_volume_m3": 42.62e-9, "mean_rise_m_s": 0.3594}
PAPER_TABLE1_FPS = 20.0
PAPER_TABLE1_DIAMETER = "lognormal:0.00419:0.15"   # median 4.19 mm, sigma 0.15 -> mean volume ~42.6 mm^3
PAPER_TABLE1_SOURCES = ((-0.035, 0.030), (0.0, -0.035), (0.035, 0.0))


@dataclasses.dataclass(frozen=True)
class BubbleSpec:
    """One bubble: equivalent diameter (m), plume, start centre (rig frame, m, at t = 0), rise speed (m/s), zig-zag
    amplitude (m) / frequency (Hz) / phase, mean aspect ratio (horizontal/vertical axis), tilt amplitude (rad),
    birth time (s; the bubble exists for t >= birth_s, -inf: always)."""
    id: int
    plume: int
    diameter_m: float
    start_m: np.ndarray
    rise_m_s: float
    zigzag_amp_m: float
    zigzag_hz: float
    phase: float
    heading: float
    aspect: float
    tilt_rad: float
    birth_s: float = -math.inf


# ------------------------------------------------------------------------------------------------ diameters
class DiameterSpecError(InputError):
    """A diameter distribution that cannot be used; the message names the value and the forms accepted."""


def parse_diameter_spec(spec, *, scale: float = 1.0, what: str = "diameter_m") -> tuple[str, float, float]:
    """(kind, p1, p2) in metres from a (min, max) tuple (uniform) or "uniform:MIN:MAX", "normal:MEAN:SD",
    "lognormal:MEDIAN:SIGMA" (SIGMA of ln d, dimensionless) or "MIN:MAX". Numbers are multiplied by `scale`
    (1e-3 for millimetres), except SIGMA."""
    forms = "(MIN, MAX), 'uniform:MIN:MAX', 'normal:MEAN:SD', 'lognormal:MEDIAN:SIGMA' or 'MIN:MAX'"
    if isinstance(spec, (tuple, list)):
        parts, kind = list(spec), "uniform"
        if len(parts) != 2:
            raise DiameterSpecError(f"{what} {spec!r}: give {forms}")
    elif isinstance(spec, str):
        parts = spec.strip().split(":")
        kind = "uniform"
        if parts and parts[0].strip().lower() in ("uniform", "normal", "lognormal"):
            kind = parts.pop(0).strip().lower()
        if len(parts) != 2:
            raise DiameterSpecError(f"{what} {spec!r}: give {forms}")
    else:
        raise DiameterSpecError(f"{what} {spec!r}: give {forms}")
    try:
        a, b = (float(x) for x in parts)
    except (TypeError, ValueError):
        raise DiameterSpecError(f"{what} {spec!r}: the two parameters must be numbers; give {forms}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise DiameterSpecError(f"{what} {spec!r}: parameters must be finite")
    lo_ok, hi_ok = D_MIN_M / scale, D_MAX_M / scale
    rng = f"{lo_ok:g}..{hi_ok:g}"
    if kind == "uniform":
        if not (lo_ok <= a <= b <= hi_ok):
            raise DiameterSpecError(f"{what} {spec!r}: uniform needs {rng} with MIN <= MAX")
        return kind, a * scale, b * scale
    if kind == "normal":
        if not (lo_ok <= a <= hi_ok) or not (0 <= b <= a):
            raise DiameterSpecError(f"{what} {spec!r}: normal needs MEAN in {rng} and 0 <= SD <= MEAN")
        return kind, a * scale, b * scale
    if not (lo_ok <= a <= hi_ok) or not (0 <= b <= 1.0):
        raise DiameterSpecError(f"{what} {spec!r}: lognormal needs MEDIAN in {rng} and 0 <= SIGMA <= 1 "
                                "(SIGMA is the standard deviation of ln d, no unit)")
    return kind, a * scale, b


def sample_diameters(spec, n: int, rng) -> np.ndarray:
    """`n` equivalent diameters (m) from a spec (see `parse_diameter_spec`); draws outside [0.2 mm, 20 mm] are
    drawn again (truncated distributions)."""
    kind, a, b = parse_diameter_spec(spec)
    out = np.empty(0)
    for _ in range(100):
        k = n - out.size
        if k <= 0:
            break
        if kind == "uniform":
            d = rng.uniform(a, b, size=k)
        elif kind == "normal":
            d = rng.normal(a, b, size=k)
        else:
            d = a * np.exp(rng.normal(0.0, b, size=k))
        out = np.r_[out, d[(d >= D_MIN_M) & (d <= D_MAX_M)]]
    if out.size < n:
        raise DiameterSpecError(f"diameter_m {spec!r}: almost no draws fall in 0.2..20 mm")
    return out[:n]


# ------------------------------------------------------------------------------------------------ scenes
def random_bubbles(n: int, *, plumes: int = 3, seed: int = 0, diameter_m=(0.002, 0.006), fps: float = 60.0,
                   frames: int = 20, z_range_m=(-0.09, 0.0)) -> list[BubbleSpec]:
    """`n` bubbles spread over `plumes` sources within 4 cm of the corridor axis; diameters from `diameter_m`
    ((min, max) uniform, or a spec string, see `parse_diameter_spec`); start heights uniform in `z_range_m` so
    that they stay in view for `frames` frames. Every bubble exists from t = 0."""
    rng = np.random.default_rng(seed)
    sources = rng.uniform(-0.04, 0.04, size=(plumes, 2))
    uniform = isinstance(diameter_m, (tuple, list))
    if uniform:
        parse_diameter_spec(diameter_m)
    else:
        diams = sample_diameters(diameter_m, n, np.random.default_rng([seed, 7]))
    out = []
    for i in range(n):
        p = i % plumes
        xy = sources[p] + rng.normal(scale=0.004, size=2)
        z = rng.uniform(*z_range_m)
        d = rng.uniform(*diameter_m) if uniform else diams[i]  # same draws as before for (min, max)
        out.append(BubbleSpec(i, p, float(d), np.array([xy[0], xy[1], z]), float(rng.uniform(0.18, 0.28)),
                              float(rng.uniform(0.5, 1.5) * d), float(rng.uniform(3.0, 6.0)),
                              float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0, np.pi)),
                              float(1.0 + 60.0 * d * rng.uniform(0.5, 1.0)), float(np.radians(rng.uniform(0, 6)))))
    return out


def paper_table1_bubbles(seed: int = 0, *, n: int = 300, frames: int = 100, fps: float = PAPER_TABLE1_FPS,
                         diameter_m=PAPER_TABLE1_DIAMETER, sources_m=PAPER_TABLE1_SOURCES,
                         rise_m_s=(0.3594, 0.03), source_z_m: float = -0.14, full_view_z_m: float = -0.075,
                         min_frames: int = 3, plume_sd_m: float = 0.003,
                         match_paper_means: bool | None = None) -> list[BubbleSpec]:
    """The Table 1 scene of Jordt et al. 2015: `n` bubbles in len(`sources_m`) plumes (x, y of each source, m),
    each released at height `source_z_m` (below every camera's view) at its birth time, rising at a normal
    (mean, sd) speed (m/s, truncated at mean +- 2.5 sd).

    Birth times are stratified per plume (one slot per bubble, uniform within its slot) over [0, t_last], with
    t_last such that even the slowest bubble is above `full_view_z_m` (the lowest height where a bubble is
    fully inside every view of the flat-port rigs, m) at frame `frames - min_frames`, so every bubble can be
    seen whole for at least `min_frames` frames (checked from the renders: `frames_visible_all` in the truth).
    `match_paper_means`: scale the drawn diameters and speeds so that the scene's mean volume and mean rise
    speed are exactly the paper's ground truth (42.62 mm^3, 35.94 cm/s); the distributions keep their shapes.
    None (default): only the quantities left at their defaults (the paper's) are matched; a `diameter_m` or
    `rise_m_s` mean of your own is used as drawn.
    """
    if n < 0 or frames < 1 or fps <= 0 or not sources_m:
        raise InputError("paper_table1_bubbles: n >= 0, frames >= 1, fps > 0 and at least one source please")
    rng = np.random.default_rng([seed, 9, 2015])
    P = len(sources_m)
    diams = sample_diameters(diameter_m, n, rng)
    mean, sd = rise_m_s
    v = np.clip(rng.normal(mean, sd, size=n), mean - 2.5 * sd, mean + 2.5 * sd)
    match_d = (diameter_m == PAPER_TABLE1_DIAMETER) if match_paper_means is None else match_paper_means
    match_v = (mean == PAPER_TABLE1["mean_rise_m_s"]) if match_paper_means is None else match_paper_means
    if match_d and n:
        diams = diams * (PAPER_TABLE1["mean_volume_m3"] / np.mean(np.pi / 6 * diams ** 3)) ** (1 / 3)
    if match_v and n:
        v = v * PAPER_TABLE1["mean_rise_m_s"] / v.mean()
    if np.any(v <= 0):
        raise InputError(f"paper_table1_bubbles: rise_m_s {rise_m_s} gives non-positive speeds")
    t_last = (frames - min_frames) / fps - (full_view_z_m - source_z_m) / (v.min() if n else mean)
    if t_last < 0:
        raise InputError(f"paper_table1_bubbles: {frames} frames at {fps:g} Hz are too short for a bubble to "
                         f"rise from {source_z_m} m into full view; use more frames or a lower fps")
    plume = np.arange(n) % P
    birth = np.empty(n)
    for p in range(P):
        idx = np.flatnonzero(plume == p)
        k = idx.size
        birth[idx] = t_last * (np.arange(k) + rng.uniform(0, 1, size=k)) / max(k, 1)
    out = []
    for i in range(n):
        d = float(diams[i])
        xy = np.asarray(sources_m[plume[i]], float) + rng.normal(scale=plume_sd_m, size=2)
        z0 = source_z_m - v[i] * birth[i]            # where the path would be at t = 0
        out.append(BubbleSpec(i, int(plume[i]), d, np.array([xy[0], xy[1], z0]), float(v[i]),
                              float(rng.uniform(0.3, 1.0) * d), float(rng.uniform(3.0, 6.0)),
                              float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0, np.pi)),
                              float(1.0 + 60.0 * d * rng.uniform(0.5, 1.0)), float(np.radians(rng.uniform(0, 6))),
                              float(birth[i])))
    return out


def _rot(axis, angle):
    kx, ky, kz = (float(a) for a in axis)
    nrm = math.sqrt(kx * kx + ky * ky + kz * kz)
    kx, ky, kz = kx / nrm, ky / nrm, kz / nrm
    K = np.array([[0, -kz, ky], [kz, 0, -kx], [-ky, kx, 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def bubble_state(b: BubbleSpec, t: float) -> dict:
    """Ground truth of bubble `b` at time `t` (s): centre (m), semi-axes (m, the third is the symmetry axis),
    rig_from_bubble rotation, volume (m^3), equivalent diameter (m), born (t >= birth). Volume is constant; the
    vertical speed is exactly `rise_m_s` (the zig-zag is horizontal)."""
    w = 2 * math.pi * b.zigzag_hz
    ch, sh = math.cos(b.heading), math.sin(b.heading)
    zz = b.zigzag_amp_m * math.sin(w * t + b.phase)
    c = b.start_m + np.array([ch * zz, sh * zz, b.rise_m_s * t])
    r = b.diameter_m / 2
    ar = b.aspect * (1 + 0.15 * math.sin(2 * w * t + b.phase))  # axes oscillate at twice the zig-zag frequency
    a_h = r * ar ** (1 / 3)
    a_v = r * ar ** (-2 / 3)
    # tilt about the horizontal axis z x h (1e-12: never a zero axis)
    R = _rot((-sh + 1e-12, ch + 1e-12, 1e-12), b.tilt_rad * math.cos(w * t + b.phase))
    return {"id": b.id, "plume": b.plume, "centre_m": c, "semi_axes_m": np.array([a_h, a_h, a_v]),
            "rig_from_bubble": R, "volume_m3": 4 / 3 * math.pi * a_h * a_h * a_v,
            "equivalent_diameter_m": b.diameter_m, "born": bool(t >= b.birth_s)}


# ------------------------------------------------------------------------------------------------ rendering
def _hits(o, d, st):
    """Ray (o + t d) / ellipsoid intersection: (t of the first hit or inf (N,), |cos incidence| (N,))."""
    R, ax, c = st["rig_from_bubble"], st["semi_axes_m"], st["centre_m"]
    p = ((o - c) @ R) / ax
    q = (d @ R) / ax
    A = np.einsum("ij,ij->i", q, q)
    B = 2 * np.einsum("ij,ij->i", p, q)
    C = np.einsum("ij,ij->i", p, p) - 1
    disc = B * B - 4 * A * C
    ok = disc > 0
    t = np.full(len(o), np.inf)
    with np.errstate(invalid="ignore"):
        t1 = (-B - np.sqrt(np.where(ok, disc, 0))) / (2 * A)
    ok &= t1 > 0
    t[ok] = t1[ok]
    n = (p + t1[:, None] * q) / ax
    n = n @ R.T
    with np.errstate(invalid="ignore"):
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-300
    cosi = np.abs(np.einsum("ij,ij->i", n, d))
    return t, np.where(ok, cosi, 0.0)


def _normals(X, st):
    """Outward unit normals (N,3, rig frame) of the ellipsoid `st` at surface points X (N,3)."""
    R, ax, c = st["rig_from_bubble"], st["semi_axes_m"], st["centre_m"]
    g = (((X - c) @ R) / (ax * ax)) @ R.T
    return g / (np.linalg.norm(g, axis=1, keepdims=True) + 1e-300)


def _exit_distance(X, d, st):
    """Distance along unit rays d from points X inside (or on) the ellipsoid to its far surface (N,)."""
    R, ax, c = st["rig_from_bubble"], st["semi_axes_m"], st["centre_m"]
    p = ((X - c) @ R) / ax
    q = (d @ R) / ax
    A = np.einsum("ij,ij->i", q, q)
    B = 2 * np.einsum("ij,ij->i", p, q)
    C = np.minimum(np.einsum("ij,ij->i", p, p) - 1, 0.0)   # on the surface or inside
    return (-B + np.sqrt(np.maximum(B * B - 4 * A * C, 0.0))) / (2 * A)


def _shade_physical(o, d, t, st, sh: Shading) -> np.ndarray:
    """Relative radiance (0..1 of the back-light) of rays (o, d) that hit ellipsoid `st` at distance t: Fresnel
    reflection at the entry point + the ray refracted into the gas and out at the far side, each outgoing
    direction weighted by the back-light seen along it (`optics.backlight_radiance` around d)."""
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    X1 = o + t[:, None] * d
    n1 = _normals(X1, st)
    cos1 = np.clip(-np.einsum("ij,ij->i", d, n1), 0.0, 1.0)
    R1, _ = optics.fresnel_reflectance(cos1, sh.n_water, sh.n_gas)
    a = sh.backlight_half_angle_rad
    r = optics.reflect(d, n1)
    out = R1 * optics.backlight_radiance(np.einsum("ij,ij->i", r, d), a)
    tr = R1 < 1.0                                   # not totally reflected: the ray enters the gas
    if np.any(tr):
        dt = optics.refract(d[tr], n1[tr], sh.n_water / sh.n_gas)
        X2 = X1[tr] + _exit_distance(X1[tr], dt, st)[:, None] * dt
        n2 = _normals(X2, st)
        cos2 = np.clip(np.einsum("ij,ij->i", dt, n2), 0.0, 1.0)
        R2, _ = optics.fresnel_reflectance(cos2, sh.n_gas, sh.n_water)
        e = optics.refract(dt, -n2, sh.n_gas / sh.n_water)
        ok = np.all(np.isfinite(e), axis=1)
        L = np.where(ok, optics.backlight_radiance(np.einsum("ij,ij->i", np.nan_to_num(e), d[tr]), a), 0.0)
        out[tr] += (1.0 - R1[tr]) * (1.0 - R2) * L
    return out


def _shade(o, d, t, cosi, st, sh: Shading) -> np.ndarray:
    """Image level (full scale 1) of hit rays."""
    if sh.kind == "texture":
        return sh.rim + (sh.core - sh.rim) * cosi ** sh.exponent
    return BACKGROUND * _shade_physical(o, d, t, st, sh)


_CUBE = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T


def _project_boxes(rig, cam, states, margin_px, W, H):
    """Per state, the clipped pixel box (u0, v0, u1, v1) around the projection of the bubble's bounding cube,
    or None (not in the image, or not projectable). Corners off the imager are kept (check_image=False)."""
    if not states:
        return []
    rmax = np.array([float(np.max(st["semi_axes_m"])) for st in states])
    C = np.array([st["centre_m"] for st in states])
    corners = (C[:, None, :] + rmax[:, None, None] * _CUBE[None]).reshape(-1, 3)
    P = poses.transform(rig.camera_from_rig(cam), corners)
    px, _ = rig.cameras[cam].project_valid(P, check_image=False)
    px = px.reshape(len(states), 8, 2)
    out = []
    for q in px:
        if not np.all(np.isfinite(q)):
            out.append(None)
            continue
        u0, v0 = np.floor(q.min(0)).astype(int) - margin_px
        u1, v1 = np.ceil(q.max(0)).astype(int) + margin_px
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W - 1), min(v1, H - 1)
        out.append((int(u0), int(v0), int(u1), int(v1)) if (u1 >= u0 and v1 >= v0) else None)
    return out


def _render_float(rig, cam, states, *, supersample=2, margin_px=3, cache: RayCache | None = None,
                  want_info=False, want_layers=False, shading: Shading | None = None):
    """Float image (H, W) of `states` (only born ones) and, with `want_info`, per bubble id the silhouette
    (area_px, centroid_px, bbox_px, touches_border) and the overlapping pairs [[id_a, id_b], ...] (a sample ray
    hitting both). Also the per-bubble layers {id: (v0, u0, delta image patch)} for the defocus blur."""
    cm = rig.cameras[cam]
    W, H = cm.width, cm.height
    s = supersample
    ss = s * s
    img = np.full((H, W), BACKGROUND)
    live = [st for st in states if st.get("born", True)]
    boxes = _project_boxes(rig, cam, live, margin_px, W, H)
    info = {"silhouettes": {}, "overlaps": []}
    layers = {}
    todo = [(st, bx) for st, bx in zip(live, boxes) if bx is not None]
    if not todo:
        return img, info, layers
    # work inside the bounding rectangle of the boxes (same row-major pixel order as over the whole image)
    bu0 = min(b[0] for _, b in todo)
    bv0 = min(b[1] for _, b in todo)
    bu1 = max(b[2] for _, b in todo)
    bv1 = max(b[3] for _, b in todo)
    mask = np.zeros((bv1 - bv0 + 1, bu1 - bu0 + 1), bool)
    for _, (u0, v0, u1, v1) in todo:
        mask[v0 - bv0:v1 - bv0 + 1, u0 - bu0:u1 - bu0 + 1] = True
    vv, uu = np.nonzero(mask)
    pix_index = np.full(mask.shape, -1, np.int64)
    pix_index[vv, uu] = np.arange(vv.size)
    vv = vv + bv0
    uu = uu + bu0
    if cache is None:
        du, dv = subpixel_offsets(s)
        pu = (uu[:, None] + du[None, :]).ravel()
        pv = (vv[:, None] + dv[None, :]).ravel()
        o, d = rig.backproject(cam, np.c_[pu, pv])
    else:
        if cache.s != s:
            raise InputError(f"ray cache supersample {cache.s} != {s}")
        o, d = cache.rays(uu, vv)
    tbest = np.full(len(o), np.inf)
    owner = np.full(len(o), -1, np.int64)
    val = np.full(len(o), BACKGROUND)
    hit_lists = []
    kk = np.arange(ss)
    du, dv = subpixel_offsets(s)
    for j, (st, (u0, v0, u1, v1)) in enumerate(todo):
        pidx = pix_index[v0 - bv0:v1 - bv0 + 1, u0 - bu0:u1 - bu0 + 1].ravel()
        sel = (pidx[:, None] * ss + kk[None, :]).ravel()
        t, cosi = _hits(o[sel], d[sel], st)
        hit = np.isfinite(t)
        closer = t < tbest[sel]
        idx = sel[closer]
        tbest[idx] = t[closer]
        owner[idx] = j
        if shading is None or (shading.kind == "texture" and shading == SHADINGS["ring"]):
            val[idx] = RIM + (CORE - RIM) * cosi[closer] ** 4
        elif idx.size:
            val[idx] = _shade(o[idx], d[idx], t[closer], cosi[closer], st, shading)
        if want_info:
            hs = sel[hit]
            hit_lists.append(hs)
            if hs.size:
                p = hs // ss
                k = hs % ss
                u = uu[p] + du[k]
                v = vv[p] + dv[k]
                pu_i, pv_i = uu[p], vv[p]
                info["silhouettes"][st["id"]] = {
                    "area_px": hs.size / ss, "centroid_px": [float(u.mean()), float(v.mean())],
                    "bbox_px": [int(pu_i.min()), int(pv_i.min()), int(pu_i.max()), int(pv_i.max())],
                    "touches_border": bool(pu_i.min() == 0 or pv_i.min() == 0 or pu_i.max() == W - 1
                                           or pv_i.max() == H - 1)}
    val[~np.isfinite(o[:, 0])] = 0.0
    img[vv, uu] = val.reshape(-1, ss).mean(1)
    if want_info:  # the unoccluded part of each silhouette (samples where the bubble is the nearest hit)
        for j, hs in enumerate(hit_lists):
            if hs.size:
                info["silhouettes"][todo[j][0]["id"]]["visible_area_px"] = float((owner[hs] == j).sum() / ss)
    if want_info and len(hit_lists) > 1:
        import scipy.sparse as sp

        rows = np.concatenate(hit_lists)
        cols = np.concatenate([np.full(h.size, j) for j, h in enumerate(hit_lists)])
        if rows.size:
            M = sp.csr_matrix((np.ones(rows.size, np.int32), (rows, cols)), shape=(len(o), len(todo)))
            C = (M.T @ M).tocoo()
            pairs = sorted({(min(todo[a][0]["id"], todo[b][0]["id"]), max(todo[a][0]["id"], todo[b][0]["id"]))
                            for a, b in zip(C.row, C.col) if a < b})
            info["overlaps"] = [list(p) for p in pairs]
    if not want_layers:
        return img, info, layers
    # layers: bubble j's contribution (its pixels' value minus background, per pixel mean over samples)
    own = owner.reshape(-1, ss)
    dval = (val - BACKGROUND).reshape(-1, ss)
    for j, (st, (u0, v0, u1, v1)) in enumerate(todo):
        pidx = pix_index[v0 - bv0:v1 - bv0 + 1, u0 - bu0:u1 - bu0 + 1]
        mine = (own[pidx.ravel()] == j)
        patch = np.where(mine, dval[pidx.ravel()], 0.0).mean(1).reshape(pidx.shape)
        layers[st["id"]] = (v0, u0, patch)
    return img, info, layers


@dataclasses.dataclass(frozen=True)
class Blur:
    """Blur settings. Motion: `exposure_s` (s, centred on the frame time), rendered at `samples` sub-times
    (None: enough that a bubble moves <= 0.5 px between them) and averaged. Defocus: thin lens focused at
    `focus_m` (distance from the camera centre, m) with entrance pupil `aperture_m` (m): blur circle
    c = f_px * A * |1/S_f - 1/S| pixels (`optics.blur_circle_px`) for a bubble at distance S, applied per bubble
    as a pillbox."""
    exposure_s: float = 0.0
    samples: int | None = None
    focus_m: float | None = None
    aperture_m: float | None = None

    @property
    def defocus(self) -> bool:
        return self.focus_m is not None and self.aperture_m is not None and self.aperture_m > 0

    def to_dict(self) -> dict:
        return {"exposure_s": self.exposure_s, "motion_samples": self.samples, "focus_m": self.focus_m,
                "aperture_m": self.aperture_m,
                "defocus_model": "thin lens, circle of confusion c_px = f_px*A*|S-S_f|/(S*S_f), pillbox per bubble "
                                 "layer at the distance S of its centre" if self.defocus else None,
                "motion_model": "mean of renders at sub-times across the exposure (centred on the frame time)"
                                if self.exposure_s > 0 else None}


def circle_of_confusion_px(rig, cam: str, centres_m: np.ndarray, focus_m: float, aperture_m: float) -> np.ndarray:
    """Thin-lens blur-circle diameters (px, `optics.blur_circle_px`) of points (N,3, rig frame) focused at
    `focus_m` with pupil `aperture_m`; the distance is the Euclidean one from the camera centre (housing
    refraction ignored)."""
    S = np.linalg.norm(np.asarray(centres_m, float).reshape(-1, 3) - rig.rig_from_camera[cam][:3, 3], axis=1)
    return optics.blur_circle_px(optics.focal_px(rig.cameras[cam].lens), aperture_m, focus_m, S)


def _apply_defocus(img, layers, coc_by_id):
    """Replace each bubble's layer by its pillbox-blurred copy (uniform background: its blur is itself)."""
    import cv2

    H, W = img.shape
    for bid, (v0, u0, patch) in layers.items():
        c = coc_by_id.get(bid, 0.0)
        if c < 1.0:
            continue
        k = optics.disc_kernel(c)
        r = k.shape[0] // 2
        P = np.pad(patch, r)
        B = cv2.filter2D(P, -1, k[::-1, ::-1], borderType=cv2.BORDER_CONSTANT)
        # remove the sharp layer, add the blurred one (clipped to the image)
        h, w = patch.shape
        img[v0:v0 + h, u0:u0 + w] -= patch
        a0, b0 = v0 - r, u0 - r
        ya, xa = max(a0, 0), max(b0, 0)
        yb, xb = min(a0 + B.shape[0], H), min(b0 + B.shape[1], W)
        img[ya:yb, xa:xb] += B[ya - a0:yb - a0, xa - b0:xb - b0]
    return img


def _motion_samples(rig, cam, blur: Blur, t: float, bubbles) -> int:
    """Sub-exposure renders: `blur.samples`, or enough that no bubble moves more than 0.5 px between two."""
    if blur.exposure_s <= 0:
        return 1
    if blur.samples:
        return int(blur.samples)
    # fastest image motion of any bubble over the exposure (projected centres), 0.5 px between sub-renders
    sts = [bubble_state(b, t) for b in bubbles]
    sts2 = [bubble_state(b, t + blur.exposure_s) for b in bubbles]
    a = np.array([s["centre_m"] for s in sts]).reshape(-1, 3)
    b = np.array([s["centre_m"] for s in sts2]).reshape(-1, 3)
    pa = rig.cameras[cam].project_valid(poses.transform(rig.camera_from_rig(cam), a), check_image=False)[0]
    pb = rig.cameras[cam].project_valid(poses.transform(rig.camera_from_rig(cam), b), check_image=False)[0]
    dist = np.linalg.norm(pa - pb, axis=1)
    dist = dist[np.isfinite(dist)]
    m = float(dist.max()) if dist.size else 0.0
    return int(min(max(1, math.ceil(m / 0.5)), 64))


def _quantize(img, noise, rng):
    if noise > 0:
        rng = rng or np.random.default_rng()
        img = img + rng.normal(scale=noise / 255.0, size=img.shape)
    return np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)


def render(rig, cam: str, states: list[dict], *, supersample: int = 2, noise: float = 0.0, rng=None,
           margin_px: int = 3, cache: RayCache | None = None, shading: Shading | str | None = None) -> np.ndarray:
    """A back-lit 8-bit image of `states` seen by camera `cam` of `rig` (supersample x supersample rays/px).

    Shading: RIM at grazing incidence rising to CORE at normal incidence (cos^4 of the angle of incidence).
    States with born == False are not drawn. `cache`: a `RayCache` of this camera (same images, faster).
    `shading`: a `Shading` or a name in SHADINGS (default "ring", the shading above)."""
    img, _, _ = _render_float(rig, cam, states, supersample=supersample, margin_px=margin_px, cache=cache,
                              shading=shading_from(shading))
    return _quantize(img, noise, rng)


def render_frame(rig, cam: str, bubbles: list[BubbleSpec], t: float, *, supersample: int = 2, noise: float = 0.0,
                 rng=None, blur: Blur = Blur(), cache: RayCache | None = None, margin_px: int = 3,
                 states: list[dict] | None = None, quantize: bool = True, shading: Shading | str | None = None,
                 illumination: Illumination | None = None, cam_index: int = 0, frame: int = 0):
    """8-bit image of `bubbles` at time `t` (s) in camera `cam`, with blur, and the silhouette info at `t`
    (sharp, see `_render_float`). Returns (image, info). `quantize=False`: the float image (full scale 1.0)
    before noise and quantization. `shading`: `Shading` or a name in SHADINGS; `illumination`: back-light
    unevenness and particles (`Illumination`, drawn for camera number `cam_index` and frame `frame`)."""
    shading = shading_from(shading)
    n_mb = _motion_samples(rig, cam, blur, t, bubbles)
    blur_margin = margin_px
    acc = None
    info = None
    for k in range(n_mb):
        tk = t if n_mb == 1 else t + ((k + 0.5) / n_mb - 0.5) * blur.exposure_s
        sts = states if (n_mb == 1 and states is not None) else [bubble_state(b, tk) for b in bubbles]
        img, inf, layers = _render_float(rig, cam, sts, supersample=supersample, margin_px=blur_margin,
                                         cache=cache, want_info=(n_mb == 1), want_layers=blur.defocus,
                                         shading=shading)
        if blur.defocus and layers:
            C = np.array([s["centre_m"] for s in sts])
            coc = circle_of_confusion_px(rig, cam, C, blur.focus_m, blur.aperture_m)
            img = _apply_defocus(img, layers, {s["id"]: float(c) for s, c in zip(sts, coc)})
        if n_mb == 1:
            acc, info = img, inf
        else:  # sum the deviations from the back-light: the background stays exactly BACKGROUND
            acc = img - BACKGROUND if acc is None else acc + (img - BACKGROUND)
    if n_mb > 1:
        acc = acc / n_mb + BACKGROUND
    if info is None:
        _, info, _ = _render_float(rig, cam, [bubble_state(b, t) for b in bubbles], supersample=supersample,
                                   margin_px=margin_px, cache=cache, want_info=True)
    info["motion_samples"] = n_mb
    if illumination is not None and illumination.active:
        acc = illumination.apply(acc, cam_index, frame)
    return (_quantize(acc, noise, rng) if quantize else acc), info


# ------------------------------------------------------------------------------------------------ sequences
@dataclasses.dataclass(frozen=True)
class SequenceOptions:
    """How a bubble sequence is simulated and written: `frames` at `fps` (Hz) of `cameras`, s x s rays per pixel
    (`supersample`), Gaussian read noise `noise` (8-bit DN) drawn from `seed`; `blur` (motion/defocus, `Blur`);
    `ray_cache`: reuse exact rays across frames (bit-identical images, `cache_bytes` for all cameras together).
    `shading` (`Shading` or a name in SHADINGS) and `illumination` (`Illumination`: uneven back-light,
    particles) set the bubbles' appearance. `rig_name`, `scene`, `scene_meta` are recorded in the truth. `progress`: called with each frame index
    written. `overwrite`: replace a session in `out`; `durable`: fsync every file."""
    frames: int
    fps: float = 60.0
    cameras: tuple = ("cam0", "cam1")
    supersample: int = 2
    noise: float = 1.0
    seed: int = 0
    blur: Blur | None = None
    ray_cache: bool = True
    cache_bytes: int = 1 << 30
    rig_name: str = ""
    scene: str = ""
    scene_meta: dict | None = None
    progress: Callable[[int], None] | None = None
    overwrite: bool = False
    durable: bool = False
    shading: object = None            # Shading or a name in SHADINGS (None: "ring")
    illumination: Illumination | None = None


def simulate_sequence(rig, out, bubbles: list[BubbleSpec], options: SequenceOptions | None = None, **fields):
    """Write a session (`sessions.SimulatedSession`) of `bubbles` seen by the rig's cameras and the ground
    truth in out/ground_truth/bubbles.json (per bubble and frame; docs/bubble-simulator.md). Returns the
    ground-truth document. `options` (`SequenceOptions`); keyword `fields` replace single options
    (`simulate_sequence(rig, out, bubbles, frames=8, fps=20.0)`)."""
    op = with_options(options, SequenceOptions, fields)
    frames, fps, supersample, noise, ray_cache = op.frames, op.fps, op.supersample, op.noise, op.ray_cache
    cameras = tuple(op.cameras)
    unknown = [c for c in cameras if c not in rig.cameras]
    if unknown:
        raise InputError(f"cameras {unknown} not in the rig (it has {', '.join(rig.names)})")
    blur = op.blur or Blur()
    rng = np.random.default_rng(op.seed + 1)
    infos = [CameraInfo(c, rig.cameras[c].width, rig.cameras[c].height) for c in cameras]
    caches = {c: RayCache(rig, c, supersample, max_bytes=op.cache_bytes // max(len(cameras), 1))
              for c in cameras} if ray_cache else {c: None for c in cameras}
    truth = {"format": "bubblebox-bubble-truth", "version": 2, "rig": op.rig_name, "fps": fps, "frames": frames,
             "frame": "rig", "units": "m, s", "cameras": list(cameras), "scene": op.scene,
             "world_from_rig": np.eye(4).tolist(),   # the virtual tank's rig frame is the world (+z up)
             "world_from_camera": {c: rig.rig_from_camera[c].tolist() for c in cameras},
             "scene_meta": op.scene_meta or {}, "supersample": supersample, "noise_dn": noise,
             "blur": blur.to_dict(), "shading": shading_from(op.shading).to_dict(),
             "illumination": op.illumination.to_dict() if op.illumination is not None else None,
             "rise_speed_definition": "mean vertical speed dz/dt of the centre (exact: z is linear in t)",
             "visibility_definition": "a silhouette (every supersample ray that hits the ellipsoid, occluded or "
                                      "not) is in_view if it covers any pixel, fully visible if none of its pixels "
                                      "is in the first/last row/column",
             "bubbles": [], "per_frame": []}
    meta = {"fps": fps, "rig": op.rig_name, "bubbles": len(bubbles), "scene": op.scene, "blur": blur.to_dict(),
            "supersample": supersample, "noise_dn": noise}
    with SimulatedSession(out, infos, source="bubble-simulator", medium="water", meta=meta,
                          overwrite=op.overwrite, durable=op.durable) as w:
        _render_sequence(rig, w, bubbles, truth, op, cameras, blur, caches, rng)
        w.write_truth("bubbles.json", truth, indent=None)
    return truth


def _render_sequence(rig, w: SimulatedSession, bubbles, truth: dict, op: SequenceOptions, cameras, blur, caches,
                     rng) -> None:
    """Render and write every frame; fill `truth` (per frame, per bubble, summary, ray-cache counters)."""
    frames, fps, supersample, noise = op.frames, op.fps, op.supersample, op.noise
    fully = {b.id: {c: [] for c in cameras} for b in bubbles}
    inview = {b.id: {c: [] for c in cameras} for b in bubbles}
    for f in range(frames):
        t = f / fps
        states = [bubble_state(b, t) for b in bubbles]
        frame_info = {}
        for ci, c in enumerate(cameras):
            img, inf = render_frame(rig, c, bubbles, t, supersample=supersample, noise=noise, rng=rng,
                                    blur=blur, cache=caches[c], states=states, shading=op.shading,
                                    illumination=op.illumination, cam_index=ci, frame=f)
            frame_info[c] = inf
            w.write_frame(c, f, img, timestamp_s=t)
        rows = []
        for s in states:
            sil = {c: frame_info[c]["silhouettes"].get(s["id"]) for c in cameras}
            iv = {c: sil[c] is not None for c in cameras}
            fv = {c: sil[c] is not None and not sil[c]["touches_border"] for c in cameras}
            for c in cameras:
                if iv[c]:
                    inview[s["id"]][c].append(f)
                if fv[c]:
                    fully[s["id"]][c].append(f)
            row = {"id": s["id"], "centre_m": s["centre_m"].tolist(), "semi_axes_m": s["semi_axes_m"].tolist(),
                   "rig_from_bubble": s["rig_from_bubble"].tolist(), "born": s["born"], "in_view": iv,
                   "fully_visible": fv}
            if any(iv.values()):
                row["silhouette"] = {c: {k: v for k, v in sil[c].items()} for c in cameras if sil[c]}
            rows.append(row)
        truth["per_frame"].append({"frame": f, "t_s": t, "bubbles": rows,
                                   "overlaps": {c: frame_info[c]["overlaps"] for c in cameras},
                                   "motion_samples": {c: frame_info[c]["motion_samples"] for c in cameras}})
        if op.progress:
            op.progress(f)
    overlapped = {b.id: set() for b in bubbles}     # frames where the bubble overlaps another in some camera
    for pf in truth["per_frame"]:
        for c in cameras:
            for i, j in pf["overlaps"][c]:
                overlapped[i].add(pf["frame"])
                overlapped[j].add(pf["frame"])
    for b in bubbles:
        st = bubble_state(b, 0.0)
        all_cams = sorted(set.intersection(*(set(fully[b.id][c]) for c in cameras))) if cameras else []
        isolated = [f for f in all_cams if f not in overlapped[b.id]]
        birth_frame = 0 if not math.isfinite(b.birth_s) else max(0, math.ceil(b.birth_s * fps - 1e-9))
        truth["bubbles"].append({"id": b.id, "plume": b.plume, "equivalent_diameter_m": b.diameter_m,
                                 "volume_m3": st["volume_m3"], "rise_speed_m_s": b.rise_m_s,
                                 "zigzag_amplitude_m": b.zigzag_amp_m, "zigzag_hz": b.zigzag_hz,
                                 "birth_s": b.birth_s if math.isfinite(b.birth_s) else None,
                                 "birth_frame": birth_frame, "frames_in_view": inview[b.id],
                                 "frames_fully_visible": fully[b.id], "frames_visible_all": all_cams,
                                 "frames_isolated_all": isolated})
    truth["summary"] = truth_summary(truth)
    truth["ray_cache"] = {c: {"tiles": caches[c].stored, "tile_misses": caches[c].misses,
                              "bytes": caches[c].bytes} for c in cameras} if op.ray_cache else None


def truth_summary(truth: dict) -> dict:
    """Counts from a truth document: bubbles, mean volume / rise speed, min frames fully visible in all
    cameras, and how often a fully visible silhouette overlaps another (per camera)."""
    bs = truth["bubbles"]
    cams = truth.get("cameras", [])
    out = {"bubbles": len(bs)}
    if bs:
        out["mean_volume_m3"] = float(np.mean([b["volume_m3"] for b in bs]))
        out["total_volume_m3"] = float(np.sum([b["volume_m3"] for b in bs]))
        out["mean_rise_speed_m_s"] = float(np.mean([b["rise_speed_m_s"] for b in bs]))
        out["min_frames_visible_all"] = int(min(len(b["frames_visible_all"]) for b in bs))
        if all("frames_isolated_all" in b for b in bs):
            iso = np.array([len(b["frames_isolated_all"]) for b in bs])
            out["bubbles_isolated_3_frames"] = int((iso >= 3).sum())
            out["bubbles_never_isolated"] = int((iso == 0).sum())
    ov = {}
    for c in cams:
        n_vis = n_ov = 0
        bub_ov = set()
        for pf in truth["per_frame"]:
            o = {i for p in pf["overlaps"][c] for i in p}
            for r in pf["bubbles"]:
                if r["fully_visible"][c]:
                    n_vis += 1
                    if r["id"] in o:
                        n_ov += 1
                        bub_ov.add(r["id"])
        ov[c] = {"fully_visible_silhouettes": n_vis, "overlapping": n_ov,
                 "overlap_fraction": n_ov / n_vis if n_vis else 0.0, "bubbles_ever_overlapping": len(bub_ov)}
    out["overlaps"] = ov
    return out
