"""Stream statistics of a reconstructed bubble sequence: counts, volumes, size distribution, rise speed, gas
flux. Plain functions over the pipeline's per-bubble rows (dicts with at least `volume_m3`, `monocular`,
`equivalent_diameter_m` and `rise_speed_m_s`; extra fields are ignored). SI units; mL only in the fields
named so (1 mL = 1e-6 m^3)."""
from __future__ import annotations

import math

import numpy as np

from bubblebox_core.errors import InputError

DEFAULT_BIN_WIDTH_M = 0.25e-3   # equivalent-diameter histogram bin width (m)
M3_TO_ML = 1e6


def diameter_bin_edges(diameters_m, bins=DEFAULT_BIN_WIDTH_M) -> np.ndarray:
    """Histogram bin edges (m). `bins` is a bin width (m; edges at multiples of it from 0 up to past the
    largest diameter) or an increasing sequence of edges (m)."""
    if np.ndim(bins) == 0:
        w = float(bins)
        if not (w > 0 and math.isfinite(w)):
            raise InputError(f"bins: a bin width must be a positive number of metres, got {bins!r}")
        d = np.asarray(diameters_m, float)
        d = d[np.isfinite(d)]
        top = float(d.max()) if d.size else w
        n = max(1, int(math.floor(top / w)) + 1)   # the largest diameter falls inside the last bin
        return np.arange(n + 1) * w
    e = np.asarray(bins, float).reshape(-1)
    if e.size < 2 or not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0):
        raise InputError("bins: edges must be at least two finite, strictly increasing values (m)")
    return e


def _finite(values) -> np.ndarray:
    v = np.asarray([np.nan if x is None else x for x in values], float)
    return v[np.isfinite(v)]


def _opt(x) -> float | None:
    """float, or None for a statistic of nothing (JSON null rather than NaN)."""
    return float(x) if x is not None and math.isfinite(x) else None


def stream_statistics(rows, duration_s: float, *, bins=DEFAULT_BIN_WIDTH_M) -> dict:
    """Statistics of the bubbles in `rows` seen over `duration_s` seconds.

    Returns a JSON-ready dict: counts (all, stereo, monocular), total / mean / median volume (m^3), mean /
    median equivalent diameter (m), the equivalent-diameter histogram (`diameter_histogram`: bin edges (m),
    bubble counts, volume (m^3) and volume fraction per bin: the volume-weighted size distribution), rise
    speed mean / median / sample std (m/s, over the bubbles with a finite speed), gas flux (`flux_m3_s`,
    `flux_ml_s`, `flux_ml_min` = total volume / duration) and rates per second and per minute. Statistics of
    nothing are None. Every row counts (monocular ones too: their size is a guess, see `count_monocular`).
    """
    duration_s = float(duration_s)
    if not (duration_s >= 0 and math.isfinite(duration_s)):
        raise InputError(f"duration_s: a non-negative number of seconds, got {duration_s!r}")
    rows = list(rows)
    vol = np.array([float(r["volume_m3"]) for r in rows], float)
    mono = np.array([bool(r.get("monocular", False)) for r in rows], bool)
    deq = np.array([float(r["equivalent_diameter_m"]) if r.get("equivalent_diameter_m") is not None
                    else (6.0 * float(r["volume_m3"]) / np.pi) ** (1 / 3) for r in rows], float)
    speed = _finite(r.get("rise_speed_m_s") for r in rows)
    vol_ok = np.isfinite(vol)
    v = vol[vol_ok]
    total = float(v.sum())
    edges = diameter_bin_edges(deq[np.isfinite(deq)], bins)
    dfin = np.isfinite(deq) & vol_ok
    counts, _ = np.histogram(deq[dfin], edges)
    vbin, _ = np.histogram(deq[dfin], edges, weights=vol[dfin])
    # np.histogram drops values outside [edges[0], edges[-1]]: say how many instead of losing them silently
    inside = (deq[dfin] >= edges[0]) & (deq[dfin] <= edges[-1])
    vtot_hist = float(vbin.sum())
    per_s = (lambda x: x / duration_s) if duration_s > 0 else (lambda x: None)
    flux = per_s(total) if rows else (0.0 if duration_s > 0 else None)
    n = len(rows)
    out = {
        "count": n,
        "count_stereo": int((~mono).sum()),
        "count_monocular": int(mono.sum()),
        "total_volume_m3": total,
        "total_volume_stereo_m3": float(vol[vol_ok & ~mono].sum()),
        "mean_volume_m3": _opt(v.mean()) if v.size else None,
        "median_volume_m3": _opt(np.median(v)) if v.size else None,
        "mean_equivalent_diameter_m": _opt(deq[dfin].mean()) if dfin.any() else None,
        "median_equivalent_diameter_m": _opt(np.median(deq[dfin])) if dfin.any() else None,
        "diameter_histogram": {
            "bin_edges_m": edges.tolist(),
            "counts": counts.astype(int).tolist(),
            "volume_m3": vbin.tolist(),
            "volume_fraction": (vbin / vtot_hist).tolist() if vtot_hist > 0 else [0.0] * len(vbin),
            "outside_bins": int((~inside).sum()),
        },
        "rise_speed_count": int(speed.size),
        "mean_rise_speed_m_s": _opt(speed.mean()) if speed.size else None,
        "median_rise_speed_m_s": _opt(np.median(speed)) if speed.size else None,
        "std_rise_speed_m_s": _opt(speed.std(ddof=1)) if speed.size >= 2 else None,
        "duration_s": duration_s,
        "flux_m3_s": flux,
        "flux_ml_s": None if flux is None else flux * M3_TO_ML,
        "flux_ml_min": None if flux is None else flux * M3_TO_ML * 60.0,
        "bubbles_per_s": per_s(float(n)),
        "bubbles_per_min": None if duration_s <= 0 else 60.0 * n / duration_s,
    }
    return out


def flux_fields(flux_m3_s) -> dict:
    """`flux_ml_s` and `flux_ml_min` for a flux in m^3/s (None stays None)."""
    if flux_m3_s is None:
        return {"flux_ml_s": None, "flux_ml_min": None}
    f = float(flux_m3_s)
    return {"flux_ml_s": f * M3_TO_ML, "flux_ml_min": f * M3_TO_ML * 60.0}
