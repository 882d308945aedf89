"""PNG report of a caustic check: error heat maps over the image and the caustic in the meridional plane."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from bubblebox_cal.analysis.caustic import CausticCheck
from bubblebox_core.atomic import atomic_write_bytes


def plot_check(result: CausticCheck, path, title: str = "") -> Path:
    """Write a PNG (atomically) with three panels:

    1. the worst reprojection error (px) over the working range of the best perspective model at each pixel,
       with the verdict threshold as a white contour;
    2. the worst 3D error (mm): distance of the true point from the perspective ray of its pixel;
    3. the caustic: its points' distance from the axis against their position along it (mm), both sheets.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patches  # noqa: F401
    from matplotlib.figure import Figure

    lens = result.fit.lens
    W, H = lens.width, lens.height
    fig = Figure(figsize=(15, 4.8), dpi=100)
    axes = fig.subplots(1, 3)
    u0, v0, u1, v1 = result.image_box or (0, 0, W - 1, H - 1)
    extent = (u0, u1, v1, v0)
    for ax, data, label, thr in ((axes[0], result.error_map_px, "reprojection error (px)", result.threshold_px),
                                 (axes[1], result.error_map_3d_m * 1e3, "3D error (mm)", None)):
        im = ax.imshow(data, extent=extent, origin="upper", cmap="viridis", interpolation="bilinear",
                       vmin=0.0, vmax=max(float(np.nanmax(data)), 1e-12))
        fig.colorbar(im, ax=ax, label=label, fraction=0.046, pad=0.04)
        if thr is not None and np.nanmin(data) < thr < np.nanmax(data):
            rows, cols = data.shape
            ax.contour(np.linspace(u0, u1, cols), np.linspace(v0, v1, rows), data, levels=[thr],
                       colors="white", linewidths=1.2)
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.set_xlim(0, W - 1)
        ax.set_ylim(H - 1, 0)
        if (u0, v0, u1, v1) != (0, 0, W - 1, H - 1):
            ax.add_patch(matplotlib.patches.Rectangle((u0, v0), u1 - u0, v1 - v0, fill=False, ec="red", lw=1))
    thr = result.threshold_px
    where = ("white contour: the threshold" if np.nanmin(result.error_map_px) < thr < np.nanmax(result.error_map_px)
             else ("everywhere below" if np.nanmax(result.error_map_px) <= thr else "everywhere above")
             + " the threshold")
    axes[0].set_title(f"worst over z = {result.z_range[0]:.3f}…{result.z_range[1]:.3f} m "
                      f"(max {result.max_reprojection_error_px:.3g} px)\n{where} {thr:g} px", fontsize=9)
    axes[1].set_title(f"max {result.max_3d_error_m * 1e3:.3g} mm, RMS {result.rms_3d_error_m * 1e3:.3g} mm",
                      fontsize=9)
    c = result.caustic
    ax = axes[2]
    for sheet, marker, name in ((0, ".", "sheet near the axis"), (1, "x", "off-axis sheet")):
        m = c.sheet == sheet
        ax.plot(c.axial[m] * 1e3, c.radial[m] * 1e3, marker, ms=2, label=name)
    ax.set_xlabel("along the axis from the projection centre (mm)")
    ax.set_ylabel("distance from the axis (mm)")
    ax.set_title(f"caustic: axial {c.axial_extent_m * 1e3:.3g} mm, radial {c.radial_extent_m * 1e3:.3g} mm",
                 fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    verdict = result.verdict.upper()
    fig.suptitle(f"{title}  —  {verdict} (threshold {result.threshold_px:g} px, model {result.model})".strip(" —"),
                 fontsize=11)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(path, buf.getvalue())
