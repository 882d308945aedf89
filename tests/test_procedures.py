"""The operating procedures (procedures/*.sh) run as a user would: on virtual-tank sessions, to a local box."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.simulation.board_sessions import simulate_session
from bubblebox_cal.simulation.rig_file import load_rig

ROOT = Path(__file__).resolve().parents[1]
TARGET = "charuco:10x7:0.020:0.015:DICT_5X5_100"


def run(script, *args):
    env = dict(os.environ, BUBBLEBOX_CAL=str(Path(sys.executable).parent / "bubblebox-cal"))
    return subprocess.run(["bash", str(ROOT / "procedures" / script), *map(str, args)], capture_output=True,
                          text=True, env=env, timeout=900)


@pytest.mark.xdist_group("procedures")
def test_tank_calibration_health_check_and_deploy(tmp_path):
    vrig = load_rig("bubblebox-flatport")
    board = parse_target(TARGET)
    simulate_session(tmp_path / "air", vrig, board, 14, seed=1, medium="air", housing="none", supersample=2,
                     progress=False, durable=False)
    water = simulate_session(tmp_path / "water", vrig, board, 18, seed=2, supersample=2, progress=False,
                             durable=False, reference="plumb")
    out = tmp_path / "cal"
    r = run("tank-calibration.sh", tmp_path / "air", tmp_path / "water", out, TARGET, "flat",
            water["reference_frame"], "plumb")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "tank calibration PASSED" in r.stdout
    doc = json.loads((out / "bundle" / "bundle.json").read_text()) if (out / "bundle").is_dir() else \
        json.loads((out / "bundle").read_text())
    assert doc["validation"]["verdict"] == "PASS"
    assert any(c["name"] == "kfold_holdout_px" and c["status"] == "PASS" for c in doc["validation"]["checks"])
    bundle = out / "bundle"
    r = run("field-health-check.sh", bundle, tmp_path / "water", TARGET)
    assert r.returncode == 0, r.stdout + r.stderr
    box = tmp_path / "box"
    r = run("deploy.sh", bundle, box)
    assert r.returncode == 1 and "--init" in r.stderr and not box.exists()  # not a store yet
    r = run("deploy.sh", bundle, box, "--init")
    assert r.returncode == 0, r.stdout + r.stderr
    assert (box / "active").exists()
    r = run("deploy.sh")
    assert r.returncode == 2
    # the chain goes on: bubbles through the same rig, reconstructed from the deployed bundle, graded by the truth
    assert doc["world"]["source"] == "reference-board"
    seq, rec = tmp_path / "bubbles", tmp_path / "rec"
    cal = [sys.executable, "-m", "bubblebox_cal"]
    subprocess.run(cal + ["simulate-bubbles", "--rig", "bubblebox-flatport", "--bubbles", "15", "--frames", "40",
                          "--seed", "4", "--out", str(seq), "--no-progress"], check=True, capture_output=True)
    p = subprocess.run(cal + ["reconstruct", str(box / "active"), str(seq), "--out", str(rec), "--no-progress",
                              "--no-plots"], capture_output=True, text=True)
    assert p.returncode in (0, 1), p.stderr
    s = json.loads((rec / "summary.json").read_text())
    truth = json.loads((seq / "ground_truth" / "bubbles.json").read_text())
    rows = [b for b in json.loads((rec / "bubbles.json").read_text())["bubbles"] if not b["monocular"]]
    assert s["up_source"] == "reference-board"
    assert s["mean_rise_speed_m_s"] == pytest.approx(truth["summary"]["mean_rise_speed_m_s"], rel=0.01)
    assert sum(b["volume_m3"] for b in rows) / len(rows) == pytest.approx(truth["summary"]["mean_volume_m3"],
                                                                          rel=0.03)
    z = [[b["centre_m"][2] for b in f["bubbles"]] for f in truth["per_frame"]]
    true_flux = sum(b["volume_m3"] for b in truth["bubbles"] if z[0][b["id"]] < 0 <= z[-1][b["id"]]) / s["duration_s"]
    assert s["flux_m3_s"] == pytest.approx(true_flux, rel=0.05)
    r = run("field-health-check.sh", box / "active", seq, "bubbles")
    assert r.returncode == 0, r.stdout + r.stderr
