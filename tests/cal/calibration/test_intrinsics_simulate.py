"""A real virtual-tank in-air session (`bubblebox-cal simulate`, 90-degree rig, bare lenses) through
`bubblebox-cal intrinsics`, both backends, against the session's own ground truth."""
import json

import numpy as np
import pytest

from bubblebox_cal.calibration.board_detection import Detections
from bubblebox_cal.cli import main
from bubblebox_cal.simulation.board_sessions import load_ground_truth

SPEC = "charuco:10x7:0.030:0.022:DICT_5X5_100"


@pytest.fixture(scope="module")
def inair(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "inair"
    assert main(["simulate", "--rig", "bubblebox-deepsea", "--medium", "air", "--housing", "none", "--target",
                 SPEC, "--poses", "12", "--supersample", "1", "--out", str(out), "--no-progress"]) == 0
    return out, load_ground_truth(out)


@pytest.mark.xdist_group("ti_sim")
@pytest.mark.parametrize("backend", ["opencv", "mrcal"])
def test_inair_session_intrinsics_match_truth(inair, tmp_path, capsys, backend):
    session, gt = inair
    det = tmp_path / "det.json"
    rc = main(["intrinsics", str(session), "--target", SPEC, "--backend", backend, "--model", "OPENCV",
               "--out", str(tmp_path / "cal"), "--detections", str(det), "--no-plots", "--no-progress",
               "--workers", "1", "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    for cam in ("cam0", "cam1"):
        true_params = next(c for c in gt["rig_json"]["cameras"] if c["name"] == cam)["lens"]["parameters"]
        fx, fy, cx, cy = doc["cameras"][cam]["lens"]["parameters"][:4]
        t = np.asarray(true_params)[:4]
        assert abs(fx / t[0] - 1) < 5e-4 and abs(fy / t[1] - 1) < 5e-4, (cam, fx, fy, t)
        assert abs(cx - t[2]) < 0.3 and abs(cy - t[3]) < 0.3, (cam, cx, cy, t)
        assert doc["cameras"][cam]["rms_px_per_axis"] < 0.1
    # detected corners are where the renderer put them, except a few in views > 60 deg oblique, where
    # OpenCV's ChArUco interpolation is off by up to ~3 px (outlier rejection removes them from the fit);
    # edge-on views are explained, not blamed on the spec
    d = Detections.load(det)
    for cam in ("cam0", "cam1"):
        err = []
        for f, (ids, px) in d.observations(cam).items():
            truth = gt["frames"][f]["cameras"][cam]
            assert truth["visible"][ids].all()
            err.append(np.linalg.norm(px - truth["corners_px"][ids], axis=1))
        err = np.concatenate(err)
        assert np.median(err) < 0.1 and np.mean(err > 1.0) < 0.02, cam
        for f, status, reason in d.problems(cam):
            assert "spec" not in reason, reason
