"""Refractive index of fresh and sea water from temperature, salinity, pressure (depth) and wavelength.

Units: temperature in °C (named `_c`), practical salinity in PSU, sea pressure in decibar (gauge pressure,
0 at the surface; 1 dbar = 10 kPa, named `_dbar`), depth in metres, wavelength in metres (vacuum).
Indices are relative to air (as the source data of both equations are), i.e. in the convention where the
air inside a housing has n = 1 — the convention calibmar and our housing models use.

Equations
---------
- Quan, X. and Fry, E. S. (1995), "Empirical equation for the index of refraction of seawater",
  Applied Optics 34(18), 3477-3480. A 10-term fit to the Austin & Halikas (1976) data at atmospheric
  pressure, valid for 0-30 °C, 0-35 PSU, 400-700 nm:
      n = n0 + (n1 + n2 T + n3 T²) S + n4 T² + (n5 + n6 S + n7 T)/λ + n8/λ² + n9/λ³   (λ in nm)
  n0 = 1.31405, n1 = 1.779e-4, n2 = -1.05e-6, n3 = 1.6e-8, n4 = -2.02e-6,
  n5 = 15.868, n6 = 0.01155, n7 = -0.00423, n8 = -4382, n9 = 1.1455e6.
- Millard, R. C. and Seaver, G. (1990), "An index of refraction algorithm for seawater over temperature,
  pressure, salinity, density, and wavelength", Deep-Sea Research 37(12), 1909-1926. A 27-term algorithm
  N = N_I(T, λ) + N_II(T, λ, S) + N_III(p, T, λ) + N_IV(S, p, T) (λ in µm, p in dbar), valid for 0-30 °C,
  0-40 PSU, 500-700 nm, 0-11000 dbar; accuracy 0.4 ppm (pure water, 1 atm) to 80 ppm (high pressure).
  Its Table 2 (λ = 589.26 nm) gives the check values used in the tests.
- Pressure <-> depth: Fofonoff, N. P. and Millard, R. C. (1983), "Algorithms for computation of
  fundamental properties of seawater", UNESCO Technical Papers in Marine Science 44 (the Saunders &
  Fofonoff 1976 formula refitted to EOS-80; check value 9712.653 m at 10000 dbar, 30° latitude).

Temperatures: the equations were fitted on IPTS-68; the difference to ITS-90 changes n by < 1e-6 here.
Quan & Fry was fitted up to 35 PSU; we accept up to 40 PSU (it is linear in S and agrees with Millard &
Seaver's Table 2 at 40 PSU to 2.5e-5, see tests).

`seawater_index` (the default everywhere) = Quan & Fry at the surface + the Millard & Seaver pressure terms
N_III + N_IV, i.e. n(T, S, p, λ) = QF(T, S, λ) + MS(T, S, p, λ) - MS(T, S, 0, λ).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from bubblebox_core.errors import InputError

# Quan & Fry (1995), λ in nm
_QF = dict(n0=1.31405, n1=1.779e-4, n2=-1.05e-6, n3=1.6e-8, n4=-2.02e-6, n5=15.868, n6=0.01155,
           n7=-0.00423, n8=-4382.0, n9=1.1455e6)

# Millard & Seaver (1990) Table 1, λ in µm, T in °C, S in PSU, p in dbar. Reproductions of the scanned
# table differ in the zero counts of a few coefficients (T3L, T4, P1, PT); this set reproduces the paper's
# Table 2 check values to 0.6 ppm (tests/test_water.py) — with T3L = -1.705881e-10 the error is 14 ppm.
_MS_I = dict(A0=1.3280657, L2=-4.5536802e-3, LM2=2.5471707e-3, LM4=7.501966e-6, LM6=2.802632e-6,
             T1=-5.2883907e-6, T2=-3.0738272e-6, T3=3.0124687e-8, T4=-2.0883178e-10, TL=1.0508621e-5,
             T2L=2.1282248e-7, T3L=-1.705881e-9)
_MS_II = dict(S0=1.9029121e-4, S1LM2=2.4239607e-6, S1T=-7.3960297e-7, S1T2=8.9818478e-9,
              S1T3=1.2078804e-10, STL=-3.589495e-7)
_MS_III = dict(P1=1.5868383e-6, P2=-1.574074e-11, PLM2=1.0712063e-8, PT=-9.4834486e-9, PT2=1.0100326e-10,
               P2T2=5.8085198e-15)
_MS_IV = dict(P1S=-1.1177517e-9, PTS=5.7311268e-11, PT2S=-1.5460458e-12)

# validity ranges of the combined equation: (low, high, unit label)
RANGES = {
    "temperature_c": (0.0, 30.0, "°C"),
    "salinity_psu": (0.0, 40.0, "PSU"),
    "sea_pressure_dbar": (0.0, 11000.0, "dbar"),
    "wavelength_m": (400e-9, 700e-9, "m"),
}


class WaterError(InputError):
    """Water conditions outside what the equations cover, or malformed."""


def _check(name, value, extrapolate: bool):
    v = np.asarray(value, float)
    if not np.all(np.isfinite(v)):
        raise WaterError(f"water: {name} must be finite, got {value!r}")
    if name == "wavelength_m" and np.any(v > 1e-5):
        raise WaterError(f"water: wavelength_m = {value!r} is not in metres (550 nm is 550e-9)")
    if name == "wavelength_m" and np.any(v <= 0):
        raise WaterError(f"water: wavelength_m must be > 0, got {value!r}")
    lo, hi, unit = RANGES[name]
    if not extrapolate and (np.any(v < lo) or np.any(v > hi)):
        raise WaterError(f"water: {name} = {value!r} is outside the range the equations were fitted to "
                         f"({lo:g}-{hi:g} {unit}); pass extrapolate=True (CLI: --extrapolate) to use them "
                         "anyway")
    return v


def quan_fry_index(temperature_c, salinity_psu, wavelength_m):
    """Quan & Fry (1995) index of (sea)water at atmospheric pressure, relative to air. No range check."""
    T = np.asarray(temperature_c, float)
    S = np.asarray(salinity_psu, float)
    lam = np.asarray(wavelength_m, float) * 1e9
    c = _QF
    return (c["n0"] + (c["n1"] + c["n2"] * T + c["n3"] * T * T) * S + c["n4"] * T * T
            + (c["n5"] + c["n6"] * S + c["n7"] * T) / lam + c["n8"] / lam**2 + c["n9"] / lam**3)


def millard_seaver_terms(temperature_c, salinity_psu, sea_pressure_dbar, wavelength_m):
    """The four Millard & Seaver (1990) terms (N_I, N_II, N_III, N_IV). No range check."""
    T = np.asarray(temperature_c, float)
    S = np.asarray(salinity_psu, float)
    p = np.asarray(sea_pressure_dbar, float)
    L = np.asarray(wavelength_m, float) * 1e6
    L2 = L * L
    a, b, c, d = _MS_I, _MS_II, _MS_III, _MS_IV
    n1 = (a["A0"] + a["L2"] * L2 + a["LM2"] / L2 + a["LM4"] / L2**2 + a["LM6"] / L2**3
          + T * (a["T1"] + T * (a["T2"] + T * (a["T3"] + T * a["T4"])))
          + L * T * (a["TL"] + T * (a["T2L"] + T * a["T3L"])))
    n2 = S * (b["S0"] + b["S1LM2"] / L2 + T * (b["S1T"] + T * (b["S1T2"] + T * b["S1T3"])) + b["STL"] * T * L)
    n3 = p * (c["P1"] + c["P2"] * p + c["PLM2"] / L2 + c["PT"] * T + c["PT2"] * T * T
              + c["P2T2"] * p * T * T)
    n4 = p * S * (d["P1S"] + d["PTS"] * T + d["PT2S"] * T * T)
    return n1, n2, n3, n4


def millard_seaver_index(temperature_c, salinity_psu, sea_pressure_dbar, wavelength_m):
    """The full Millard & Seaver (1990) 27-term index, relative to air. No range check."""
    return sum(millard_seaver_terms(temperature_c, salinity_psu, sea_pressure_dbar, wavelength_m))


def pressure_term(temperature_c, salinity_psu, sea_pressure_dbar, wavelength_m):
    """Millard & Seaver's N_III + N_IV: the index increase from the surface to `sea_pressure_dbar`."""
    _, _, n3, n4 = millard_seaver_terms(temperature_c, salinity_psu, sea_pressure_dbar, wavelength_m)
    return n3 + n4


def seawater_index(temperature_c, salinity_psu, sea_pressure_dbar, wavelength_m, *, extrapolate=False):
    """Index of (sea)water relative to air: Quan & Fry (1995) + the Millard & Seaver (1990) pressure terms.

    Raises WaterError outside 0-30 °C, 0-40 PSU, 0-11000 dbar, 400-700 nm unless `extrapolate`.
    Vectorized (numpy broadcasting).
    """
    T = _check("temperature_c", temperature_c, extrapolate)
    S = _check("salinity_psu", salinity_psu, extrapolate)
    p = _check("sea_pressure_dbar", sea_pressure_dbar, extrapolate)
    lam = _check("wavelength_m", wavelength_m, extrapolate)
    n = quan_fry_index(T, S, lam) + pressure_term(T, S, p, lam)
    return float(n) if np.ndim(n) == 0 else n


def _gravity(latitude_deg, p):
    x = np.sin(np.radians(latitude_deg)) ** 2
    return 9.780318 * (1.0 + (5.2788e-3 + 2.36e-5 * x) * x) + 1.092e-6 * p


def depth_from_pressure(sea_pressure_dbar, latitude_deg=45.0):
    """Depth (m) from sea pressure (dbar), UNESCO 1983 (Fofonoff & Millard), standard ocean (0 °C, 35 PSU)."""
    p = np.asarray(sea_pressure_dbar, float)
    z = (((-1.82e-15 * p + 2.279e-10) * p - 2.2512e-5) * p + 9.72659) * p / _gravity(latitude_deg, p)
    return float(z) if np.ndim(z) == 0 else z


def pressure_from_depth(depth_m, latitude_deg=45.0):
    """Sea pressure (dbar) at `depth_m`: the inverse of `depth_from_pressure` by Newton (to 1e-9 dbar)."""
    z = np.asarray(depth_m, float)
    if np.any(z < 0) or not np.all(np.isfinite(z)):
        raise WaterError(f"water: depth_m must be finite and >= 0 (metres below the surface), got {depth_m!r}")
    p = z * 1.0
    for _ in range(20):
        h = 1e-3
        f = depth_from_pressure(p, latitude_deg) - z
        df = (depth_from_pressure(p + h, latitude_deg) - depth_from_pressure(p - h, latitude_deg)) / (2 * h)
        step = f / df
        p = p - step
        if np.all(np.abs(step) < 1e-10):
            break
    return float(p) if np.ndim(p) == 0 else p


@dataclasses.dataclass(frozen=True)
class WaterConditions:
    """Water a housing looks into: temperature (°C), salinity (PSU), depth (m), wavelength (m, vacuum).

    A housing stores geometry; water is a condition that changes at deployment. `latitude_deg` only
    affects the depth -> pressure conversion (gravity).
    """
    temperature_c: float
    salinity_psu: float
    depth_m: float = 0.0
    wavelength_m: float = 550e-9
    latitude_deg: float = 45.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise WaterError(f"water: {f.name} must be a number, got {v!r}") from None
            if not np.isfinite(v):
                raise WaterError(f"water: {f.name} must be finite, got {v!r}")
            object.__setattr__(self, f.name, v)
        if self.depth_m < 0:
            raise WaterError(f"water: depth_m must be >= 0 (metres below the surface), got {self.depth_m}")
        if not 0 < self.wavelength_m <= 1e-5:
            raise WaterError(f"water: wavelength_m = {self.wavelength_m!r} is not a wavelength in metres "
                             "(550 nm is 550e-9)")
        if self.salinity_psu < 0:
            raise WaterError(f"water: salinity_psu must be >= 0, got {self.salinity_psu}")
        if not -90 <= self.latitude_deg <= 90:
            raise WaterError(f"water: latitude_deg must be in [-90, 90], got {self.latitude_deg}")

    @property
    def sea_pressure_dbar(self) -> float:
        return pressure_from_depth(self.depth_m, self.latitude_deg)

    def refractive_index(self, *, extrapolate: bool = False) -> float:
        """Index relative to air (Quan & Fry 1995 + Millard & Seaver 1990 pressure terms)."""
        return seawater_index(self.temperature_c, self.salinity_psu, self.sea_pressure_dbar,
                              self.wavelength_m, extrapolate=extrapolate)

    def apply_to(self, camera, *, extrapolate: bool = False):
        """`camera` with its outer medium set to this water (Camera.with_outer_index)."""
        return camera.with_outer_index(self.refractive_index(extrapolate=extrapolate))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "water") -> "WaterConditions":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise WaterError(f"{source}: unknown field(s) {sorted(unknown)}; expected {sorted(names)}")
        for k in ("temperature_c", "salinity_psu"):
            if k not in d:
                raise WaterError(f"{source}: missing field {k!r}")
        try:
            return cls(**d)
        except WaterError as e:
            raise WaterError(f"{source}: {e}") from None

    @classmethod
    def tank_fresh_20c(cls, wavelength_m: float = 550e-9) -> "WaterConditions":
        """A calibration tank: fresh water at 20 °C, at the surface."""
        return cls(20.0, 0.0, 0.0, wavelength_m)

    @classmethod
    def deep_sea(cls, depth_m: float = 1500.0, temperature_c: float = 3.0, salinity_psu: float = 35.0,
                 wavelength_m: float = 550e-9, latitude_deg: float = 45.0) -> "WaterConditions":
        """Deep-sea deployment (default 1500 m, 3 °C, 35 PSU)."""
        return cls(temperature_c, salinity_psu, depth_m, wavelength_m, latitude_deg)
