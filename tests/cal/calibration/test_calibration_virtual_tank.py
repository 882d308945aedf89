"""End to end on the virtual tank: render a bubblebox-flatport session, then `bubblebox-cal stereo` (detect +
refractive stereo with housing refinement) from perturbed starting housings; compare with the renderer's truth."""
import json
import subprocess
import sys

import numpy as np
import pytest

from bubblebox_cal.bundle.loader import load_bundle
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.io.camera_files import save_camera
from bubblebox_cal.simulation.board_sessions import load_ground_truth, simulate_session
from bubblebox_cal.simulation.rig_file import load_rig

SPEC = "charuco:10x7:0.020:0.015:DICT_5X5_100"


@pytest.mark.xdist_group("virtual_tank_stereo")
def test_stereo_cli_on_a_rendered_flatport_session(tmp_path):
    sess = tmp_path / "session"
    simulate_session(sess, load_rig("bubblebox-flatport"), parse_target(SPEC), 16, seed=2, supersample=2,
                     progress=False, durable=False)
    gt = load_ground_truth(sess)
    rig = gt["rig"]
    files = []
    for k in rig.names:
        cam = rig.cameras[k]
        h = cam.housing.apply_update(np.r_[0.012, -0.010, 0.0015, np.zeros(len(cam.housing.param_names) - 3)])
        files.append(tmp_path / f"start_{k}.camera.json")
        save_camera(Camera(cam.lens, h), files[-1])
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "stereo", str(sess), "--target", SPEC,
                        "--cameras", ",".join(map(str, files)), "--refine-housings", "--out", str(out), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "result.json").read_text())
    assert res["rms_px"] < 0.5
    c0, c1 = rig.names
    truth = rig.camera_from_rig(c0) @ rig.rig_from_camera[c1]          # cam0_from_cam1
    est = np.asarray(res["rig_from_camera"][c1])                        # rig frame = cam0
    err = poses.invert(truth) @ est
    assert np.linalg.norm(err[:3, 3]) < 0.3e-3
    assert np.degrees(np.linalg.norm(poses.rt_from_matrix(err)[0])) < 0.05
    for k in rig.names:
        h, ht = res["cameras"][k]["housing"], rig.cameras[k].housing
        assert abs(h["distance"] - ht.distance) < 0.3e-3
        assert np.degrees(np.arccos(min(1.0, np.dot(h["normal"], ht.normal)))) < 0.2
    assert (out / "cam1.camera.json").exists() and (out / "residuals_cam0.png").exists()
    # the detections go into --out, never into the user's session folder (issue 21)
    assert (out / "detections.json").exists() and not (sess / "detections.json").exists()
    # the camera parameters' covariance travels into result.json and through `bundle import --rig` into the
    # bundle (issue 19: the reconstruction's error bars): the pose block of cam1 and the housings, with the
    # standard deviations the adjustment reports for them
    cov = res["calibration_covariance"]
    names = [(p["camera"], p["block"], p["name"]) for p in cov["parameters"]]
    assert ("cam1", "pose", "tx") in names and ("cam0", "housing", "distance") in names
    sd = np.sqrt(np.diag(np.asarray(cov["covariance"])))
    assert sd[names.index(("cam1", "pose", "tx"))] == pytest.approx(res["parameters"]["camera_pose[cam1].tx"]["std"])
    assert 0 < sd[names.index(("cam1", "pose", "tx"))] < 0.3e-3
    b = tmp_path / "bundle.json"
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "bundle", "import", "--camera", f"cam0={out / 'cam0.camera.json'}",
                        "--camera", f"cam1={out / 'cam1.camera.json'}", "--rig", str(out / "result.json"), "--out", str(b)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert load_bundle(b, allow_unvalidated=True).info.calibration_covariance == cov
