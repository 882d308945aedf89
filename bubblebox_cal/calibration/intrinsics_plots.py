"""PNG plots of an intrinsic calibration: residual vectors, residual histogram, coverage, uncertainty."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from bubblebox_core.atomic import atomic_write_bytes


def _fig():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path) -> Path:

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def write_plots(res, out_dir) -> list[Path]:
    """Write residuals.png, residual-histogram.png, coverage.png and (if computed) uncertainty.png."""
    plt = _fig()
    out = Path(out_dir)
    w, h = res.image_size
    px = np.concatenate([res.pixels[f] for f in res.frames])
    r = np.concatenate([res.residuals[f] for f in res.frames])
    inl = np.concatenate([res.inlier[f] for f in res.frames])
    paths = []
    title = f"{res.backend} {res.model}: RMS {res.rms_px:.3f} px, {len(res.frames)} views"

    fig, ax = plt.subplots(figsize=(8, 8 * h / w))
    scale = 0.05 * w / max(np.percentile(np.linalg.norm(r[inl], axis=1), 95), 1e-6)
    ax.quiver(px[inl, 0], px[inl, 1], r[inl, 0], r[inl, 1], angles="xy", scale_units="xy", scale=1 / scale,
              width=0.002, color="tab:blue")
    if (~inl).any():
        ax.plot(px[~inl, 0], px[~inl, 1], "rx", ms=5, label="outliers")
        ax.legend(loc="upper right")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_title(f"{title}\nresidual vectors (observed - projected) x{scale:.0f}")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    paths.append(_save(plt, fig, out / "residuals.png"))

    fig, ax = plt.subplots(figsize=(7, 4.5))
    s = res.rms_px
    # the range follows the bulk (one gross outlier must not squeeze it into one bin); clipped values are counted
    flat = r[inl].reshape(-1)
    a = np.abs(flat)
    lim = max(min(float(a.max()), max(4 * s, 3 * float(np.percentile(a, 99)))) if a.size else 1.0, 1e-6)
    out_of = int(np.sum(np.abs(flat) > lim))
    ax.hist(np.clip(flat, -lim, lim), bins=60, range=(-lim, lim), color="tab:blue", alpha=0.8, density=True,
            label="x and y residuals" + (f" ({out_of} beyond ±{lim:.2g} px, in the end bins)" if out_of else ""))
    ax.set_ylabel("density (1/px)")
    x = np.linspace(-4 * s, 4 * s, 200)
    ax.plot(x, np.exp(-0.5 * (x / s) ** 2) / (s * np.sqrt(2 * np.pi)), "k-", lw=1, label=f"Gaussian, sigma {s:.3f}")
    ax.set_xlabel("residual (px)")
    ax.set_title(title)
    ax.legend()
    paths.append(_save(plt, fig, out / "residual-histogram.png"))

    fig, ax = plt.subplots(figsize=(8, 8 * h / w))
    cov = res.coverage
    im = ax.imshow(np.asarray(cov["counts"]), extent=(-0.5, w - 0.5, h - 0.5, -0.5), cmap="viridis",
                   interpolation="nearest")
    ax.plot(px[:, 0], px[:, 1], ".", ms=1, color="white", alpha=0.5)
    fig.colorbar(im, ax=ax, label="corners per cell")
    ax.set_title(f"coverage: {100 * cov['fraction_cells_covered']:.0f} % of cells have corners")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    paths.append(_save(plt, fig, out / "coverage.png"))

    if res.uncertainty:
        u = res.uncertainty
        fig, ax = plt.subplots(figsize=(8, 8 * h / w))
        im = ax.contourf(u["grid_u"], u["grid_v"], np.asarray(u["stdev_px"]), levels=20, cmap="magma")
        ax.plot(px[:, 0], px[:, 1], ".", ms=1, color="cyan", alpha=0.3)
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_aspect("equal")
        fig.colorbar(im, ax=ax, label="worst-direction stdev (px)")
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.set_title(f"mrcal projection uncertainty at {u['distance_m']:g} m (max {u['max_px']:.2f} px)")
        paths.append(_save(plt, fig, out / "uncertainty.png"))
    return paths
