"""Bad input never becomes silently wrong data or a traceback: each case below once did one or the other."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from bubblebox_cal.bundle import load_bundle
from bubblebox_cal.bundle.errors import BundleError
from bubblebox_cal.bundle.format import make_bundle, seal, with_validation, write_bundle
from bubblebox_cal.io.calibmar import CameraFileError, read_calibmar, write_calibmar
from bundle_helpers import stereo_rig

CAL = [sys.executable, "-m", "bubblebox_cal"]
CTRL = [sys.executable, "-m", "bubblebox_ctrl"]


def run(cmd, *args, check=None):
    p = subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True, timeout=120)
    if check is not None:
        assert p.returncode == check, p.stdout + p.stderr
    assert "Traceback" not in p.stderr, p.stderr
    return p


def passed(name="A"):
    doc = make_bundle(stereo_rig(), water=1.0, method="test", bundle_id=name)
    return with_validation(doc, {"verdict": "PASS", "reason": "test", "checks": [],
                                 "validated_utc": "2026-01-01T00:00:00Z", "profile": {"name": "test"}})


# ------------------------------------------------------------------------------------------- RIG.json
def _cameras(tmp_path):
    rig = stereo_rig()
    for n, c in rig.cameras.items():
        write_calibmar(c, tmp_path / f"{n}.yaml")
    return rig, ["--camera", tmp_path / "cam0.yaml", "--camera", tmp_path / "cam1.yaml"]


@pytest.mark.parametrize("keys", [["cam0_typo", "cam1"], ["cam1", "cam2"], ["cam0"], ["cam0", "cam1", "cam2"]])
def test_rig_json_poses_are_matched_by_name(tmp_path, keys):
    rig, cams = _cameras(tmp_path)
    T = rig.rig_from_camera["cam1"].tolist()
    (tmp_path / "rig.json").write_text(json.dumps({"rig_from_camera": {k: T for k in keys}}))
    r = run(CAL, "bundle", "import", *cams, "--rig", tmp_path / "rig.json", "--out", tmp_path / "b.json",
            "--water-index", "1.0", check=2)
    assert "matched by name" in r.stderr and str(tmp_path / "rig.json") in r.stderr
    assert not (tmp_path / "b.json").exists()


def test_rig_json_by_name_in_any_order_and_nan_refused(tmp_path):
    rig, cams = _cameras(tmp_path)
    T = {n: rig.rig_from_camera[n].tolist() for n in ("cam1", "cam0")}  # file order differs from camera order
    (tmp_path / "rig.json").write_text(json.dumps({"rig_from_camera": T}))
    run(CAL, "bundle", "import", *cams, "--rig", tmp_path / "rig.json", "--out", tmp_path / "b.json",
        "--water-index", "1.0", check=0)
    b = load_bundle(tmp_path / "b.json", allow_unvalidated=True)
    np.testing.assert_array_equal(b.rig_from_camera["cam1"], rig.rig_from_camera["cam1"])
    T["cam1"][0][3] = float("nan")
    (tmp_path / "rig.json").write_text(json.dumps({"rig_from_camera": T}))
    r = run(CAL, "bundle", "import", *cams, "--rig", tmp_path / "rig.json", "--out", tmp_path / "c.json",
            "--water-index", "1.0", check=2)
    assert "rig_from_camera[cam1]" in r.stderr and "non-finite" in r.stderr
    assert not (tmp_path / "c.json").exists()


# ------------------------------------------------------------------------------------------- bundles
def test_two_cameras_with_one_name_are_refused(tmp_path):
    doc = passed()
    doc["rig"]["cameras"][1]["name"] = "cam0"
    write_bundle(seal(doc), tmp_path / "dup.json")  # hand-resealed: the checksum is right
    with pytest.raises(BundleError, match="'cam0' is used twice"):
        load_bundle(tmp_path / "dup.json")
    r = run(CAL, "bundle", "show", tmp_path / "dup.json", check=2)
    assert "used twice" in r.stderr


def test_deeply_nested_json_is_an_input_error(tmp_path):
    f = tmp_path / "deep.json"
    f.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(BundleError, match="nested too deeply"):
        load_bundle(f)
    r = run(CAL, "bundle", "show", f, check=2)
    assert "nested too deeply" in r.stderr and str(f) in r.stderr
    f.write_text('{"format": "bubblebox-calibration-bundle", "version": 1, "x": ' + "[" * 100000 + "]" * 100000 + "}")
    run(CAL, "bundle", "show", f, check=2)


def test_reconstruct_advice_fits_the_bundle(tmp_path):
    fail = with_validation(passed(), {"verdict": "FAIL", "reason": "test FAIL", "checks": [],
                                      "validated_utc": "2026-01-01T00:00:00Z", "profile": {"name": "test"}})
    write_bundle(fail, tmp_path / "fail.json")
    (tmp_path / "seq").mkdir()
    r = run(CAL, "reconstruct", tmp_path / "fail.json", tmp_path / "seq", "--out", tmp_path / "o", check=2)
    assert "FAILED validation" in r.stderr and "does not apply" in r.stderr and "or pass --allow" not in r.stderr
    write_bundle(passed(), tmp_path / "ok.json")
    (tmp_path / "bad.json").write_text((tmp_path / "ok.json").read_text().replace("1200.0", "1200.5", 1))
    r = run(CAL, "reconstruct", tmp_path / "bad.json", tmp_path / "seq", "--out", tmp_path / "o", check=2)
    assert "SHA-256" in r.stderr and "allow-unvalidated" not in r.stderr
    write_bundle(make_bundle(stereo_rig(), water=1.0, method="test"), tmp_path / "nv.json")
    r = run(CAL, "reconstruct", tmp_path / "nv.json", tmp_path / "seq", "--out", tmp_path / "o", check=2)
    assert "NOT_VALIDATED" in r.stderr and "--allow-unvalidated" in r.stderr and "=True" not in r.stderr


# ------------------------------------------------------------------------------------------- camera files
@pytest.mark.parametrize("value", [".inf", "-.inf", ".nan", "1e400", "640.5", "'640'", "[640]"])
def test_calibmar_size_that_is_not_an_integer(tmp_path, value):
    f = tmp_path / "c.yaml"
    write_calibmar(stereo_rig().cameras["cam0"], f)
    f.write_text(f.read_text().replace("width: 1280", f"width: {value}"))
    with pytest.raises(CameraFileError, match=r"c\.yaml: field 'width' must be a positive integer"):
        read_calibmar(f)


def test_correspondence_items_are_checked(tmp_path):
    from bubblebox_cal.calibration.correspondences import CorrespondenceError, load_correspondences
    cam = stereo_rig().cameras["cam0"].to_dict()
    good = {"camera": "cam0", "frame": 0, "pixels": [[1, 2]] * 4, "points": [[0, 0, 0]] * 4}
    cases = {"images[1] must be an object": [good, 5],
             "images[0]: field 'frame' must be an integer": [dict(good, frame="x")],
             "images[0]: 'pixels' must be": [dict(good, pixels={"u": 1})]}
    for msg, images in cases.items():
        f = tmp_path / "c.json"
        f.write_text(json.dumps({"format": "bubblebox-correspondences", "version": 1, "cameras": {"cam0": cam},
                                 "images": images}))
        with pytest.raises(CorrespondenceError) as e:
            load_correspondences(f)
        assert str(f) in str(e.value) and msg in str(e.value), e.value


# ------------------------------------------------------------------------------------------- observations
def _obs_file(tmp_path, obs):
    f = tmp_path / "obs.json"
    f.write_text(json.dumps({"observations": obs, "target": "checkerboard:9x6:0.02"}))
    return f


@pytest.mark.parametrize("obs, msg", [
    ({"cam0": {"0": {"ids": [0, 1, 2], "pixels": [[1, 2], [3, 4]]}}}, "3 ids but 2 pixels"),
    ([1, 2], "field 'observations' must be an object"),
    ({"cam0": [1]}, "observations.cam0 must be an object"),
    ({"cam0": {"zero": {"ids": [0], "pixels": [[1, 2]]}}}, "frame key must be an integer"),
    ({"cam0": {"0": {"ids": [0.5], "pixels": [[1, 2]]}}}, "'ids' must be non-negative integers"),
    ({"cam0": {"0": {"ids": [-1], "pixels": [[1, 2]]}}}, "'ids' must be non-negative integers"),
    ({"cam0": {"0": {"ids": [54], "pixels": [[1, 2]]}}, "cam1": {}}, "corner id 54 does not exist"),
    ({"cam0": {"0": {"ids": [1, 1], "pixels": [[1, 2], [1, 2]]}}}, "repeats a corner id"),
])
def test_malformed_observations(tmp_path, obs, msg):
    write_bundle(passed(), tmp_path / "b.json")
    before = (tmp_path / "b.json").read_bytes()
    r = run(CAL, "validate", tmp_path / "b.json", "--observations", _obs_file(tmp_path, obs), check=2)
    assert msg in r.stderr and "obs.json" in r.stderr
    assert (tmp_path / "b.json").read_bytes() == before


def test_nan_pixels_are_dropped_and_named(tmp_path):
    """A NaN corner is not counted (not in coverage, not triangulated) and the output names it."""
    from bubblebox_cal.bundle.validation import validate_observations
    from bubblebox_cal.calibration.targets import parse_target
    from bubblebox_cal.cli.validate import _observations_file
    from bubblebox_cal.geometry.rig import Rig
    rig = stereo_rig()
    board = parse_target("checkerboard:9x6:0.02")
    P = board.corner_points()
    T = np.eye(4)
    T[:3, 3] = [-0.08, -0.05, 0.3]
    obs = {}
    for n in rig.names:
        X = (np.linalg.inv(rig.rig_from_camera[n]) @ T @ np.c_[P, np.ones(len(P))].T).T[:, :3]
        obs[n] = {"0": {"ids": list(range(len(P))), "pixels": rig.cameras[n].project(X).tolist()}}
    obs["cam1"]["0"]["pixels"][7] = [float("nan"), 3.0]
    f = _obs_file(tmp_path, obs)
    parsed, _, warnings = _observations_file(f)
    assert warnings == [f"{f}: observations.cam1.0: dropped corner id(s) [7] with non-finite pixels"]
    assert 7 not in parsed["cam1"][0][0] and len(parsed["cam1"][0][0]) == len(P) - 1
    v = validate_observations(Rig(rig.cameras, rig.rig_from_camera), parsed, board)
    assert v["data"]["corner_pairs"] == len(P) - 1
    write_bundle(passed(), tmp_path / "b.json")
    r = run(CAL, "validate", tmp_path / "b.json", "--observations", f, "--no-write", "--json")
    assert r.returncode in (0, 1)
    assert json.loads(r.stdout)["session"]["warnings"] == warnings
    r = run(CAL, "validate", tmp_path / "b.json", "--observations", f, "--no-write")
    assert "dropped corner id(s) [7]" in r.stdout


# ------------------------------------------------------------------------------------------- sessions
def _session(root, n=3, size=(64, 48)):
    from bubblebox_core.session import CameraInfo, SessionWriter
    with SessionWriter(root, [CameraInfo("cam0", *size), CameraInfo("cam1", *size)], source="test",
                       durable=False) as w:
        for f in range(n):
            for c in ("cam0", "cam1"):
                w.write_frame(c, f, np.full(size[::-1], 100 + f, np.uint8))
    return root


def test_session_info_reports_missing_files(tmp_path):
    s = _session(tmp_path / "s")
    r = run(CTRL, "session-info", s, check=0)
    assert "MISSING" not in r.stdout
    (s / "cam1" / "000001.png").unlink()
    r = run(CTRL, "session-info", s, "--json", check=1)
    doc = json.loads(r.stdout)
    assert doc["cameras"] == {"cam0": 3, "cam1": 2}
    assert any("cam1/000001.png" in m for m in doc["missing"])
    assert any("manifest says 3 frames were written, 2 are on disk" in m for m in doc["missing"])
    r = run(CAL, "detect", s, "--target", "checkerboard:9x6:0.02", "--workers", "1", "--no-progress", "--json",
            "--out", s.parent / "det.json", check=0)
    assert any("cam1/000001.png" in m for m in json.loads(r.stdout)["missing_files"])
    import shutil
    shutil.rmtree(s / "cam0")
    r = run(CTRL, "session-info", s, check=1)
    assert "cam0/: the camera folder is missing" in r.stdout and "with 3 frames written" in r.stdout


def test_images_of_another_size_or_unreadable_are_refused_and_named(tmp_path):
    import cv2

    from bubblebox_cal.calibration.board_detection import detect_session
    s = _session(tmp_path / "s")
    cv2.imwrite(str(s / "cam0" / "000001.png"), np.full((32, 40), 100, np.uint8))  # another camera's size
    p = s / "cam1" / "000002.png"
    p.write_bytes(p.read_bytes()[:40])  # truncated
    det = detect_session(s, "checkerboard:9x6:0.02", workers=1, progress=False)
    bad = {(b["camera"], b["frame"]): b for b in det.unusable_images()}
    assert set(bad) == {("cam0", 1), ("cam1", 2)}
    assert "40x32 but the session's cam0 is 64x48" in bad[("cam0", 1)]["reason"]
    assert det.image_size("cam0") == (64, 48)  # the stray image did not redefine the camera
    assert bad[("cam1", 2)]["status"] == "unreadable"


# ------------------------------------------------------------------------------------------- closed pipes
def _closed_stdout(cmd):
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the command writes: `| head -0`
    p = subprocess.run(cmd, stdout=w, stderr=subprocess.PIPE, text=True, timeout=120)
    os.close(w)
    return p


def test_closed_stdout_is_a_quiet_exit(tmp_path):
    s = _session(tmp_path / "s")
    write_bundle(passed(), tmp_path / "b.json")
    for cmd in (CTRL + ["session-info", str(s), "--json"], CAL + ["bundle", "show", str(tmp_path / "b.json"), "--json"]):
        p = _closed_stdout(cmd)
        assert p.returncode in (0, 141) and p.stderr == "", (p.returncode, p.stderr)


@pytest.mark.xdist_group("fakecam")
@pytest.mark.cameras
def test_closed_stdout_cameras_settings(fake_cameras):
    p = _closed_stdout(CTRL + ["cameras", "--settings", "--json"])
    assert p.returncode in (0, 141) and p.stderr == "", (p.returncode, p.stderr)


@pytest.mark.xdist_group("bbsim-client")
def test_closed_stdout_trigger_status(bbsim):
    sim = bbsim(connect=False)
    p = _closed_stdout(CTRL + ["status", "--port", sim.port, "--boot-wait", "0.2"])
    assert p.returncode in (0, 141) and p.stderr == "", (p.returncode, p.stderr)
