"""Reconstruction pipeline against the bubble simulator's ground truth (flat-port Bubble Box, full-size
1024x1024 images, 15 bubbles in 3 plumes, 12 frames at 60 Hz)."""
import csv
import json
import math
import shutil

import cv2
import numpy as np
import pytest

from bubblebox_cal.bundle import world
from bubblebox_cal.bundle.format import make_bundle, with_validation, write_bundle
from bubblebox_cal.cli import main
from bubblebox_cal.simulation.rig_file import load_rig

N_BUBBLES, N_FRAMES = 15, 12
# a virtual-tank rig's frame is the world (+z up, origin at the corridor centre)
NOMINAL_WORLD = world.section(np.eye(4), "nominal-rig-file")
pytestmark = pytest.mark.xdist_group("reconstruction")  # one worker renders the shared sequence once


def _bundle(path, validated=True):
    vr = load_rig("bubblebox-flatport")
    doc = make_bundle(vr.rig("water"), water=vr.water_index, method="test: true rig", operator="tester",
                      world=NOMINAL_WORLD)
    if validated:
        doc = with_validation(doc, {"verdict": "PASS", "reason": "test verdict", "checks": [],
                                    "validated_utc": "2026-01-01T00:00:00Z", "profile": {"name": "test"}})
    return write_bundle(doc, path)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("recon")
    seq, out = d / "seq", d / "out"
    assert main(["simulate-bubbles", "--rig", "bubblebox-flatport", "--bubbles", str(N_BUBBLES), "--frames",
                 str(N_FRAMES), "--seed", "1", "--out", str(seq), "--no-progress"]) == 0
    bundle = _bundle(d / "bundle.json")
    rc = main(["reconstruct", str(bundle), str(seq), "--out", str(out), "--no-progress"])
    truth = json.loads((seq / "ground_truth" / "bubbles.json").read_text())
    rows = json.loads((out / "bubbles.json").read_text())["bubbles"]
    summary = json.loads((out / "summary.json").read_text())
    return {"dir": d, "seq": seq, "out": out, "bundle": bundle, "rc": rc, "truth": truth, "rows": rows,
            "summary": summary}


def _associate(truth, rows, tol_m=0.001):
    """{true id: [stereo rows whose 3D path stays within tol_m (mean) of that bubble's true path]}."""
    found = {}
    for r in rows:
        if r["monocular"]:
            continue
        P = np.array(r["path_m"])
        fr = r["frames"]
        T = np.array([[b["centre_m"] for b in truth["per_frame"][f]["bubbles"]] for f in fr])
        d = np.linalg.norm(T - P[:, None, :], axis=2).mean(0)
        k = int(d.argmin())
        if d[k] < tol_m:
            found.setdefault(k, []).append(r)
    return found


def test_simulator_truth_is_consistent(run):
    truth = run["truth"]
    assert len(truth["bubbles"]) == N_BUBBLES and len(truth["per_frame"]) == N_FRAMES
    # constant volume: the semi-axes change frame to frame, their product does not
    for b in truth["bubbles"]:
        ax = np.array([f["bubbles"][b["id"]]["semi_axes_m"] for f in truth["per_frame"]])
        assert np.ptp(ax[:, 2]) > 0
        np.testing.assert_allclose(4 / 3 * np.pi * ax.prod(1), b["volume_m3"], rtol=1e-12)
        np.testing.assert_allclose(b["volume_m3"], np.pi / 6 * b["equivalent_diameter_m"] ** 3, rtol=1e-12)
    # the images show the bubbles where the true camera model projects their centres (darker than the light)
    rig = load_rig("bubblebox-flatport").rig("water")
    img = cv2.imread(str(run["seq"] / "cam1" / "000005.png"), cv2.IMREAD_GRAYSCALE)
    C = np.array([b["centre_m"] for b in truth["per_frame"][5]["bubbles"]])
    px = np.rint(rig.project("cam1", C)).astype(int)
    bg = np.median(img)
    assert np.all(img[px[:, 1], px[:, 0]] < bg - 10)
    assert np.mean(img < bg - 30) < 0.05  # mostly background


def test_recall_volume_and_rise_speed_against_ground_truth(run):
    truth, rows = run["truth"], run["rows"]
    found = _associate(truth, rows)
    recall = len(found) / N_BUBBLES
    assert recall >= 0.85, f"recall {recall:.2f}"
    assert all(len(v) == 1 for v in found.values()), "a bubble was split into several stereo tracks"
    V = np.array([truth["bubbles"][k]["volume_m3"] for k in found])
    Vest = np.array([found[k][0]["volume_m3"] for k in found])
    rel = Vest / V - 1
    assert np.median(np.abs(rel)) < 0.03, rel
    assert abs(Vest.mean() / V.mean() - 1) < 0.04
    S = np.array([truth["bubbles"][k]["rise_speed_m_s"] for k in found])
    Sest = np.array([found[k][0]["rise_speed_m_s"] for k in found])
    assert abs(Sest.mean() / S.mean() - 1) < 0.01
    assert np.max(np.abs(Sest / S - 1)) < 0.05
    d = np.array([found[k][0]["equivalent_diameter_m"] for k in found])
    dt = np.array([truth["bubbles"][k]["equivalent_diameter_m"] for k in found])
    assert np.median(np.abs(d / dt - 1)) < 0.01


def test_outputs_and_summary(run):
    assert run["rc"] == 0
    s = run["summary"]
    for k in ("count", "total_volume_m3", "mean_volume_m3", "mean_rise_speed_m_s", "flux_m3_s"):
        assert k in s
    assert s["unvalidated_bundle"] is False and s["bundle"]["verdict"] == "PASS"
    assert s["shape_method"] == "cone" and s["shape_fits_failed"] <= 0.1 * s["count"] * N_FRAMES
    with open(run["out"] / "bubbles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == s["count"] >= 0.85 * N_BUBBLES
    assert {"id", "n_frames", "volume_m3", "equivalent_diameter_m", "rise_speed_m_s", "monocular"} <= set(rows[0])
    assert sum(float(r["volume_m3"]) for r in rows) == pytest.approx(s["total_volume_m3"], rel=1e-9)
    assert s["flux_tracked_m3_s"] == pytest.approx(s["total_volume_m3"] / s["duration_s"])
    # crossing flux against the truth: the bubbles whose true centre passes z = 0 during the sequence
    z = np.array([[b["centre_m"][2] for b in f["bubbles"]] for f in run["truth"]["per_frame"]])
    crossing = [b for b in run["truth"]["bubbles"] if z[0, b["id"]] < 0 <= z[-1, b["id"]]]
    assert len(crossing) >= 3
    true_flux = sum(b["volume_m3"] for b in crossing) / s["duration_s"]
    assert s["flux_m3_s"] == pytest.approx(true_flux, rel=0.1)
    assert s["flux_ml_s"] == pytest.approx(s["flux_m3_s"] * 1e6) and s["flux_ml_min"] == pytest.approx(
        s["flux_m3_s"] * 6e7)
    assert s["flux_crossing_count"] == len(crossing)
    true_total = sum(b["volume_m3"] for b in run["truth"]["bubbles"])
    assert abs(s["total_volume_m3"] / true_total - 1) < 0.25  # includes monocular guesses; see docs


def test_unvalidated_bundle_is_refused_unless_allowed(run, capsys):
    b = _bundle(run["dir"] / "unvalidated.json", validated=False)
    out = run["dir"] / "out-unval"
    assert main(["reconstruct", str(b), str(run["seq"]), "--out", str(out), "--no-progress"]) == 2
    assert "NOT_VALIDATED" in capsys.readouterr().err
    assert not out.exists()


def test_empty_sequence_and_black_camera_are_flagged(run, tmp_path, capsys):
    empty = tmp_path / "empty"
    assert main(["simulate-bubbles", "--bubbles", "0", "--frames", "3", "--out", str(empty), "--no-progress"]) == 0
    b = _bundle(tmp_path / "u.json", validated=False)
    out = tmp_path / "o1"
    assert main(["reconstruct", str(b), str(empty), "--out", str(out), "--allow-unvalidated",
                 "--no-progress"]) == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["count"] == 0 and any("empty" in f for f in s["flags"])
    assert s["unvalidated_bundle"] is True and any("NOT_VALIDATED" in f for f in s["flags"])
    assert "NOT VALIDATED" in capsys.readouterr().err
    # one camera black: every result monocular and flagged
    black = tmp_path / "black"
    shutil.copytree(run["seq"], black)
    for p in sorted((black / "cam1").glob("*.png"))[:N_FRAMES]:
        cv2.imwrite(str(p), np.zeros((1024, 1024), np.uint8))
    out = tmp_path / "o2"
    assert main(["reconstruct", str(run["bundle"]), str(black), "--out", str(out), "--no-progress"]) == 1
    s = json.loads((out / "summary.json").read_text())
    assert any("cam1" in f and "monocular" in f for f in s["flags"])
    assert s["count_stereo"] == 0 and s["count"] == s["count_monocular"] > 0
    # mono mode on the black camera: nothing, said so
    out = tmp_path / "o3"
    assert main(["reconstruct", str(run["bundle"]), str(black), "--out", str(out), "--cameras", "cam1",
                 "--no-progress"]) == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["count"] == 0 and any("cam1" in f and "nothing to reconstruct" in f for f in s["flags"])


def test_missing_sequence_is_a_clear_input_error(run, tmp_path, capsys):
    assert main(["reconstruct", str(run["bundle"]), str(tmp_path / "nope"), "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 2
    assert "nope" in capsys.readouterr().err


def test_wrong_bundle_is_flagged_or_refused(run, tmp_path, capsys):
    # same image size, other rig (dome ports, other geometry): the epipolar curves miss -> flagged
    vr = load_rig("bubblebox-deepsea")
    doc = make_bundle(vr.rig("water"), water=vr.water_index, method="test: wrong rig", operator="tester",
                      world=NOMINAL_WORLD)
    wrong = write_bundle(doc, tmp_path / "deepsea.json")
    out = tmp_path / "o"
    assert main(["reconstruct", str(wrong), str(run["seq"]), "--out", str(out), "--allow-unvalidated",
                 "--no-progress"]) == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["stereo_match_rate"] < 0.5 and any("wrong bundle" in f for f in s["flags"])
    assert run["summary"]["stereo_match_rate"] > 0.8
    # other image size: refused with the sizes named
    vr = load_rig("gopro-tank")
    doc = make_bundle(vr.rig("water"), water=vr.water_index, method="test: wrong rig", operator="tester",
                      world=NOMINAL_WORLD)
    gopro = write_bundle(doc, tmp_path / "gopro.json")
    capsys.readouterr()
    assert main(["reconstruct", str(gopro), str(run["seq"]), "--out", str(tmp_path / "o2"), "--allow-unvalidated",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "1280x720" in err and "wrong bundle" in err


def test_two_folders_with_fps(run, tmp_path):
    left, right = tmp_path / "L", tmp_path / "R"
    shutil.copytree(run["seq"] / "cam0", left, ignore=shutil.ignore_patterns("*.jsonl"))
    shutil.copytree(run["seq"] / "cam1", right, ignore=shutil.ignore_patterns("*.jsonl"))
    out = tmp_path / "o"
    assert main(["reconstruct", str(run["bundle"]), str(left), str(right), "--out", str(out), "--fps", "60",
                 "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["count"] == run["summary"]["count"]
    assert s["mean_rise_speed_m_s"] == pytest.approx(run["summary"]["mean_rise_speed_m_s"], rel=1e-6)


def test_pipeline_does_not_import_the_calibration_code():
    import subprocess
    import sys
    code = ("import sys, bubblebox_cal.cli.reconstruct, bubblebox_cal.reconstruction.pipeline, "
            "bubblebox_cal.bundle.loader; bad = [m for m in sys.modules if m.startswith(('bubblebox_cal.calibration', "
            "'bubblebox_cal.simulation', 'bubblebox_cal.calibration.intrinsics'))]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_camera_selection_and_mono_mode(run, tmp_path, capsys):
    out = tmp_path / "mono"
    assert main(["reconstruct", str(run["bundle"]), str(run["seq"]), "--out", str(out), "--cameras", "cam1",
                 "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "mono" and s["cameras"] == ["cam1"] and s["count"] == s["count_monocular"] > 0
    assert any("fixed pixel-to-mm" in n for n in s["notes"]) and not s["flags"]
    assert "NOTE: monocular mode" in capsys.readouterr().out
    with open(out / "bubbles.csv", newline="") as f:
        assert all(r["monocular"] == "true" for r in csv.DictReader(f))
    # an assumed distance 10 % larger scales every length by ~10 %: volumes by ~1.33
    out2 = tmp_path / "mono2"
    d = 1.1 * 0.206
    assert main(["reconstruct", str(run["bundle"]), str(run["seq"]), "--out", str(out2), "--cameras", "cam1",
                 "--mono-distance-m", str(d), "--no-progress"]) == 0
    s2 = json.loads((out2 / "summary.json").read_text())
    assert s2["count"] == s["count"]
    assert 1.2 < s2["mean_volume_m3"] / s["mean_volume_m3"] < 1.45
    # the pair order does not matter for what is measured
    out3 = tmp_path / "swap"
    assert main(["reconstruct", str(run["bundle"]), str(run["seq"]), "--out", str(out3), "--cameras", "cam1,cam0",
                 "--no-progress"]) == 0
    s3 = json.loads((out3 / "summary.json").read_text())
    assert s3["count"] == run["summary"]["count"]
    assert s3["total_volume_m3"] == pytest.approx(run["summary"]["total_volume_m3"], rel=0.01)
    capsys.readouterr()
    for bad in ("cam2", "cam0,cam0", "cam0,cam1,cam2"):
        assert main(["reconstruct", str(run["bundle"]), str(run["seq"]), "--out", str(tmp_path / "x"),
                     "--cameras", bad, "--no-progress"]) == 2
        assert "--cameras" in capsys.readouterr().err
    assert main(["reconstruct", str(run["bundle"]), str(run["seq"]), "--out", str(tmp_path / "x"),
                 "--mono-distance-m", "0.2", "--no-progress"]) == 2
    assert "--mono-distance-m" in capsys.readouterr().err
    for bad in ("0", "95", "x"):   # argparse usage errors: exit 2 with the option named
        with pytest.raises(SystemExit) as ex:
            main(["reconstruct", str(run["bundle"]), str(run["seq"]), "--out", str(tmp_path / "x"),
                  "--backlight-deg", bad, "--no-progress"])
        assert ex.value.code == 2 and "--backlight-deg" in capsys.readouterr().err
    # the halo correction: every size / cos(alpha / 2), volumes / cos^3
    out4 = tmp_path / "halo"
    assert main(["reconstruct", str(run["bundle"]), str(run["seq"]), "--out", str(out4), "--backlight-deg", "20",
                 "--no-progress"]) in (0, 1)
    s4 = json.loads((out4 / "summary.json").read_text())
    c = math.cos(math.radians(10.0))
    assert s4["halo_size_scale"] == pytest.approx(c, rel=1e-12) and s4["count"] == run["summary"]["count"]
    assert s4["total_volume_m3"] == pytest.approx(run["summary"]["total_volume_m3"] / c ** 3, rel=1e-6)


def test_dropout_frames_are_flagged_and_bridged(run, tmp_path):
    seq = tmp_path / "drop"
    shutil.copytree(run["seq"], seq)
    bg = int(np.median(cv2.imread(str(seq / "cam0" / "000000.png"), cv2.IMREAD_GRAYSCALE)))
    for cam in ("cam0", "cam1"):
        for f in (4, 5, 6, 7):
            cv2.imwrite(str(seq / cam / f"{f:06d}.png"), np.full((1024, 1024), bg, np.uint8))
    out = tmp_path / "o"
    assert main(["reconstruct", str(run["bundle"]), str(seq), "--out", str(out), "--no-progress"]) == 1
    s = json.loads((out / "summary.json").read_text())
    assert any("without any detection" in f and "4, 5, 6, 7" in f for f in s["flags"])
    rows = json.loads((out / "bubbles.json").read_text())["bubbles"]
    found = _associate(run["truth"], rows)
    assert len(found) >= 0.85 * N_BUBBLES
    assert all(len(v) == 1 for v in found.values()), "a bubble split at the dropout"
    assert s["track_fragments_joined"] >= 0.5 * len(found)


def test_auto_roi_moments_shape_and_plots_against_ground_truth(run):
    """The preprocessing stage (motion-heat-map ROI) and the second-moment size (the default, `run`, is the
    cone fit) through the CLI: sizes against the simulator's truth, ROI holding every true bubble, PNGs."""
    out = run["dir"] / "out-roi-cone"
    rc = main(["reconstruct", str(run["bundle"]), str(run["seq"]), "--out", str(out), "--roi", "auto",
               "--shape", "moments", "--no-progress"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["shape_method"] == "moments" and s["shape_fits_failed"] == 0
    x, y, w, h = s["preprocessing"]["cameras"]["cam0"]["roi_xywh"]
    assert w < 1024 and s["preprocessing"]["cameras"]["cam0"]["roi_auto"]
    # every true bubble centre lies inside the automatic ROI of cam0
    rig = load_rig("bubblebox-flatport").rig("water")
    C = np.array([b["centre_m"] for f in run["truth"]["per_frame"] for b in f["bubbles"]])
    px = rig.project("cam0", C)
    px = px[np.all(np.isfinite(px), 1)]
    assert np.all((px[:, 0] >= x) & (px[:, 0] < x + w) & (px[:, 1] >= y) & (px[:, 1] < y + h))
    rows = json.loads((out / "bubbles.json").read_text())["bubbles"]
    found = _associate(run["truth"], rows)
    assert len(found) / N_BUBBLES >= 0.85
    V = np.array([run["truth"]["bubbles"][k]["volume_m3"] for k in found])
    Vest = np.array([found[k][0]["volume_m3"] for k in found])
    assert np.median(np.abs(Vest / V - 1)) < 0.04
    assert abs(Vest.mean() / V.mean() - 1) < 0.04
    for name in ("size_distribution.png", "rise_speed.png", "tracks_3d.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list(out.glob("*heat*.png")), "the ROI heat map picture"
    assert s["flux_ml_min"] == pytest.approx(s["flux_m3_s"] * 6e7)
    assert sum(s["diameter_histogram"]["counts"]) + s["diameter_histogram"].get("outside_bins", 0) == s["count"]


def test_bad_roi_is_a_usage_error(run, capsys):
    out = run["dir"] / "out-badroi"
    assert main(["reconstruct", str(run["bundle"]), str(run["seq"]), "--out", str(out), "--roi", "1,2,3",
                 "--no-progress"]) == 2
    assert "--roi" in capsys.readouterr().err and not out.exists()


def test_bubbles_cut_by_a_given_roi_are_counted_not_measured(run):
    """A region of interest that cuts through the plumes (the left half of cam0's image): silhouettes touching
    its border are counted as cut and never sized, so the bubbles still measured keep true volumes."""
    out = run["dir"] / "out-roi-cut"
    x_cut = 512
    rc = main(["reconstruct", str(run["bundle"]), str(run["seq"]), "--out", str(out), "--roi",
               f"0,0,{x_cut},1024", "--no-progress", "--no-plots"])
    assert rc in (0, 1)
    s = json.loads((out / "summary.json").read_text())
    assert s["preprocessing"]["cameras"]["cam0"]["roi_xywh"] == [0, 0, x_cut, 1024]
    assert s["edge_rejected_detections"] > run["summary"]["edge_rejected_detections"]
    rows = json.loads((out / "bubbles.json").read_text())["bubbles"]
    found = _associate(run["truth"], rows)
    assert found, "bubbles left of the cut are still reconstructed"
    rig = load_rig("bubblebox-flatport").rig("water")
    for k, rs in found.items():
        # every stereo bubble found lies in the ROI of both cameras in the truth, and its volume is right
        C = np.array([f["bubbles"][k]["centre_m"] for f in run["truth"]["per_frame"]])
        assert np.median(rig.project("cam0", C)[:, 0]) < x_cut
        assert rs[0]["volume_m3"] == pytest.approx(run["truth"]["bubbles"][k]["volume_m3"], rel=0.06)


def test_two_worker_processes_give_the_same_result(run):
    """--workers 2: the per-frame work in two forked processes (each with its own ray cache) gives exactly the
    one-process result (the `run` fixture's), frame order and tracks included."""
    import subprocess
    import sys

    out = run["dir"] / "out-workers"
    # in a fresh process, as a user runs it: forking this (multi-threaded) pytest-xdist worker is not the
    # case to test
    code = "import sys; from bubblebox_cal.cli import main; sys.exit(main(sys.argv[1:]))"
    p = subprocess.run([sys.executable, "-c", code, "reconstruct", str(run["bundle"]), str(run["seq"]), "--out",
                        str(out), "--workers", "2", "--no-progress", "--no-plots"], capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == run["rc"], p.stderr
    rows = json.loads((out / "bubbles.json").read_text())["bubbles"]
    assert len(rows) == len(run["rows"]) and len(rows) > 0
    for a, b in zip(rows, run["rows"]):
        assert a["frames"] == b["frames"] and a["monocular"] == b["monocular"]
        np.testing.assert_allclose(a["path_m"], b["path_m"], rtol=0, atol=1e-12)
        assert a["volume_m3"] == pytest.approx(b["volume_m3"], rel=1e-12)
    with pytest.raises(SystemExit) as e:  # refused while parsing the arguments
        main(["reconstruct", str(run["bundle"]), str(run["seq"]), "--out", str(out / "bad"), "--workers", "0",
              "--no-progress"])
    assert e.value.code == 2 and not (out / "bad").exists()
