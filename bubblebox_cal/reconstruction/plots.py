"""PNG plots of a reconstruction (matplotlib, Agg; object API, no pyplot state): size distribution, rise
speed distribution, 3D tracks, and a detection / matching overlay of one stereo frame (paper Fig. 14).
Inputs are the pipeline's per-bubble rows (SI units); axes are labelled in mm and m/s."""
from __future__ import annotations

import io

import numpy as np

from bubblebox_cal.reconstruction import statistics
from bubblebox_core.atomic import atomic_write_bytes
from bubblebox_core.errors import InputError

FIGSIZE_IN = (8.0, 6.0)
DPI = 100                    # -> 800 x 600 px PNGs
STEREO_COLOUR = "tab:blue"
MONO_COLOUR = "tab:orange"
TRUTH_COLOUR = "black"


def _figure(figsize=FIGSIZE_IN):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig) -> bytes:
    """The figure as PNG bytes at its own size (figsize x DPI; no tight cropping, so sizes are fixed)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def save_png(fig, path, *, durable: bool = True):

    return atomic_write_bytes(path, png_bytes(fig), durable=durable)


def _split(rows, key):
    v = np.array([np.nan if r.get(key) is None else float(r[key]) for r in rows], float)
    m = np.array([bool(r.get("monocular", False)) for r in rows], bool)
    ok = np.isfinite(v)
    return v[ok & ~m], v[ok & m]


def size_distribution_figure(rows, *, bins=statistics.DEFAULT_BIN_WIDTH_M, truth_diameters_m=None):
    """Histogram of equivalent diameters (mm; stereo and monocular bubbles stacked, containers labelled
    "stereo" / "monocular") and the volume-weighted distribution beside it; the ground truth, when given,
    as a black step outline (line labelled "truth") on the same bins."""
    st, mo = _split(rows, "equivalent_diameter_m")
    everything = np.r_[st, mo] if truth_diameters_m is None else np.r_[st, mo, np.asarray(truth_diameters_m, float)]
    edges = statistics.diameter_bin_edges(everything, bins)
    e_mm = edges * 1e3
    w = np.diff(e_mm)
    fig = _figure()
    ax, axv = fig.subplots(1, 2)
    cs, _ = np.histogram(st, edges)
    cm, _ = np.histogram(mo, edges)
    ax.bar(e_mm[:-1], cs, width=w, align="edge", color=STEREO_COLOUR, label="stereo", edgecolor="white", lw=0.5)
    ax.bar(e_mm[:-1], cm, width=w, bottom=cs, align="edge", color=MONO_COLOUR, label="monocular",
           edgecolor="white", lw=0.5)
    vs, _ = np.histogram(st, edges, weights=np.pi / 6 * st ** 3)
    vm, _ = np.histogram(mo, edges, weights=np.pi / 6 * mo ** 3)
    tot = vs.sum() + vm.sum()
    f = 100.0 / tot if tot > 0 else 0.0
    axv.bar(e_mm[:-1], vs * f, width=w, align="edge", color=STEREO_COLOUR, label="stereo", edgecolor="white",
            lw=0.5)
    axv.bar(e_mm[:-1], vm * f, width=w, bottom=vs * f, align="edge", color=MONO_COLOUR, label="monocular",
            edgecolor="white", lw=0.5)
    if truth_diameters_m is not None:
        td = np.asarray(truth_diameters_m, float)
        ct, _ = np.histogram(td, edges)
        ax.stairs(ct, e_mm, color=TRUTH_COLOUR, lw=1.5, label="truth")
        vt, _ = np.histogram(td, edges, weights=np.pi / 6 * td ** 3)
        if vt.sum() > 0:
            axv.stairs(100.0 * vt / vt.sum(), e_mm, color=TRUTH_COLOUR, lw=1.5, label="truth")
    ax.set_xlabel("equivalent diameter (mm)")
    ax.set_ylabel("bubbles")
    ax.set_title(f"size distribution ({len(st)} stereo, {len(mo)} monocular)")
    axv.set_xlabel("equivalent diameter (mm)")
    axv.set_ylabel("share of the gas volume (%)")
    axv.set_title("volume-weighted")
    for a in (ax, axv):
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    fig.subplots_adjust(wspace=0.3)
    return fig


def rise_speed_figure(rows, *, bin_width_m_s: float = 0.01, truth_speeds_m_s=None):
    """Histogram of rise speeds (m/s; stereo / monocular stacked) with mean and median marked; the
    ground truth as a black step outline when given."""
    st, mo = _split(rows, "rise_speed_m_s")
    allv = np.r_[st, mo] if truth_speeds_m_s is None else np.r_[st, mo, np.asarray(truth_speeds_m_s, float)]
    allv = allv[np.isfinite(allv)]
    lo = np.floor((allv.min() if allv.size else 0.0) / bin_width_m_s) * bin_width_m_s
    hi = np.floor((allv.max() if allv.size else 0.0) / bin_width_m_s + 1) * bin_width_m_s
    edges = np.arange(round((hi - lo) / bin_width_m_s) + 1) * bin_width_m_s + lo
    fig = _figure()
    ax = fig.subplots()
    cs, _ = np.histogram(st, edges)
    cm, _ = np.histogram(mo, edges)
    w = np.diff(edges)
    ax.bar(edges[:-1], cs, width=w, align="edge", color=STEREO_COLOUR, label="stereo", edgecolor="white", lw=0.5)
    ax.bar(edges[:-1], cm, width=w, bottom=cs, align="edge", color=MONO_COLOUR, label="monocular",
           edgecolor="white", lw=0.5)
    if truth_speeds_m_s is not None:
        ct, _ = np.histogram(np.asarray(truth_speeds_m_s, float), edges)
        ax.stairs(ct, edges, color=TRUTH_COLOUR, lw=1.5, label="truth")
    both = np.r_[st, mo]
    if both.size:
        ax.axvline(both.mean(), color="tab:red", lw=1, label=f"mean {both.mean():.3f} m/s")
        ax.axvline(np.median(both), color="tab:green", lw=1, ls="--", label=f"median {np.median(both):.3f} m/s")
    ax.set_xlabel("rise speed (m/s)")
    ax.set_ylabel("bubbles")
    ax.set_title(f"rise speed distribution ({both.size} bubbles)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def tracks_3d_figure(rows):
    """Every bubble's 3D path (rig frame, mm): stereo tracks as solid lines with dots, monocular tracks
    (depth is a guess) as grey dashed lines. Line gids are "stereo:<id>" / "monocular:<id>"."""
    fig = _figure()
    ax = fig.add_subplot(projection="3d")
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    n_st = n_mo = 0
    for r in rows:
        P = np.asarray(r.get("path_m") or [], float).reshape(-1, 3) * 1e3
        if len(P) == 0:
            continue
        lo, hi = np.minimum(lo, P.min(0)), np.maximum(hi, P.max(0))
        if r.get("monocular"):
            (ln,) = ax.plot(P[:, 0], P[:, 1], P[:, 2], ls="--", color="0.55", lw=1,
                            label="monocular" if n_mo == 0 else None)
            ln.set_gid(f"monocular:{r.get('id')}")
            n_mo += 1
        else:
            (ln,) = ax.plot(P[:, 0], P[:, 1], P[:, 2], "-o", ms=2, lw=1.2,
                            label="stereo" if n_st == 0 else None)
            ln.set_gid(f"stereo:{r.get('id')}")
            n_st += 1
    if np.all(np.isfinite(lo)):
        span = np.maximum(hi - lo, 1.0)
        ax.set_box_aspect(span / span.max())
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z, up (mm)")
    ax.set_title(f"3D tracks, rig frame ({n_st} stereo, {n_mo} monocular)")
    if n_st or n_mo:
        ax.legend(fontsize=8)
    return fig


PAIR_COLOURS = [(31, 119, 180), (44, 160, 44), (148, 103, 189), (23, 190, 207), (188, 189, 34),
                (227, 119, 194), (140, 86, 75), (255, 127, 14)]   # RGB
UNMATCHED_COLOUR = (220, 20, 20)
EPIPOLAR_COLOUR = (230, 200, 0)
LINK_COLOUR = (40, 80, 255)


def detection_overlay(images, detections, pairs=(), *, epipolar_b=None, thickness: int = 2):
    """The views side by side (RGB uint8, height x sum of widths): each detection's fitted ellipse (cv2
    `fitEllipse` tuple), matched pairs (index into detections[0], index into detections[1]) in one colour
    each, numbered and joined by a blue line; unmatched detections red; `epipolar_b` (one (D,2) polyline
    per pair, pixels of view 1) drawn yellow in view 1, as the paper's Fig. 14c."""
    import cv2

    tiles = []
    for img in images:
        img = np.asarray(img)
        if img.dtype != np.uint8:
            raise InputError(f"detection_overlay: images must be 8-bit, got {img.dtype}")
        tiles.append(cv2.cvtColor(img, cv2.COLOR_GRAY2RGB) if img.ndim == 2 else img.copy())
    offsets = np.cumsum([0] + [t.shape[1] for t in tiles[:-1]])
    canvas = np.concatenate(tiles, axis=1) if len({t.shape[0] for t in tiles}) == 1 else None
    if canvas is None:
        raise InputError("detection_overlay: the views must have the same height")
    colour_of = [dict() for _ in tiles]
    for k, (i, j) in enumerate(pairs):
        colour_of[0][i] = colour_of[1][j] = (PAIR_COLOURS[k % len(PAIR_COLOURS)], k)
    if epipolar_b is not None and len(tiles) > 1:
        for poly in epipolar_b:
            P = np.asarray(poly, float).reshape(-1, 2)
            P = P[np.all(np.isfinite(P), 1)] + [offsets[1], 0]
            if len(P) >= 2:
                cv2.polylines(canvas, [np.rint(P).astype(np.int32)], False, EPIPOLAR_COLOUR, 1, cv2.LINE_8)
    # links first: the outlines drawn after them stay whole
    for i, j in pairs:
        pa = detections[0][i].centre_px + [offsets[0], 0]
        pb = detections[1][j].centre_px + [offsets[1], 0]
        cv2.line(canvas, tuple(int(x) for x in np.rint(pa)), tuple(int(x) for x in np.rint(pb)), LINK_COLOUR,
                 1, cv2.LINE_AA)
    for v, dets in enumerate(detections):
        for k, d in enumerate(dets):
            (cx, cy), (w, h), ang = d.ellipse
            col, num = colour_of[v].get(k, (UNMATCHED_COLOUR, None))
            cv2.ellipse(canvas, ((cx + offsets[v], cy), (w, h), ang), col, thickness, cv2.LINE_AA)
            if num is not None:
                cv2.putText(canvas, str(num), (int(cx + offsets[v] + w / 2 + 3), int(cy)),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.6, col, 2, cv2.LINE_AA)
    return canvas
