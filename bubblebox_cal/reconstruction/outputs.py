"""The reconstruction's output folder: bubbles.csv, bubbles.json (3D paths), summary.json (the pipeline's
summary merged with the stream statistics) and PNG plots. Every file is written atomically (temp + fsync +
rename), summary.json last, so a folder with a summary.json is complete.

Takes the pipeline's result dict ({"rows", "summary", "tracks"}, as `pipeline.reconstruct` returns it);
fields it does not know are carried through (JSON) or appended as CSV columns (scalars).
"""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from bubblebox_cal.reconstruction import detection, statistics
from bubblebox_cal.reconstruction import plots as P
from bubblebox_core.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text
from bubblebox_core.errors import InputError

BUBBLES_FORMAT = "bubblebox-bubbles"
BUBBLES_VERSION = 1
# the first columns of bubbles.csv, in this order, then the pipeline's further per-bubble columns
CSV_FIELDS = ("id", "n_frames", "first_frame", "last_frame", "volume_m3", "equivalent_diameter_m",
              "rise_speed_m_s", "monocular")
PIPELINE_FIELDS = ("volume_noprior_m3", "sized_frames", "overlap_frames", "crossing_time_s")
# row fields expanded into their own columns (vectors) or kept out of the CSV (paths, per-frame lists)
_VECTOR_COLUMNS = {"semi_axes_m": ("semi_axis_0_m", "semi_axis_1_m", "semi_axis_2_m"),
                   "mean_centre_m": ("mean_x_m", "mean_y_m", "mean_z_m")}
# a bubble's rotation (3x3, columns = its axes in the rig frame) under the names the pipeline/shape code use
ORIENTATION_FIELDS = ("rig_from_bubble", "rig_from_ellipsoid")
PLOT_FILES = ("size_distribution.png", "rise_speed.png", "tracks_3d.png")


def to_jsonable(x):
    """numpy arrays/scalars -> lists/numbers, NaN and inf -> None (JSON has no NaN), recursively."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if x is None or isinstance(x, str):
        return x
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"outputs: cannot write a {type(x).__name__} to JSON ({x!r:.80})")


def _csv_value(v):
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v)).lower()
    if v is None:
        return ""
    return v


def orientation_columns(R) -> dict:
    """A bubble's `rig_from_bubble` / `rig_from_ellipsoid` rotation (3x3; columns = its axes in the rig frame, the third the
    symmetry axis) -> rotation vector (rad) and the tilt of the third axis from vertical (deg, 0..90)."""
    import cv2

    R = np.asarray(R, float).reshape(3, 3)
    rv = cv2.Rodrigues(R)[0].ravel()
    tilt = math.degrees(math.acos(min(1.0, abs(float(R[2, 2])))))
    return {"rotvec_x_rad": float(rv[0]), "rotvec_y_rad": float(rv[1]), "rotvec_z_rad": float(rv[2]),
            "axis_2_tilt_deg": tilt}


def csv_rows(rows) -> tuple[list[str], list[dict]]:
    """(column names, rows) for bubbles.csv: CSV_FIELDS, PIPELINE_FIELDS, semi-axes / mean centre / orientation
    columns where the rows have them, then any other scalar fields in order of first appearance."""
    first = list(CSV_FIELDS + PIPELINE_FIELDS)
    cols: list[str] = list(first)
    out = []
    for r in rows:
        flat = {k: r.get(k) for k in first}
        for k, v in r.items():
            if k in flat:
                continue
            if k in _VECTOR_COLUMNS and np.size(v) == len(_VECTOR_COLUMNS[k]):
                flat.update(zip(_VECTOR_COLUMNS[k], np.asarray(v, float).ravel().tolist()))
            elif k in ORIENTATION_FIELDS and np.size(v) == 9:
                flat.update(orientation_columns(v))
            elif isinstance(v, (str, bool, int, float, np.bool_, np.integer, np.floating)) or v is None:
                flat[k] = v
        for k in flat:
            if k not in cols:
                cols.append(k)
        out.append(flat)
    return cols, out


def bubbles_csv(rows) -> str:
    cols, flat = csv_rows(rows)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in flat:
        w.writerow({k: _csv_value(r.get(k)) for k in cols})
    return buf.getvalue()


def _with_track_times(rows, tracks) -> list[dict]:
    """Rows with `path_frames` and `path_t_s` (frame index and time of every path point) where the row
    lacks them, from the track whose observations are exactly the row's path (rows need not be in track
    order); rows without such a track get none (never a neighbour's times)."""
    by_path = {}
    for tr in tracks or []:
        try:
            key = np.asarray([o["centre_m"] for o in tr.obs], float).tobytes()
        except (AttributeError, KeyError, TypeError, ValueError):
            continue
        by_path.setdefault(key, []).append(tr)
    out = []
    for r in rows:
        r = dict(r)
        path = r.get("path_m")
        cands = by_path.get(np.asarray(path, float).tobytes(), []) if path is not None and len(path) else []
        if len(cands) == 1 and len(cands[0].frames) == len(path):
            tr = cands[0]
            r.setdefault("path_frames", [int(f) for f in tr.frames])
            r.setdefault("path_t_s", [float(t) for t in tr.times])
        out.append(r)
    return out


def bubbles_document(result) -> dict:
    rows = _with_track_times(result["rows"], result.get("tracks"))
    # "world" (+z up; summary.json has world_from_rig) for a reconstruction from a bundle's world frame
    return {"format": BUBBLES_FORMAT, "version": BUBBLES_VERSION, "frame": result.get("frame", "rig"),
            "units": {"length": "m", "time": "s", "volume": "m^3", "speed": "m/s"},
            "bubbles": to_jsonable(rows)}


def merged_summary(result, *, bins=statistics.DEFAULT_BIN_WIDTH_M) -> dict:
    """The pipeline's summary with the stream statistics added. Fields the pipeline already gives keep its
    value (its flux definition wins); `flux_ml_s` / `flux_ml_min` always follow the final `flux_m3_s`."""
    summary = dict(result["summary"])
    duration = summary.get("duration_s")
    if duration is None:
        raise InputError("outputs: the result's summary has no 'duration_s' (s): the statistics need the "
                         "sequence duration")
    stats = statistics.stream_statistics(result["rows"], duration, bins=bins)
    merged = {**summary, **{k: v for k, v in stats.items() if k not in summary}}
    merged.update(statistics.flux_fields(merged.get("flux_m3_s")))
    merged["diameter_bin_width_m"] = float(bins) if np.ndim(bins) == 0 else None
    return merged


def _truth_lists(truth):
    """Ground truth -> (equivalent diameters (m), rise speeds (m/s)) or (None, None). Accepts the bubble
    simulator's ground_truth/bubbles.json (a path or its parsed document) or a list of such bubble dicts."""
    if truth is None:
        return None, None
    if isinstance(truth, (str, Path)):
        truth = json.loads(Path(truth).read_text())
    bubbles = truth.get("bubbles", truth) if isinstance(truth, dict) else truth
    try:
        d = [float(b["equivalent_diameter_m"]) for b in bubbles]
        s = [float(b["rise_speed_m_s"]) for b in bubbles if b.get("rise_speed_m_s") is not None]
    except (KeyError, TypeError) as e:
        raise InputError("truth: expected the simulator's ground truth (bubbles with equivalent_diameter_m "
                         f"and rise_speed_m_s): {e}") from None
    return d, s


def write_outputs(result: dict, out, *, plots: bool = True, truth=None,
                  bins=statistics.DEFAULT_BIN_WIDTH_M, durable: bool = True) -> dict:
    """Write the reconstruction's folder `out`; returns {file name: path}.

    bubbles.csv (one row per bubble), bubbles.json (rows with 3D paths, their frames and times),
    summary.json (pipeline summary + `statistics.stream_statistics`) and, with `plots`, the PNGs
    size_distribution.png, rise_speed.png, tracks_3d.png (`truth`: the simulator's ground truth drawn over
    the size and speed distributions), report.html. Atomic writes; summary.json is written last."""

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = merged_summary(result, bins=bins)   # first: bad input fails before anything is written
    written = {}
    written["bubbles.csv"] = atomic_write_text(out / "bubbles.csv", bubbles_csv(result["rows"]), durable=durable)
    written["bubbles.json"] = atomic_write_json(out / "bubbles.json", bubbles_document(result), durable=durable)
    if plots:
        td, ts = _truth_lists(truth)
        rows = _with_track_times(result["rows"], result.get("tracks"))
        figs = {"size_distribution.png": P.size_distribution_figure(rows, bins=bins, truth_diameters_m=td),
                "rise_speed.png": P.rise_speed_figure(rows, truth_speeds_m_s=ts),
                "tracks_3d.png": P.tracks_3d_figure(rows)}
        for name, fig in figs.items():
            written[name] = atomic_write_bytes(out / name, P.png_bytes(fig), durable=durable)
        summary["plots"] = sorted(figs)
    written["report.html"] = write_html_report(summary, out, written)
    written["summary.json"] = atomic_write_json(out / "summary.json", to_jsonable(summary), durable=durable)
    return written


def frame_overlay(rig, images: dict, frame_result: dict, cams=("cam0", "cam1"), *, epipolar: bool = True):
    """A Fig. 14-style picture (RGB uint8, the views side by side) of one stereo frame: every detection's
    fitted ellipse, the stereo pairs of `frame_result` (what `pipeline.reconstruct_frame` returned for these
    images) joined by a line and numbered alike, single-view detections in red, and (with `epipolar`) each
    matched cam_a bubble's refractive epipolar curve in the other view.

    A pair is recovered from the result itself: each stereo bubble's centre is projected into both views
    and taken by the detection whose ellipse holds it (nearest centre)."""

    a, b = cams
    dets = {c: [d for d in detection.detect(images[c]) if not d.touches_edge] for c in cams}
    pairs = []
    for o in frame_result.get("bubbles", []):
        if o.get("monocular"):
            continue
        X = np.asarray(o["centre_m"], float).reshape(1, 3)
        ij = [_detection_at(dets[c], rig.project(c, X)[0]) for c in cams]
        if None not in ij:
            pairs.append(tuple(ij))
    curves = None
    if epipolar and pairs:
        from bubblebox_cal.reconstruction.matching import epipolar_polylines

        ca = np.array([dets[a][i].centre_px for i, _ in pairs])
        curves = list(epipolar_polylines(rig, a, ca, b, np.linspace(0.005, 0.40, 80)))
    return P.detection_overlay([images[a], images[b]], [dets[a], dets[b]], pairs, epipolar_b=curves)


def _detection_at(dets, px):
    if not np.all(np.isfinite(px)):
        return None
    best, bd = None, np.inf
    for k, d in enumerate(dets):
        (cx, cy), (w, h), ang = d.ellipse
        t = math.radians(ang)
        du, dv = px[0] - cx, px[1] - cy
        x = (du * math.cos(t) + dv * math.sin(t)) / max(w / 2, 1e-9)
        y = (-du * math.sin(t) + dv * math.cos(t)) / max(h / 2, 1e-9)
        dist = math.hypot(*(px - d.centre_px))
        if x * x + y * y <= 1.0 and dist < bd:
            best, bd = k, dist
    return best


def write_frame_overlay(path, rig, images: dict, frame_result: dict, cams=("cam0", "cam1"), *,
                        durable: bool = True) -> Path:
    """`frame_overlay` written as a PNG (atomic)."""
    import cv2

    rgb = frame_overlay(rig, images, frame_result, cams)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    return atomic_write_bytes(path, buf.tobytes(), durable=durable)


def write_html_report(summary: dict, out, written: dict) -> Path:
    """`report.html` of a reconstruction: counts, volumes, rise speed, flux, the vertical, flags, the plots."""
    import sys

    from bubblebox_core.html_report import file_input, write_report

    def fig(name, key, unit, scale=1.0):
        v = summary.get(key)
        return {"name": name, "value": None if v is None else float(v) * scale, "unit": unit}

    figures = [{"name": "bubbles", "value": summary.get("count")},
               {"name": "stereo bubbles", "value": summary.get("count_stereo")},
               {"name": "monocular bubbles", "value": summary.get("count_monocular")},
               fig("total volume", "total_volume_m3", "mL", 1e6), fig("mean volume", "mean_volume_m3", "uL", 1e9),
               fig("mean rise speed", "mean_rise_speed_m_s", "m/s"), fig("gas flux", "flux_ml_min", "mL/min"),
               fig("duration", "duration_s", "s"),
               {"name": "vertical", "value": summary.get("up_source")},
               fig("rise direction off the vertical", "up_deviation_deg", "deg")]
    flags = [str(f) for f in summary.get("flags", [])]
    b = summary.get("bundle") or {}
    inputs = [{"kind": "bundle", "path": b.get("path", ""), "sha256": b.get("sha256")}] if b else []
    inputs += [file_input(p, "written") for n, p in written.items() if n != "report.html"]
    nxt = (["look at each flag: it names what to check in the sequence or the bundle"] if flags else
           ["check the rig is still right on the same footage: `bubblebox-cal health BUNDLE SEQUENCE`"])
    return write_report(Path(out) / "report.html", title="bubble reconstruction", command=" ".join(sys.argv),
                        verdict="WARN" if flags else "PASS",
                        summary=f"{summary.get('count')} bubbles, flux {summary.get('flux_ml_min') or 0:.4g} mL/min",
                        figures=figures, images=[Path(out) / n for n in summary.get("plots", [])],
                        warnings=flags + [f"note: {n}" for n in summary.get("notes", [])], next_steps=nxt,
                        inputs=inputs, provenance={"bundle_id": b.get("bundle_id", ""),
                                                   "bundle verdict": b.get("verdict", "")})
