"""End to end on refractive images: a virtual-tank session of the flat-port Bubble Box (rendered by the
virtual tank, independent of this package), detected by `detection`, validated with the bundle gates. The
ground-truth rig passes; the same rig with cam1 rotated by 0.5 degrees fails."""
import json
import subprocess
import sys

import numpy as np

from bubblebox_cal.bundle import load_bundle
from bubblebox_cal.bundle.format import make_bundle, write_bundle
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.geometry.rig import Rig
from bubblebox_cal.simulation.board_sessions import load_ground_truth, simulate_session
from bubblebox_cal.simulation.rig_file import load_rig
from bundle_helpers import rot

BOARD = "charuco:10x7:0.030:0.022:DICT_5X5_100"


def validate(*args):
    return subprocess.run([sys.executable, "-m", "bubblebox_cal", "validate", *map(str, args), "--json"],
                          capture_output=True, text=True, timeout=300)


def test_flatport_session_validates_the_true_rig_only(tmp_path):
    s = tmp_path / "session"
    simulate_session(s, load_rig("bubblebox-flatport"), parse_target(BOARD), 16, seed=0, supersample=1,
                     progress=False, durable=False)
    rig = load_ground_truth(s)["rig"]
    assert all(c.housing is not None and c.housing.kind == "flat" for c in rig.cameras.values())
    n = rig.cameras["cam0"].housing.outer_index
    good = tmp_path / "true.json"
    write_bundle(make_bundle(rig, water=n, method="virtual-tank ground truth"), good)
    r = validate(good, "--session", s, "--target", BOARD)
    v = json.loads(r.stdout)
    assert r.returncode == 0 and v["verdict"] == "PASS", r.stdout + r.stderr
    assert v["data"]["triangulated"] >= 100
    assert max(c["value"] for c in v["checks"] if c["name"] == "reprojection_rms_px") < 0.2
    assert load_bundle(good).verdict == "PASS"
    # the detections beside the bundle validated, never in the session folder (issue 21)
    assert (tmp_path / "detections.json").exists() and not (s / "detections.json").exists()
    T = rig.rig_from_camera["cam1"].copy()
    T[:3, :3] = T[:3, :3] @ rot([0, 1, 0], 0.5)
    bad = tmp_path / "b" / "rotated.json"
    write_bundle(make_bundle(Rig(rig.cameras, {"cam0": rig.rig_from_camera["cam0"], "cam1": T}), water=n,
                             method="test"), bad)
    r = validate(bad, "--session", s, "--target", BOARD, "--no-write")
    v = json.loads(r.stdout)
    assert r.returncode == 1 and v["verdict"] == "FAIL"
    assert sorted(p.name for p in bad.parent.iterdir()) == ["rotated.json"]  # --no-write: nothing written
    failed = {c["name"] for c in v["checks"] if c["status"] == "FAIL"}
    assert {"reprojection_rms_px", "scale_error"} <= failed
    assert np.isfinite(v["checks"][0]["value"])
