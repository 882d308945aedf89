"""The world frame from the tank to the bubbles, on the virtual tank (flat-port Bubble Box).

The bundle's rig is the true rig expressed in camera 0's frame (what a calibration produces: docs/calibration.md);
everything else is done as a user would: the world frame from a reference board view detected in the rendered
calibration session, validation against that session, deploy, reconstruction from the deployed bundle. Truth
(renderer ground truth) is used only to grade the results.
"""
import json

import numpy as np
import pytest

from bubblebox_cal.bundle import canonical
from bubblebox_cal.bundle.format import make_bundle, read_bundle, with_validation, write_bundle
from bubblebox_cal.cli import main
from bubblebox_cal.geometry.poses import invert
from bubblebox_cal.io.camera_files import save_camera
from bubblebox_cal.simulation.board_sessions import simulate_session
from bubblebox_cal.simulation.rig_file import load_rig

SPEC = "charuco:10x7:0.020:0.015:DICT_5X5_100"
pytestmark = pytest.mark.xdist_group("world-frame")


def _angle_deg(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


@pytest.fixture(scope="module")
def tank(tmp_path_factory):
    from bubblebox_cal.calibration.targets import parse_target

    d = tmp_path_factory.mktemp("world")
    vr = load_rig("bubblebox-flatport")
    true = vr.rig("water")
    s = simulate_session(d / "water", vr, parse_target(SPEC), 4, seed=2, medium="water", supersample=2,
                         overwrite=True, progress=False, durable=False, reference="plumb")
    cam0_from_rig = invert(true.rig_from_camera["cam0"])      # the tank's rig frame is the world
    for k, c in true.cameras.items():
        save_camera(c, d / f"{k}.camera.json")
    (d / "RIG.json").write_text(json.dumps(
        {"rig_from_camera": {k: (cam0_from_rig @ T).tolist() for k, T in true.rig_from_camera.items()}}))
    imp = ["bundle", "import", "--camera", f"cam0={d}/cam0.camera.json", "--camera", f"cam1={d}/cam1.camera.json",
           "--rig", str(d / "RIG.json")]
    seq = d / "seq"
    assert main(["simulate-bubbles", "--rig", "bubblebox-flatport", "--bubbles", "15", "--frames", "40", "--seed",
                 "4", "--out", str(seq), "--no-progress"]) == 0
    truth = json.loads((seq / "ground_truth" / "bubbles.json").read_text())
    # true up in the bundle's (camera 0) frame: the world +z axis seen from camera 0
    up_true = (cam0_from_rig @ np.asarray(truth["world_from_rig"], float))[:3, :3] @ [0, 0, 1.0]
    return {"d": d, "imp": imp, "session": d / "water", "ref": s["reference_frame"], "seq": seq, "truth": truth,
            "up_true": up_true}


def _validated(tank, out, *extra):
    assert main(tank["imp"] + ["--out", str(out), *extra]) == 0
    assert main(["validate", str(out), "--session", str(tank["session"]), "--target", SPEC]) == 0
    # bundle import --world-board and validate keep their detections beside the bundle, never in the session
    assert not (tank["session"] / "detections.json").exists() and (out / "detections.json").exists()
    return out


def _true_crossing_flux(truth, duration_s):
    z = np.array([[b["centre_m"][2] for b in f["bubbles"]] for f in truth["per_frame"]])
    return sum(b["volume_m3"] for b in truth["bubbles"] if z[0, b["id"]] < 0 <= z[-1, b["id"]]) / duration_s


def test_reference_board_world_frame_to_deployed_bundle_to_bubbles(tank, tmp_path):
    b = _validated(tank, tmp_path / "bundle", "--session", str(tank["session"]), "--target", SPEC,
                   "--world-board", str(tank["ref"]), "--world-board-mount", "plumb")
    doc, _ = read_bundle(b)
    w = doc["world"]
    assert w["source"] == "reference-board" and w["details"]["frame"] == tank["ref"]
    assert _angle_deg(np.asarray(w["world_from_rig"])[2, :3], tank["up_true"]) < 0.05
    assert w["up_sigma_deg"] is not None and w["up_sigma_deg"] < 0.05
    assert doc["validation"]["verdict"] == "PASS"
    box = tmp_path / "box"
    assert main(["deploy", str(b), "--to", str(box), "--init"]) == 0  # a new box store
    out = tmp_path / "rec"
    assert main(["reconstruct", str(box / "active"), str(tank["seq"]), "--out", str(out), "--no-progress",
                 "--no-plots"]) in (0, 1)
    s = json.loads((out / "summary.json").read_text())
    rows = json.loads((out / "bubbles.json").read_text())["bubbles"]
    t = tank["truth"]["summary"]
    assert s["up_source"] == "reference-board" and _angle_deg(s["up_in_rig"], tank["up_true"]) < 0.05
    assert s["mean_rise_speed_m_s"] == pytest.approx(t["mean_rise_speed_m_s"], rel=0.01)
    stereo = [r["volume_m3"] for r in rows if not r["monocular"]]
    assert len(stereo) == len(tank["truth"]["bubbles"])
    assert np.mean(stereo) == pytest.approx(t["mean_volume_m3"], rel=0.03)
    assert s["flux_m3_s"] == pytest.approx(_true_crossing_flux(tank["truth"], s["duration_s"]), rel=0.05)
    assert s["up_deviation_deg"] < s["up_deviation_threshold_deg"]
    assert not any("off the bundle's vertical" in f for f in s["flags"])


def test_without_world_frame_refused_then_up_auto(tank, tmp_path, capsys):
    b = _validated(tank, tmp_path / "bundle")
    assert read_bundle(b)[0]["world"]["source"] == "unknown"
    out = tmp_path / "rec"
    capsys.readouterr()
    assert main(["reconstruct", str(b), str(tank["seq"]), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--up X,Y,Z" in err and "--world-from-rig" in err and "--world-board" in err and "--up auto" in err
    assert not out.exists()
    assert main(["reconstruct", str(b), str(tank["seq"]), "--out", str(out), "--no-progress", "--no-plots",
                 "--up", "auto"]) == 1   # flagged: the vertical is an estimate
    s = json.loads((out / "summary.json").read_text())
    assert s["up_source"] == "estimated-from-bubbles" and s["up_sigma_deg"] > 0
    assert _angle_deg(s["up_in_rig"], tank["up_true"]) < 1.0
    assert any("vertical estimated from the bubbles" in f for f in s["flags"])
    assert s["mean_rise_speed_m_s"] == pytest.approx(tank["truth"]["summary"]["mean_rise_speed_m_s"], rel=0.01)


def test_up_and_world_from_rig_given_at_import(tank, tmp_path):
    down = -np.asarray(tank["up_true"])
    b = tmp_path / "given"
    assert main(tank["imp"] + ["--out", str(b), "--up", ",".join(f"{x:.9f}" for x in tank["up_true"])]) == 0
    w = read_bundle(b)[0]["world"]
    assert w["source"] == "given" and _angle_deg(np.asarray(w["world_from_rig"])[2, :3], tank["up_true"]) < 1e-6
    # origin where the in-water optical axes meet: the corridor centre of the preset, within a few mm
    cam0_from_world = np.linalg.inv(np.asarray(w["world_from_rig"]))
    vr = load_rig("bubblebox-flatport").rig("water")
    centre_cam0 = invert(vr.rig_from_camera["cam0"])[:3, 3]
    assert np.linalg.norm(cam0_from_world[:3, 3] - centre_cam0) < 0.01
    f = tmp_path / "W.json"
    W = np.asarray(w["world_from_rig"])
    W[:3] = np.diag([-1.0, 1, -1]) @ W[:3]   # world x and z flipped: still rigid, up is now down
    f.write_text(json.dumps({"world_from_rig": W.tolist()}))
    assert main(tank["imp"] + ["--out", str(tmp_path / "flipped"), "--world-from-rig", str(f)]) == 0
    flipped = read_bundle(tmp_path / "flipped")[0]
    assert _angle_deg(np.asarray(flipped["world"]["world_from_rig"])[2, :3], down) < 1e-6
    assert any(i["kind"] == "world-from-rig" for i in flipped["provenance"]["inputs"])
    assert flipped["provenance"]["history"][0]["event"] == "created"


def test_health_true_bundle_passes_turned_camera_fails(tank, tmp_path, capsys):
    from bubblebox_cal.bundle.loader import load_bundle

    b = _validated(tank, tmp_path / "bundle", "--session", str(tank["session"]), "--target", SPEC,
                   "--world-board", str(tank["ref"]))
    capsys.readouterr()
    assert main(["health", "--json", str(b), str(tank["seq"])]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["verdict"] == "PASS" and r["matched_observations"] >= 100
    for k in ("verdict", "epipolar_rms_px", "epipolar_rms_mm", "matched_fraction", "up_deviation_deg",
              "n_bubbles", "thresholds"):
        assert k in r
    # camera 1 turned 0.3 deg about its vertical image axis
    doc, _ = read_bundle(b)
    a = np.radians(0.3)
    R = np.array([[np.cos(a), 0, np.sin(a), 0], [0, 1, 0, 0], [-np.sin(a), 0, np.cos(a), 0], [0, 0, 0, 1]])
    rig = load_bundle(b)
    from bubblebox_cal.geometry.rig import Rig

    turned = Rig(dict(rig.cameras), {"cam0": rig.rig_from_camera["cam0"], "cam1": rig.rig_from_camera["cam1"] @ R})
    bad = make_bundle(turned, water=doc["water"], method="test: turned camera", world=doc["world"])
    bad = write_bundle(with_validation(bad, doc["validation"]), tmp_path / "turned.json")
    assert main(["health", "--json", str(bad), str(tank["seq"])]) == 1
    r = json.loads(capsys.readouterr().out)
    assert r["verdict"] == "FAIL", r


def test_bad_input_exit_2_named_field_nothing_written(tank, tmp_path, capsys):
    out = tmp_path / "b"
    f = tmp_path / "W.json"
    f.write_text(json.dumps({"world_from_rig": (2 * np.eye(4)).tolist()}))
    cases = [(["--world-from-rig", str(f)], "not a rigid transform"),
             (["--up", "0,0,0"], "non-zero length"), (["--up", "nan,0,1"], "finite"),
             (["--up", "1,2"], "three numbers"),
             (["--session", str(tank["session"]), "--target", SPEC, "--world-board", "99"], "no board view"),
             (["--world-board", "0"], "--target")]
    for extra, words in cases:
        capsys.readouterr()
        assert main(tank["imp"] + ["--out", str(out), *extra]) == 2, extra
        err = capsys.readouterr().err
        assert words in err, (extra, err)
        assert not out.exists()
    # too few bubbles for --up auto and for health: how many are needed is named
    few = tmp_path / "few"
    assert main(["simulate-bubbles", "--rig", "bubblebox-flatport", "--bubbles", "2", "--frames", "6", "--out",
                 str(few), "--no-progress"]) == 0
    b = _validated(tank, tmp_path / "nb")
    rec = tmp_path / "rec"
    capsys.readouterr()
    assert main(["reconstruct", str(b), str(few), "--out", str(rec), "--up", "auto", "--no-progress"]) == 2
    assert "needs at least 8 stereo tracks" in capsys.readouterr().err and not rec.exists()
    assert main(["health", str(b), str(few)]) == 2
    assert "at least 100 matched" in capsys.readouterr().err


def test_v1_bundle_migrates_with_world_unknown(tmp_path):
    vr = load_rig("bubblebox-flatport")
    doc = with_validation(make_bundle(vr.rig("water"), water=vr.water_index, method="test"),
                          {"verdict": "PASS", "reason": "test", "checks": [], "validated_utc": "2026-01-01T00:00:00Z",
                           "profile": {"name": "test"}})
    v1 = {k: v for k, v in doc.items() if k not in ("world", "checksum")}
    v1["version"] = 1
    v1["checksum"] = {"algorithm": "sha256", "canonicalization": canonical.CANONICALIZATION,
                      "sha256": canonical.content_sha256(v1)}
    (tmp_path / "v1.json").write_text(json.dumps(v1))
    got, _ = read_bundle(tmp_path / "v1.json")
    assert got["version"] == 2 and got["world"]["world_from_rig"] is None and got["world"]["source"] == "unknown"
    assert got["validation"]["verdict"] == "PASS"
    assert got["provenance"]["history"][-1]["event"] == "migrated"


def test_field_health_check_procedure_takes_bubble_footage(tank, tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    b = _validated(tank, tmp_path / "bundle", "--session", str(tank["session"]), "--target", SPEC,
                   "--world-board", str(tank["ref"]))
    root = Path(__file__).resolve().parents[3]
    env = dict(os.environ, BUBBLEBOX_CAL=str(Path(sys.executable).parent / "bubblebox-cal"))
    r = subprocess.run(["bash", str(root / "procedures" / "field-health-check.sh"), str(b), str(tank["seq"]),
                        "bubbles"], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "PASS" in r.stdout
