"""Reconstruction outputs: stream statistics against hand-computed values, the output folder (CSV, JSON,
summary, PNGs) and the plots read back from their figures / pixels."""
import csv
import io
import json
import math
import struct

import cv2
import numpy as np
import pytest

from bubblebox_cal.reconstruction import outputs, pipeline, plots
from bubblebox_cal.reconstruction.detection import detect
from bubblebox_cal.reconstruction.statistics import stream_statistics

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _row(i, d_mm, speed, mono, **extra):
    d = d_mm * 1e-3
    r = {"id": i, "n_frames": 3, "first_frame": i, "last_frame": i + 2, "volume_m3": math.pi / 6 * d ** 3,
         "equivalent_diameter_m": d, "rise_speed_m_s": speed, "monocular": mono,
         "mean_centre_m": [0.001 * i, 0.0, 0.01], "semi_axes_m": [d / 2, d / 2, d / 2],
         "path_m": [[0.001 * i, 0.0, 0.01 + 0.004 * k] for k in range(3)]}
    r.update(extra)
    return r


# diameters 1.05, 1.2 and 2.6 mm (none on a 0.25 mm bin edge); cubes 1.157625, 1.728, 17.576 mm^3
ROWS = [_row(0, 1.05, 0.20, False), _row(1, 1.2, 0.25, False), _row(2, 2.6, float("nan"), True)]
SUM_D3_MM3 = 1.157625 + 1.728 + 17.576


def _png_size(path):
    b = path.read_bytes()
    assert b[:8] == PNG_SIGNATURE and b[12:16] == b"IHDR"
    return struct.unpack(">II", b[16:24])


def test_stream_statistics_hand_computed():
    s = stream_statistics(ROWS, 2.0)
    assert (s["count"], s["count_stereo"], s["count_monocular"]) == (3, 2, 1)
    total = math.pi / 6 * SUM_D3_MM3 * 1e-9
    assert s["total_volume_m3"] == pytest.approx(total, rel=1e-12)
    assert s["total_volume_stereo_m3"] == pytest.approx(math.pi / 6 * (1.157625 + 1.728) * 1e-9, rel=1e-12)
    assert s["mean_volume_m3"] == pytest.approx(total / 3, rel=1e-12)
    assert s["median_volume_m3"] == pytest.approx(math.pi / 6 * 1.728e-9, rel=1e-12)
    assert s["mean_equivalent_diameter_m"] == pytest.approx((1.05 + 1.2 + 2.6) / 3 * 1e-3)
    h = s["diameter_histogram"]
    assert h["bin_edges_m"] == pytest.approx([0.25e-3 * k for k in range(12)])  # 0 .. 2.75 mm
    assert h["counts"] == [0, 0, 0, 0, 2, 0, 0, 0, 0, 0, 1] and h["outside_bins"] == 0
    assert h["volume_fraction"][4] == pytest.approx((1.157625 + 1.728) / SUM_D3_MM3)
    assert h["volume_fraction"][10] == pytest.approx(17.576 / SUM_D3_MM3)
    assert sum(h["volume_m3"]) == pytest.approx(total)
    # the NaN speed (monocular bubble) is left out, not counted as zero
    assert s["rise_speed_count"] == 2
    assert s["mean_rise_speed_m_s"] == pytest.approx(0.225) and s["median_rise_speed_m_s"] == pytest.approx(0.225)
    assert s["std_rise_speed_m_s"] == pytest.approx(math.sqrt(2 * 0.025 ** 2 / 1))
    assert s["flux_m3_s"] == pytest.approx(total / 2.0)
    assert s["flux_ml_s"] == pytest.approx(total / 2.0 * 1e6)
    assert s["flux_ml_min"] == pytest.approx(total / 2.0 * 1e6 * 60)
    assert s["bubbles_per_min"] == pytest.approx(90.0) and s["bubbles_per_s"] == pytest.approx(1.5)
    json.dumps(s, allow_nan=False)  # JSON-ready: no NaN anywhere


def test_stream_statistics_bins_and_edge_cases():
    s = stream_statistics(ROWS, 2.0, bins=[1e-3, 2e-3])
    assert s["diameter_histogram"]["counts"] == [2] and s["diameter_histogram"]["outside_bins"] == 1
    s = stream_statistics(ROWS, 2.0, bins=0.5e-3)
    assert s["diameter_histogram"]["counts"] == [0, 0, 2, 0, 0, 1]
    e = stream_statistics([], 1.5)
    assert e["count"] == 0 and e["total_volume_m3"] == 0 and e["flux_m3_s"] == 0 and e["mean_volume_m3"] is None
    assert e["mean_rise_speed_m_s"] is None and e["std_rise_speed_m_s"] is None
    z = stream_statistics(ROWS, 0.0)
    assert z["flux_m3_s"] is None and z["bubbles_per_min"] is None
    with pytest.raises(ValueError, match="bin width"):
        stream_statistics(ROWS, 1.0, bins=0.0)
    with pytest.raises(ValueError, match="increasing"):
        stream_statistics(ROWS, 1.0, bins=[2e-3, 1e-3])
    with pytest.raises(ValueError, match="duration_s"):
        stream_statistics(ROWS, float("nan"))


def _result(rows=ROWS, **summary):
    s = {"count": len(rows), "count_stereo": 2, "count_monocular": 1, "total_volume_m3": 1.0,
         "mean_volume_m3": 0.5, "mean_rise_speed_m_s": 0.225, "flux_m3_s": 7e-9, "duration_s": 2.0,
         "flags": ["a flag"], "prior": "test prior"}
    s.update(summary)
    return {"rows": rows, "summary": s, "tracks": []}


def test_write_outputs_files_and_fields(tmp_path):
    R = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)  # 90 degrees about y: axis 2 horizontal
    rows = [ROWS[0], dict(ROWS[1], rig_from_ellipsoid=np.eye(3)),
            dict(ROWS[2], rig_from_bubble=R.tolist(), plume=2, note="x")]
    written = outputs.write_outputs(_result(rows), tmp_path / "o", plots=True)
    o = tmp_path / "o"
    assert set(written) == {"bubbles.csv", "bubbles.json", "summary.json", "report.html", *outputs.PLOT_FILES}
    assert not list(o.glob(".*.tmp"))  # temp files renamed away
    with open(o / "bubbles.csv", newline="") as f:
        got = list(csv.DictReader(f))
    cols = list(got[0])
    assert cols[:8] == list(outputs.CSV_FIELDS)
    assert {"semi_axis_0_m", "semi_axis_2_m", "mean_z_m", "rotvec_y_rad", "axis_2_tilt_deg", "plume",
            "note"} <= set(cols)
    assert [r["monocular"] for r in got] == ["false", "false", "true"]
    assert float(got[1]["equivalent_diameter_m"]) == pytest.approx(1.2e-3, rel=1e-12)
    assert float(got[2]["rotvec_y_rad"]) == pytest.approx(math.pi / 2)
    assert float(got[2]["axis_2_tilt_deg"]) == pytest.approx(90.0)
    assert float(got[1]["axis_2_tilt_deg"]) == 0.0 and float(got[1]["rotvec_x_rad"]) == 0.0
    assert got[0]["axis_2_tilt_deg"] == ""
    assert got[0]["plume"] == "" and got[2]["plume"] == "2"
    doc = json.loads((o / "bubbles.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert doc["format"] == "bubblebox-bubbles" and doc["frame"] == "rig"
    assert doc["bubbles"][2]["rise_speed_m_s"] is None and len(doc["bubbles"][0]["path_m"]) == 3
    s = json.loads((o / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    # the pipeline's fields win (its flux definition), the mL fields follow the final flux
    assert s["flux_m3_s"] == 7e-9 and s["total_volume_m3"] == 1.0 and s["flags"] == ["a flag"]
    assert s["flux_ml_s"] == pytest.approx(7e-3) and s["flux_ml_min"] == pytest.approx(0.42)
    assert s["diameter_histogram"]["counts"][4] == 2 and s["median_rise_speed_m_s"] == pytest.approx(0.225)
    assert s["plots"] == sorted(outputs.PLOT_FILES)
    for name in outputs.PLOT_FILES:
        assert _png_size(o / name) == (800, 600)
        assert cv2.imread(str(o / name)) is not None


def test_bad_result_fails_before_anything_is_written(tmp_path):
    o = tmp_path / "o"
    outputs.write_outputs(_result(), o, plots=False)
    before = {p.name: p.read_bytes() for p in o.iterdir()}
    bad = _result()
    del bad["summary"]["duration_s"]
    with pytest.raises(ValueError, match="duration_s"):
        outputs.write_outputs(bad, o, plots=False)
    assert {p.name: p.read_bytes() for p in o.iterdir()} == before


_OLD_CSV_FIELDS = ("id", "n_frames", "first_frame", "last_frame", "volume_m3", "equivalent_diameter_m",
                   "rise_speed_m_s", "monocular", "volume_noprior_m3", "sized_frames", "overlap_frames",
                   "crossing_time_s")


def _old_writer(result, out):
    """The first output writer of the pipeline (bubbles.csv, bubbles.json, summary.json), kept as the
    reference the output folder must stay a superset of."""
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_OLD_CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in result["rows"]:
        w.writerow({k: (str(r[k]).lower() if isinstance(r[k], bool) else "" if r[k] is None else r[k])
                    for k in _OLD_CSV_FIELDS})
    (out / "bubbles.csv").write_text(buf.getvalue())
    (out / "bubbles.json").write_text(json.dumps({"bubbles": json.loads(json.dumps(result["rows"], default=float))}))
    (out / "summary.json").write_text(json.dumps(result["summary"]))


def test_superset_of_the_pipeline_writer(tmp_path):
    """Same files and the same fields with the same values as the first pipeline writer (NaN -> null)."""
    rows = [dict({k: 0 for k in _OLD_CSV_FIELDS}, **r) for r in ROWS]   # every field the old writer needs
    res = _result(rows)
    _old_writer(res, tmp_path / "old")
    outputs.write_outputs(res, tmp_path / "new", plots=False)
    for name in ("bubbles.csv", "bubbles.json", "summary.json"):
        assert (tmp_path / "new" / name).exists()
    with open(tmp_path / "old" / "bubbles.csv", newline="") as f:
        old = list(csv.DictReader(f))
    with open(tmp_path / "new" / "bubbles.csv", newline="") as f:
        new = list(csv.DictReader(f))
    for a, b in zip(old, new, strict=True):
        for k, v in a.items():
            assert b[k] == v or (v == "nan" and b[k] in ("nan", "")), k
    nan = float("nan")
    old_rows = json.loads((tmp_path / "old" / "bubbles.json").read_text())["bubbles"]
    new_rows = json.loads((tmp_path / "new" / "bubbles.json").read_text())["bubbles"]
    for a, b in zip(old_rows, new_rows, strict=True):
        for k, v in a.items():
            assert b[k] == v or (isinstance(v, float) and math.isnan(v) and b[k] is None), k
    old_s = json.loads((tmp_path / "old" / "summary.json").read_text())
    new_s = json.loads((tmp_path / "new" / "summary.json").read_text())
    assert all(new_s[k] == v for k, v in old_s.items() if v == v and v is not nan)


def _bar_heights(ax, label):
    return [p.get_height() for c in ax.containers if c.get_label() == label for p in c.patches]


def test_size_and_speed_figures_show_the_data():
    truth = [1.1e-3, 1.15e-3, 2.1e-3]
    fig = plots.size_distribution_figure(ROWS, truth_diameters_m=truth)
    ax, axv = fig.axes[:2]
    st, mo = _bar_heights(ax, "stereo"), _bar_heights(ax, "monocular")
    assert st == [0, 0, 0, 0, 2, 0, 0, 0, 0, 0, 0]  # the 2.6 mm bubble is monocular
    assert mo == [0] * 10 + [1]
    x0 = [p.get_x() for c in ax.containers if c.get_label() == "stereo" for p in c.patches]
    assert x0[4] == pytest.approx(1.0) and x0[1] - x0[0] == pytest.approx(0.25)   # mm on the axis
    stairs = [p for p in ax.patches if p.get_label() == "truth"]
    assert len(stairs) == 1 and list(stairs[0].get_data().values[3:9]) == [0, 2, 0, 0, 0, 1]
    vol = _bar_heights(axv, "stereo")
    assert vol[4] == pytest.approx(100 * (1.157625 + 1.728) / SUM_D3_MM3)
    fig = plots.rise_speed_figure(ROWS, truth_speeds_m_s=[0.2, 0.2, 0.26])
    ax = fig.axes[0]
    x0 = [p.get_x() for c in ax.containers if c.get_label() == "stereo" for p in c.patches]
    st = _bar_heights(ax, "stereo")
    assert sum(st) == 2 and st[int(np.argmin(np.abs(np.array(x0) - 0.20)))] == 1
    assert st[int(np.argmin(np.abs(np.array(x0) - 0.25)))] == 1
    assert sum(_bar_heights(ax, "monocular")) == 0   # the NaN speed is not drawn


def test_tracks_3d_in_mm_and_monocular_dashed():
    fig = plots.tracks_3d_figure(ROWS)
    ax = fig.axes[0]
    lines = {ln.get_gid(): ln for ln in ax.get_lines()}
    assert set(lines) == {"stereo:0", "stereo:1", "monocular:2"}
    x, y, z = lines["stereo:1"].get_data_3d()
    np.testing.assert_allclose(np.c_[x, y, z], np.array(ROWS[1]["path_m"]) * 1e3)
    assert lines["monocular:2"].get_linestyle() == "--" and lines["stereo:0"].get_linestyle() == "-"
    assert "mm" in ax.get_zlabel()


def _ellipse_image(W, H, ellipses):
    img = np.full((H, W), 230, np.uint8)
    for e in ellipses:
        cv2.ellipse(img, e, 30, -1, cv2.LINE_AA)
    return img


def _on_ellipse(e, n=24):
    (cx, cy), (w, h), ang = e
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    c, s = math.cos(math.radians(ang)), math.sin(math.radians(ang))
    x, y = w / 2 * np.cos(t), h / 2 * np.sin(t)
    return np.c_[cx + c * x - s * y, cy + s * x + c * y]


def _colour_near(canvas, pts, colour, r=2):
    hits = 0
    for u, v in np.rint(pts).astype(int):
        win = canvas[v - r:v + r + 1, u - r:u + r + 1].reshape(-1, 3)
        hits += bool(np.any(np.all(win == colour, axis=1)))
    return hits / len(pts)


def test_detection_overlay_draws_the_ellipses_where_the_bubbles_are():
    W, H = 320, 240
    ea = [((80.0, 120.0), (40.0, 26.0), 20.0), ((220.0, 60.0), (30.0, 30.0), 0.0)]
    eb = [((150.0, 100.0), (36.0, 24.0), -30.0)]
    ia, ib = _ellipse_image(W, H, ea), _ellipse_image(W, H, eb)
    da, db = detect(ia), detect(ib)
    assert len(da) == 2 and len(db) == 1
    ka = int(np.argmin([np.hypot(*(d.centre_px - [80, 120])) for d in da]))
    canvas = plots.detection_overlay([ia, ib], [da, db], [(ka, 0)], epipolar_b=[[[0, 10], [W - 1, 200]]])
    assert canvas.shape == (H, 2 * W, 3) and canvas.dtype == np.uint8
    pair = plots.PAIR_COLOURS[0]
    # the drawn outlines lie on the true ellipses (independent of the detector): pair colour on both views
    assert _colour_near(canvas, _on_ellipse(ea[0]), pair) > 0.9
    eb0 = ((eb[0][0][0] + W, eb[0][0][1]), eb[0][1], eb[0][2])
    assert _colour_near(canvas, _on_ellipse(eb0), pair) > 0.9
    assert _colour_near(canvas, _on_ellipse(ea[1]), plots.UNMATCHED_COLOUR) > 0.9
    assert _colour_near(canvas, _on_ellipse(ea[1]), pair) == 0
    # the inside of a bubble is untouched (still its grey), and the epipolar line is in view 1 only
    assert np.all(canvas[120, 70] == ia[120, 70])
    assert np.any(np.all(canvas[:, W:] == plots.EPIPOLAR_COLOUR, axis=2))
    assert not np.any(np.all(canvas[:, :W] == plots.EPIPOLAR_COLOUR, axis=2))


def test_pipeline_result_to_outputs_and_overlay_on_simulated_frames(tmp_path):
    """The real pipeline on a small simulated sequence (4 bubbles, 6 frames): its result dict goes through
    write_outputs unchanged; the plots agree with the summary and the ground truth; the Fig. 14 overlay
    draws each stereo pair where the true bubble is."""
    from bubblebox_cal.simulation.bubbles import bubble_state, random_bubbles, simulate_sequence
    from bubblebox_cal.simulation.rig_file import load_rig
    from bubblebox_core.session import open_session

    rig = load_rig("bubblebox-flatport").rig("water")
    bubbles = random_bubbles(4, seed=5, frames=6, diameter_m=(0.003, 0.005))
    seq = tmp_path / "seq"
    simulate_sequence(rig, seq, bubbles, frames=6, noise=1.0)
    result = pipeline.reconstruct(rig, open_session(seq))
    out = tmp_path / "out"
    outputs.write_outputs(result, out, truth=seq / "ground_truth" / "bubbles.json")
    s = json.loads((out / "summary.json").read_text())
    assert s["count"] == len(result["rows"]) >= 3
    assert sum(s["diameter_histogram"]["counts"]) == s["count"]
    assert s["flux_ml_min"] == pytest.approx(s["flux_m3_s"] * 6e7)
    truth_d = sorted(b.diameter_m for b in bubbles)
    doc = json.loads((out / "bubbles.json").read_text())
    for r in doc["bubbles"]:
        assert len(r["path_frames"]) == len(r["path_t_s"]) == len(r["path_m"]) == r["n_frames"]
        assert r["path_t_s"] == pytest.approx([f / 60.0 for f in r["path_frames"]])
    # the stereo bubbles' sizes are the true ones within 5 % (independent: the simulator's spec)
    est = sorted(r["equivalent_diameter_m"] for r in doc["bubbles"] if not r["monocular"])
    assert all(min(abs(d / t - 1) for t in truth_d) < 0.05 for d in est)
    fig = plots.size_distribution_figure(result["rows"], truth_diameters_m=truth_d)
    truth_stairs = [p for p in fig.axes[0].patches if p.get_label() == "truth"][0]
    assert truth_stairs.get_data().values.sum() == len(bubbles)
    assert sum(_bar_heights(fig.axes[0], "stereo")) == s["count_stereo"]
    # overlay of frame 2
    st = [bubble_state(b, 2 / 60.0) for b in bubbles]
    images = {c: cv2.imread(str(seq / c / "000002.png"), cv2.IMREAD_GRAYSCALE) for c in ("cam0", "cam1")}
    fr = pipeline.reconstruct_frame(rig, images)
    n_stereo = sum(not o["monocular"] for o in fr["bubbles"])
    assert n_stereo >= 2
    canvas = outputs.frame_overlay(rig, images, fr)
    W = images["cam0"].shape[1]
    assert canvas.shape == (images["cam0"].shape[0], 2 * W, 3)
    coloured = [np.all(canvas == c, axis=2) for c in plots.PAIR_COLOURS[:n_stereo]]
    assert all(m.any() for m in coloured)   # every pair drawn
    # each pair colour is an outline around the projection of a true bubble, in both views: coloured
    # pixels left, right, above and below that point within 40 px (the number label is only to the right)
    for m in coloured:
        for view in (0, 1):
            mv = m[:, view * W:(view + 1) * W]
            true_px = np.rint(rig.project(f"cam{view}", np.array([b["centre_m"] for b in st]))).astype(int)
            around = [u0 for u0, v0 in true_px
                      if mv[v0, u0 - 40:u0].any() and mv[v0, u0 + 1:u0 + 41].any()
                      and mv[v0 - 40:v0, u0].any() and mv[v0 + 1:v0 + 41, u0].any() and not mv[v0, u0]]
            assert len(around) == 1
    p = outputs.write_frame_overlay(tmp_path / "overlay.png", rig, images, fr)
    assert _png_size(p) == (2 * W, images["cam0"].shape[0])


def test_path_times_come_from_the_rows_own_track_not_its_position():
    from bubblebox_cal.reconstruction.tracking import Track

    def tr(i, f0, z0):
        return Track(i, [f0, f0 + 1, f0 + 2], [f0 / 50, (f0 + 1) / 50, (f0 + 2) / 50],
                     [{"centre_m": np.array([0.0, 0.0, z0 + 0.004 * k])} for k in range(3)])

    tracks = [tr(0, 7, 0.03), tr(1, 2, 0.01)]          # same length, other order than the rows
    rows = [dict(ROWS[0], path_m=[[0.0, 0.0, 0.01 + 0.004 * k] for k in range(3)]),
            dict(ROWS[1], path_m=[[0.0, 0.0, 0.03 + 0.004 * k] for k in range(3)]),
            dict(ROWS[2], path_m=[[9.0, 9.0, 9.0]] * 3)]   # no track has this path
    doc = outputs.bubbles_document({"rows": rows, "tracks": tracks})["bubbles"]
    assert doc[0]["path_frames"] == [2, 3, 4] and doc[0]["path_t_s"] == pytest.approx([0.04, 0.06, 0.08])
    assert doc[1]["path_frames"] == [7, 8, 9]
    assert "path_frames" not in doc[2] and "path_t_s" not in doc[2]


def test_empty_result_still_writes_every_file(tmp_path):
    res = {"rows": [], "summary": {"count": 0, "flux_m3_s": 0.0, "duration_s": 0.05, "flags": ["empty"]},
           "tracks": []}
    written = outputs.write_outputs(res, tmp_path / "o")
    lines = (tmp_path / "o" / "bubbles.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert len(lines) == 1 and header[:len(outputs.CSV_FIELDS)] == list(outputs.CSV_FIELDS)
    assert set(_OLD_CSV_FIELDS) <= set(header)
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["count"] == 0 and s["mean_volume_m3"] is None and s["flux_ml_min"] == 0.0
    assert sum(s["diameter_histogram"]["counts"]) == 0 and s["flags"] == ["empty"]
    for name in outputs.PLOT_FILES:
        assert _png_size(written[name]) == (800, 600)
