"""`bubblebox-cal housing`: --detections, the starting dome centre, explicit errors for missing / conflicting /
millimetre housing dimensions, and the verdict (findings) against the truth of a synthetic dome camera.

The session's images are blank placeholders; the board detections are the true projection through the dome
camera + 0.2 px noise (calib_scenes.observe), written as the detections file the command resumes from, so the
command runs end to end without rendering (rendered sessions: test_calibration_virtual_tank.py)."""
import json

import numpy as np
import pytest

import calib_scenes as S
from bubblebox_cal.calibration.board_detection import Detections, DetectorSettings
from bubblebox_cal.cli import main
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.dome import DomePort
from bubblebox_cal.io.camera_files import save_camera
from bubblebox_core.session import CameraInfo, SessionWriter, open_session

C_TRUE = np.array([0.0012, -0.0008, 0.0015])
TRUE = Camera(S.LENS, DomePort(C_TRUE, 0.05, 0.008, 1.49, 1.333))


def _session(root, det_path, n=16, seed=3, corrupt=()):
    """Blank-image session + the detections file of the truth. `corrupt`: frames whose last board row is pushed
    0.4 squares outwards (a grid running onto the board's border)."""
    rng = np.random.default_rng(seed)
    views, _ = S.observe({"cam0": TRUE}, {"cam0": np.eye(4)},
                         S.board_poses(n, rng, bisector_deg=0.0, tilt_sigma=0.35, spread=0.05), rng, noise_px=0.2)
    blank = np.zeros((S.LENS.height, S.LENS.width), np.uint8)
    with SessionWriter(root, [CameraInfo("cam0", S.LENS.width, S.LENS.height)], source="capture",
                       durable=False) as w:
        for v in views:
            w.write_frame("cam0", v.frame, blank)
    files = {r.frame: r.path.name for r in open_session(root).frames("cam0")}
    images = {}
    W = S.BOARD.inner_x
    for v in views:
        px = v.pixels.copy()
        if v.frame in corrupt:
            rows = v.ids // W
            last = rows == rows.max()
            prev = rows == rows.max() - 1
            step = px[last].mean(axis=0) - px[prev].mean(axis=0)
            px[last] += 0.4 * step
        images[v.frame] = {"file": files[v.frame], "status": "found", "ids": v.ids.tolist(),
                           "pixels": px.tolist()}
    Detections(S.BOARD, str(root), {"cam0": {"width": S.LENS.width, "height": S.LENS.height, "images": images}},
               DetectorSettings(), path=det_path).save()
    return views


@pytest.fixture(scope="module")
def dome_session(tmp_path_factory):
    d = tmp_path_factory.mktemp("dome")
    _session(d / "s", d / "det.json")
    save_camera(Camera(S.LENS), d / "air.camera.json")
    return d


def _run(capsys, d, *extra, out="o"):
    rc = main(["housing", str(d / "s"), "--target", S.BOARD.spec, "--intrinsics", str(d / "air.camera.json"),
               "--port", "dome", "--detections", str(d / "det.json"), "--out", str(d / out), "--json",
               *extra])
    cap = capsys.readouterr()
    return rc, (json.loads(cap.out) if rc != 2 and cap.out.strip() else None), cap.err


def test_housing_from_a_detections_file_recovers_the_dome_centre(dome_session, capsys):
    d = dome_session
    rc, doc, err = _run(capsys, d, "--dome-radius", "0.05", "--glass-thickness", "0.008",
                        "--dome-centre", "0.001:0:0.001")
    assert rc == 0, err
    c = np.asarray(doc["cameras"]["cam0"]["housing"]["centre"])
    assert np.linalg.norm(c - C_TRUE) < 0.1e-3
    assert doc["verdict"] == "OK" and doc["findings"] == []
    assert "residual length" in doc["rms_definition"]
    # 0.2 px per axis -> residual length ~0.2 sqrt(2)
    assert 0.2 < doc["rms_px"] < 0.36
    assert not (d / "s" / "detections.json").exists()  # never into the user's image folder
    assert doc["detections"] == str(d / "det.json")


def test_detections_default_to_the_output_folder(tmp_path, capsys):
    _session(tmp_path / "s", tmp_path / "o" / "detections.json", n=6)
    save_camera(Camera(S.LENS), tmp_path / "air.camera.json")
    rc = main(["housing", str(tmp_path / "s"), "--target", S.BOARD.spec, "--intrinsics",
               str(tmp_path / "air.camera.json"), "--port", "dome", "--dome-radius", "0.05", "--glass-thickness",
               "0.008", "--out", str(tmp_path / "o"), "--json"])
    assert rc in (0, 1), capsys.readouterr().err
    assert not (tmp_path / "s" / "detections.json").exists()
    assert (tmp_path / "o" / "detections.json").exists()


@pytest.mark.parametrize("args, words", [
    ([], ["--dome-radius", "--glass-thickness", "metres"]),
    (["--dome-radius", "0.05"], ["--glass-thickness"]),
    (["--dome-radius", "43.552", "--glass-thickness", "0.00375"], ["millimetres", "0.043552"]),
    (["--dome-radius", "0.043552", "--glass-thickness", "3.75"], ["millimetres", "0.00375"]),
    (["--dome-radius", "0.05", "--glass-thickness", "0.008", "--dome-centre", "1.2:0:-5"], ["outside the dome"]),
    (["--dome-radius", "0.05", "--glass-thickness", "0.008", "--dome-centre", "1:2"], ["X:Y:Z"]),
])
def test_missing_or_millimetre_dimensions_are_explained(dome_session, capsys, args, words):
    rc, _, err = _run(capsys, dome_session, *args)
    assert rc == 2 and "Traceback" not in err
    for w in words:
        assert w in err, (w, err)


def test_dimensions_conflicting_with_the_camera_files_dome(dome_session, capsys, tmp_path):
    d = dome_session
    save_camera(Camera(S.LENS, DomePort([0, 0, 0], 0.05, 0.008, 1.49, 1.333)), tmp_path / "dome.camera.json")
    base = ["housing", str(d / "s"), "--target", S.BOARD.spec, "--intrinsics", str(tmp_path / "dome.camera.json"),
            "--port", "dome", "--detections", str(d / "det.json"), "--out", str(tmp_path / "o"), "--json"]
    assert main(base + ["--dome-radius", "0.06"]) == 2
    err = capsys.readouterr().err
    assert "--dome-radius 0.06 conflicts" in err and "dome.camera.json" in err and "drop --dome-radius" in err
    assert main(base + ["--glass-thickness", "0.01"]) == 2
    assert "--glass-thickness" in capsys.readouterr().err
    # the same value as the file's is no conflict; the file's dome is the start
    assert main(base + ["--dome-radius", "0.05"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert np.linalg.norm(np.asarray(doc["cameras"]["cam0"]["housing"]["centre"]) - C_TRUE) < 0.1e-3


def test_flat_port_dimensions_missing_or_in_millimetres(dome_session, capsys):
    d = dome_session
    base = ["housing", str(d / "s"), "--target", S.BOARD.spec, "--intrinsics", str(d / "air.camera.json"),
            "--port", "flat", "--detections", str(d / "det.json"), "--out", str(d / "of")]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert "--distance" in err and "--glass-thickness" in err
    assert main(base + ["--distance", "20", "--glass-thickness", "0.01"]) == 2
    assert "millimetres" in capsys.readouterr().err
    assert main(base + ["--distance", "0.02", "--glass-thickness", "0.01", "--dome-centre", "0:0:0"]) == 2
    assert "--port dome" in capsys.readouterr().err


def test_bad_detections_in_a_few_images_are_a_warn_naming_them(tmp_path, capsys):
    """Three of 16 views whose last row runs onto the border (~2 % of the corners, several px off): WARN, RMS far
    above the noise, caused by a few images: those three."""
    bad = {2, 7, 11}
    _session(tmp_path / "s", tmp_path / "det.json", corrupt=bad)
    save_camera(Camera(S.LENS), tmp_path / "air.camera.json")
    rc = main(["housing", str(tmp_path / "s"), "--target", S.BOARD.spec, "--intrinsics",
               str(tmp_path / "air.camera.json"), "--port", "dome", "--dome-radius", "0.05", "--glass-thickness",
               "0.008", "--detections", str(tmp_path / "det.json"), "--out", str(tmp_path / "o"), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["verdict"] == "WARN"
    f = {x["code"]: x for x in doc["findings"]}
    assert "high-rms" in f and "bad detections in a few images" in f["high-rms"]["message"]
    files = {r.frame: r.path.name for r in open_session(tmp_path / "s").frames("cam0")}
    assert {i["image"] for i in f["high-rms"]["images"][:3]} == {f"cam0/{k} ({files[k]})" for k in bad}
    assert doc["trust"].startswith("undecided")


def test_iteration_limit_is_a_fail_with_its_message(dome_session, capsys, monkeypatch):
    """The solver's own evaluation limit, lowered to 4 here (the 41-minute real case is not a unit test): scipy
    stops with its message, the verdict is FAIL, exit 1, and the result is still written (nothing lost)."""
    from bubblebox_cal.calibration import adjustment

    solve = adjustment.Adjustment.solve
    monkeypatch.setattr(adjustment.Adjustment, "solve", lambda self, **kw: solve(self, **(kw | {"max_nfev": 4})))
    d = dome_session
    rc, doc, err = _run(capsys, d, "--dome-radius", "0.05", "--glass-thickness", "0.008",
                        "--dome-centre", "0.001:0:0.001", out="o-limit")
    assert rc == 1 and doc["verdict"] == "FAIL", err
    f = [x for x in doc["findings"] if x["code"] == "iteration-limit"]
    assert f and "maximum number of function evaluations" in f[0]["message"].lower()
    assert doc["trust"].startswith("undecided")
    assert json.loads((d / "o-limit" / "result.json").read_text())["verdict"] == "FAIL"
