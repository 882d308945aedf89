"""Bundle import from calibmar files + RIG.json, exports checked by mrcal's and OpenCV's own projection, and the
`validate` CLI writing a verdict that `load_bundle` and `deploy` then accept."""
import json
import subprocess
import sys

import numpy as np
import pytest

from bubblebox_cal.bundle import load_bundle
from bubblebox_cal.bundle.format import make_bundle, read_bundle, write_bundle
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.flat import FlatPort
from bubblebox_cal.geometry.rig import Rig
from bubblebox_cal.geometry.water import WaterConditions
from bubblebox_cal.io.calibmar import read_calibmar_with_pose, write_calibmar
from bundle_helpers import board_poses, rot, stereo_rig, synthetic_observations

CLI = [sys.executable, "-m", "bubblebox_cal"]


def cli(*args, check=None):
    p = subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=120)
    if check is not None:
        assert p.returncode == check, p.stdout + p.stderr
    return p


def flat_rig():
    base = stereo_rig("OPENCV")
    cams = {n: Camera(c.lens, FlatPort([0.01, -0.005, 1.0] / np.linalg.norm([0.01, -0.005, 1.0]), 0.012,
                                       [(0.01, 1.49)], 1.334)) for n, c in base.cameras.items()}
    return Rig(cams, base.rig_from_camera)


PTS = np.array([[0.01, 0.02, 0.3], [-0.03, 0.01, 0.28], [0.02, -0.04, 0.33]])


@pytest.mark.parametrize("as_list", [False, True])
def test_import_from_calibmar_and_rig_json(tmp_path, as_list):
    rig = flat_rig()
    for n, c in rig.cameras.items():
        write_calibmar(c, tmp_path / f"{n}.yaml")
    T = {n: rig.rig_from_camera[n].tolist() for n in rig.names}
    (tmp_path / "rig.json").write_text(json.dumps({"rig_from_camera": list(T.values()) if as_list else T,
                                                   "rms_px": 0.2}))
    out = tmp_path / "imported"
    cli("bundle", "import", "--camera", tmp_path / "cam0.yaml", "--camera", tmp_path / "cam1.yaml",
        "--rig", tmp_path / "rig.json", "--out", out, "--notes", "tank 3", check=0)
    doc, _ = read_bundle(out)
    assert doc["validation"]["verdict"] == "NOT_VALIDATED"
    assert doc["water"]["refractive_index"] == 1.334
    assert {i["kind"] for i in doc["provenance"]["inputs"]} == {"camera-file", "rig-json"}
    b = load_bundle(out, allow_unvalidated=True)
    for n in rig.names:
        np.testing.assert_allclose(b.project(n, PTS), rig.project(n, PTS), atol=1e-7)
    # deployment water: the housings' outer index follows WaterConditions
    deep = WaterConditions.deep_sea(depth_m=2000.0)
    b2 = b.with_water(deep)
    assert b2.water_index == pytest.approx(deep.refractive_index())
    assert all(c.housing.outer_index == pytest.approx(deep.refractive_index()) for c in b2.cameras.values())
    assert np.max(np.abs(b2.project("cam1", PTS) - b.project("cam1", PTS))) > 0.1  # it does change the pixels
    # refused without --force when the bundle exists; refuses a rig.json without the field
    cli("bundle", "import", "--camera", tmp_path / "cam0.yaml", "--rig", tmp_path / "rig.json", "--out", out, check=2)
    (tmp_path / "bad.json").write_text("{}")
    r = cli("bundle", "import", "--camera", tmp_path / "cam0.yaml", "--camera", tmp_path / "cam1.yaml",
            "--rig", tmp_path / "bad.json", "--out", tmp_path / "x.json", check=2)
    assert "rig_from_camera" in r.stderr


def test_import_uses_calibmar_stereo_poses(tmp_path):
    rig = flat_rig()
    T01 = np.linalg.inv(rig.rig_from_camera["cam0"]) @ rig.rig_from_camera["cam1"]
    write_calibmar(rig.cameras["cam0"], tmp_path / "a.yaml")
    write_calibmar(rig.cameras["cam1"], tmp_path / "b.yaml", T01)
    cli("bundle", "import", "--camera", f"left={tmp_path / 'a.yaml'}", "--camera", f"right={tmp_path / 'b.yaml'}",
        "--out", tmp_path / "s.json", check=0)
    b = load_bundle(tmp_path / "s.json", allow_unvalidated=True)
    assert b.names == ["left", "right"]
    np.testing.assert_allclose(b.rig_from_camera["right"], T01, atol=1e-12)


def test_mrcal_export_matches_mrcal_projection(tmp_path):
    import mrcal
    rig = stereo_rig("OPENCV")
    write_bundle(make_bundle(rig, water=1.0, method="test"), tmp_path / "p.json")
    cli("bundle", "export", tmp_path / "p.json", "--format", "mrcal", "--out", tmp_path / "m", check=0)
    for n in rig.names:
        m = mrcal.cameramodel(str(tmp_path / "m" / f"{n}.cameramodel"))
        Xc = mrcal.transform_point_Rt(m.extrinsics_Rt_fromref(), PTS)  # rig -> camera, by mrcal
        np.testing.assert_allclose(mrcal.project(Xc, *m.intrinsics()), rig.project(n, PTS), atol=1e-6)
    # refractive cameras whose perspective approximation fails the threshold are refused, with the figures
    write_bundle(make_bundle(flat_rig(), water=1.334, method="test"), tmp_path / "f.json")
    r = cli("bundle", "export", tmp_path / "f.json", "--format", "mrcal", "--out", tmp_path / "m2", check=2)
    assert "cannot hold the refraction of cam0, cam1" in r.stderr and "flat port" in r.stderr
    assert "--approximate" in r.stderr and "reprojection error max" in r.stderr
    assert not (tmp_path / "m2").exists()


def test_opencv_export_matches_cv2_projection(tmp_path):
    import cv2
    rig = stereo_rig("OPENCV")
    write_bundle(make_bundle(rig, water=1.0, method="test"), tmp_path / "p.json")
    cli("bundle", "export", tmp_path / "p.json", "--format", "opencv", "--out", tmp_path / "o", check=0)
    fs = cv2.FileStorage(str(tmp_path / "o" / "stereo.yaml"), cv2.FILE_STORAGE_READ)
    K1, D1, K2, D2 = (fs.getNode(k).mat() for k in ("K1", "D1", "K2", "D2"))
    R, T = fs.getNode("R").mat(), fs.getNode("T").mat()
    # stereoCalibrate's convention: x2 = R x1 + T. Points in cam1 (= cam0 here = rig) frame:
    X1 = PTS  # cam0 is the rig frame
    p1, _ = cv2.projectPoints(X1, np.zeros(3), np.zeros(3), K1, D1)
    p2, _ = cv2.projectPoints(X1, cv2.Rodrigues(R)[0], T, K2, D2)
    np.testing.assert_allclose(p1.reshape(-1, 2), rig.project("cam0", PTS), atol=1e-6)
    np.testing.assert_allclose(p2.reshape(-1, 2), rig.project("cam1", PTS), atol=1e-6)


def test_calibmar_export_round_trips(tmp_path):
    rig = flat_rig()
    write_bundle(make_bundle(rig, water=1.334, method="test"), tmp_path / "f.json")
    cli("bundle", "export", tmp_path / "f.json", "--format", "calibmar", "--out", tmp_path / "c", check=0)
    cam0, T00 = read_calibmar_with_pose(tmp_path / "c" / "cam0" / "calibration_stereo.yaml")
    np.testing.assert_array_equal(T00, np.eye(4))  # the first stereo camera: identity cam_to_world_*
    cam1, T01 = read_calibmar_with_pose(tmp_path / "c" / "cam1" / "calibration_stereo.yaml")
    np.testing.assert_allclose(T01, rig.rig_from_camera["cam1"], atol=1e-12)  # cam0 frame == rig frame
    Xc = (PTS - T01[:3, 3]) @ T01[:3, :3]
    np.testing.assert_allclose(cam1.project(Xc), rig.project("cam1", PTS), atol=1e-7)


def test_validate_cli_writes_the_verdict(tmp_path):
    board = parse_target("checkerboard:9x6:0.02")
    rig = stereo_rig("OPENCV")
    obs = synthetic_observations(rig, board, board_poses(board, n=12), sigma_px=0.25)
    (tmp_path / "obs.json").write_text(json.dumps({"target": board.spec, "observations": {
        c: {str(f): {"ids": ids.tolist(), "pixels": px.tolist()} for f, (ids, px) in d.items()}
        for c, d in obs.items()}}))
    good = tmp_path / "good"
    write_bundle(make_bundle(rig, water=1.0, method="test"), good)
    cli("validate", good, check=1)  # NOT_VALIDATED: nothing to re-check against
    assert "no such bundle" in cli("validate", tmp_path / "missing.json", check=2).stderr
    assert "--target" in cli("validate", good, "--session", tmp_path, check=2).stderr
    r = cli("validate", good, "--observations", tmp_path / "obs.json", "--json", check=0)
    assert json.loads(r.stdout)["verdict"] == "PASS"
    b = load_bundle(good)  # no allow_unvalidated needed any more
    assert b.verdict == "PASS" and b.info.validation["profile"]["name"] == "bubblebox-default-v1"
    cli("validate", good, check=0)
    # a rig 0.5 degrees off fails, and the FAIL is recorded
    T = rig.rig_from_camera["cam1"].copy()
    T[:3, :3] = T[:3, :3] @ rot([0, 1, 0], 0.5)
    bad = tmp_path / "bad.json"
    write_bundle(make_bundle(Rig(rig.cameras, {"cam0": np.eye(4), "cam1": T}), water=1.0, method="test"), bad)
    r = cli("validate", bad, "--observations", tmp_path / "obs.json", check=1)
    assert "FAIL" in r.stdout and "reprojection_rms_px" in r.stdout
    assert read_bundle(bad)[0]["validation"]["verdict"] == "FAIL"
    r = cli("deploy", bad, "--to", tmp_path / "box", check=1)
    assert "FAILED validation" in r.stderr
    cli("deploy", good, "--to", tmp_path / "box", "--init", check=0)
    assert load_bundle(tmp_path / "box" / "active").info.sha256 == read_bundle(good)[0]["checksum"]["sha256"]


def _render_session(root, rig, board, poses):
    """Pinhole views of the printed board (cv2.warpPerspective of Board.image), written as a session."""
    import cv2

    from bubblebox_core.session import CameraInfo, SessionWriter
    k, m, s = 100, 0.5, board.square_size
    img = board.image(px_per_square=k, margin_squares=m)
    A = np.array([[s / k, 0, (0.5 / k - m) * s], [0, s / k, (0.5 / k - m) * s], [0, 0, 1]])
    cams = [CameraInfo(n, c.width, c.height) for n, c in rig.cameras.items()]
    with SessionWriter(root, cams, source="capture", medium="air", durable=False,
                       meta={"trigger": {"source": "Line0", "rate_hz": 5.0}}) as w:
        for f, T in enumerate(poses):
            for n, c in rig.cameras.items():
                cb = np.linalg.inv(rig.rig_from_camera[n]) @ T  # camera_from_board
                H = c.lens.camera_matrix() @ cb[:3][:, [0, 1, 3]] @ A
                w.write_frame(n, f, cv2.warpPerspective(img, H, (c.width, c.height), flags=cv2.INTER_AREA,
                                                         borderValue=160), exposure_s=0.002 if n == "cam0" else 0.003)


def test_validate_against_a_session(tmp_path):
    board = parse_target("checkerboard:9x6:0.02")
    from bubblebox_cal.geometry.lenses.models import LensModel
    base = stereo_rig("PINHOLE")  # at VGA-like size: detection costs ~0.8 s CPU per megapixel image
    lens = LensModel("PINHOLE", [600.0, 600.0, 320.0, 256.0], 640, 512)
    rig = Rig({n: Camera(lens) for n in base.names}, base.rig_from_camera)
    poses = board_poses(board, n=5, seed=4)
    _render_session(tmp_path / "session", rig, board, poses)
    f = tmp_path / "b.json"
    write_bundle(make_bundle(rig, water=1.0, method="test"), f)
    r = cli("validate", f, "--session", tmp_path / "session", "--target", board.spec, "--json", check=0)
    v = json.loads(r.stdout)
    assert v["verdict"] == "PASS" and v["data"]["triangulated"] >= 4 * board.n_corners, v["reason"]
    doc, _ = read_bundle(f)
    assert doc["validation"]["verdict"] == "PASS"
    assert any(i["kind"] == "validation-session" for i in doc["provenance"]["inputs"])
    # a truncated image and one of another size: still PASS on the rest, but each is named, not skipped silently
    import cv2
    s = tmp_path / "session"
    png = (s / "cam1" / "000004.png").read_bytes()
    (s / "cam1" / "000005.png").write_bytes(png[: len(png) // 2])
    cv2.imwrite(str(s / "cam0" / "000005.png"), cv2.resize(cv2.imread(str(s / "cam0" / "000004.png")), (320, 256)))
    for cam in ("cam0", "cam1"):
        with open(s / cam / "frames.jsonl", "a") as fl:
            fl.write(json.dumps({"frame": 5, "file": "000005.png"}) + "\n")
    r = cli("validate", f, "--session", s, "--target", board.spec, "--no-write", "--json", check=0)
    named = {(u["camera"], u["frame"]) for u in json.loads(r.stdout)["session"]["unusable_images"]}
    assert named == {("cam0", 5), ("cam1", 5)}
    r = cli("validate", f, "--session", s, "--target", board.spec, "--no-write", check=0)
    assert "skipped cam0 frame 5 (000005.png): image is 320x256" in r.stdout and "skipped cam1 frame 5" in r.stdout
    T = rig.rig_from_camera["cam1"].copy()
    T[:3, 3] += [0, 1e-3, 0]
    bad = tmp_path / "bad.json"
    write_bundle(make_bundle(Rig(rig.cameras, {"cam0": np.eye(4), "cam1": T}), water=1.0, method="test"), bad)
    r = cli("validate", bad, "--session", tmp_path / "session", "--target", board.spec, "--no-write", check=1)
    assert "FAIL" in r.stdout and "epipolar_rms_m" in r.stdout
    assert read_bundle(bad)[0]["validation"]["verdict"] == "NOT_VALIDATED"  # --no-write


def test_import_records_the_session(tmp_path):
    from bubblebox_cal.bundle.provenance import session_fingerprint
    board = parse_target("checkerboard:9x6:0.02")
    rig = stereo_rig("PINHOLE")
    _render_session(tmp_path / "s", rig, board, board_poses(board, n=2))
    for n, c in rig.cameras.items():
        write_calibmar(c, tmp_path / f"{n}.yaml")
    (tmp_path / "rig.json").write_text(json.dumps({"rig_from_camera": [T.tolist() for T in rig.rig_from_camera.values()]}))
    cli("bundle", "import", "--camera", tmp_path / "cam0.yaml", "--camera", tmp_path / "cam1.yaml", "--rig",
        tmp_path / "rig.json", "--session", tmp_path / "s", "--water-index", "1.0", "--out", tmp_path / "b.json",
        check=0)
    doc, _ = read_bundle(tmp_path / "b.json")
    assert doc["acquisition"] == {"trigger": {"source": "Line0", "rate_hz": 5.0},
                                  "exposure_s": {"cam0": 0.002, "cam1": 0.003}, "pixel_format": "Mono8"}
    fp = [i for i in doc["provenance"]["inputs"] if i["kind"] == "session"][0]
    assert fp["files"] == 2 + 1 + 4 and fp["sha256"] == session_fingerprint(tmp_path / "s")["sha256"]
    img = tmp_path / "s" / "cam1" / "000001.png"
    img.write_bytes(img.read_bytes()[:-1] + b"\x00")  # one byte of one frame
    assert session_fingerprint(tmp_path / "s")["sha256"] != fp["sha256"]
