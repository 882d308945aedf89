"""Exports of a bundle checked by the tools that read them (OpenCV, mrcal, calibmar's line parser and equations),
the perspective approximation against the refractive truth, provenance; imports of poses from mrcal, OpenCV
and the camera files of the field (cv2.FileStorage, ROS camera_info)."""
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from bubblebox_cal.bundle.format import make_bundle, read_bundle, write_bundle
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.geometry.poses import invert
from bubblebox_cal.geometry.rig import Rig
from bubblebox_cal.simulation.default_cameras import default_camera

CLI = [sys.executable, "-m", "bubblebox_cal"]
RANGE = (0.110, 0.306)


def cli(*args, check=None):
    p = subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=300)
    if check is not None:
        assert p.returncode == check, p.stdout + p.stderr
    return p


def ry(deg, t):
    a = np.radians(deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = t
    return T


def housing_rig(kind):
    """The Bubble Box pair: two cameras 12 cm apart, toed in 10° each, looking at the corridor."""
    cam = default_camera(kind)
    return Rig({"cam0": cam, "cam1": cam}, {"cam0": ry(10, [-0.06, 0, 0]), "cam1": ry(-10, [0.06, 0, 0])})


def corridor_points(rig, n=60, seed=3):
    """Rig-frame points in the corridor (camera-frame depth within RANGE) seen by cam0."""
    rng = np.random.default_rng(seed)
    cam = rig.cameras["cam0"]
    px = np.c_[rng.uniform(0.1, 0.9, n) * cam.width, rng.uniform(0.1, 0.9, n) * cam.height]
    o, d = cam.backproject(px)
    z = rng.uniform(RANGE[0] + 0.01, RANGE[1] - 0.01, n)
    X = o + d * ((z - o[:, 2]) / d[:, 2])[:, None]
    T = rig.rig_from_camera["cam0"]
    return X @ T[:3, :3].T + T[:3, 3]


def cv_project(path_or_fs, X_rig):
    fs = cv2.FileStorage(str(path_or_fs), cv2.FILE_STORAGE_READ)
    K, D = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    R, T = fs.getNode("R").mat(), fs.getNode("T").mat()
    q, _ = cv2.projectPoints(X_rig, cv2.Rodrigues(R)[0], T, K, D)
    return q.reshape(-1, 2)


@pytest.fixture(scope="module")
def flat_bundle(tmp_path_factory):
    """The demo's 3-layer flat port (air | glass | water gap | PMMA wall | water), as a bundle."""
    d = tmp_path_factory.mktemp("flat")
    rig = housing_rig("flatport")
    assert len(rig.cameras["cam0"].housing.layers) == 3
    write_bundle(make_bundle(rig, water=1.334, method="test"), d / "b.json")
    return rig, d / "b.json"


def test_three_layer_flat_port_refused_then_approximated(flat_bundle, tmp_path):
    rig, b = flat_bundle
    for fmt in ("opencv", "calibmar", "mrcal"):
        r = cli("bundle", "export", b, "--format", fmt, "--out", tmp_path / fmt, check=2)
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and "caustic check refractive-required" in err[0] and "--approximate" in err[0]
        assert not (tmp_path / fmt).exists()  # nothing written
    r = cli("bundle", "export", b, "--format", "opencv", "--out", tmp_path / "o", "--approximate", "--json",
            check=0)
    doc = json.loads(r.stdout)
    a = doc["cameras"]["cam0"]["approximation"]
    assert doc["cameras"]["cam0"]["exact"] is False and a["verdict"] == "refractive-required"
    assert "NOT_VALIDATED" in r.stderr and "--approximate" in r.stderr
    header = (tmp_path / "o" / "cam0.yaml").read_text()
    assert f"max {a['max_reprojection_error_px']:.3g} px" in header and "perspective approximation" in header
    # OpenCV's projection of the written camera vs the refractive truth: within the figures it reports
    X = corridor_points(rig)
    e = np.linalg.norm(cv_project(tmp_path / "o" / "cam0.yaml", X) - rig.project("cam0", X), axis=1)
    assert e.max() <= a["max_reprojection_error_px"] + 1e-6 and np.sqrt(np.mean(e ** 2)) < 2 * a["rms_reprojection_error_px"]


def test_dome_exact_in_calibmar_approximated_elsewhere(tmp_path):
    import mrcal

    rig = housing_rig("dome")
    write_bundle(make_bundle(rig, water=1.334, method="test"), tmp_path / "b.json")
    doc, _ = read_bundle(tmp_path / "b.json")
    cli("bundle", "export", tmp_path / "b.json", "--format", "calibmar", "--out", tmp_path / "c", check=0)
    text = (tmp_path / "c" / "cam1" / "calibration_stereo.yaml").read_text()
    assert "non_svp_model: DOMEPORT" in text and doc["checksum"]["sha256"] in text and doc["bundle_id"] in text
    # perspective-ok: mrcal and OpenCV get the approximation without --approximate
    r = cli("bundle", "export", tmp_path / "b.json", "--format", "mrcal", "--out", tmp_path / "m", "--json", check=0)
    a = json.loads(r.stdout)["cameras"]["cam1"]["approximation"]
    assert a["verdict"] == "perspective-ok" and a["max_reprojection_error_px"] < 0.2
    m = mrcal.cameramodel(str(tmp_path / "m" / "cam1.cameramodel"))
    X = corridor_points(rig)
    Xc = mrcal.transform_point_Rt(m.extrinsics_Rt_fromref(), X)
    e = np.linalg.norm(mrcal.project(Xc, *m.intrinsics()) - rig.project("cam1", X), axis=1)
    ok = np.isfinite(rig.project("cam1", X)).all(axis=1)
    assert ok.sum() > 20 and e[ok].max() <= a["max_reprojection_error_px"] + 1e-6
    assert "verdict NOT_VALIDATED" in (tmp_path / "m" / "cam1.cameramodel").read_text()


def in_air_rig(n=3):
    lens = LensModel("OPENCV", [900.0, 905.0, 640.5, 511.0, -0.08, 0.02, 0.0003, -0.0002], 1280, 1024)
    T = {f"cam{i}": ry(-2.0 * i, [0.1 * i, 0.002 * i, 0.0]) for i in range(n)}
    return Rig({k: Camera(lens) for k in T}, T)


def test_opencv_three_cameras_poses_and_rectification(tmp_path):
    rig = in_air_rig(3)
    write_bundle(make_bundle(rig, water=1.0, method="test"), tmp_path / "b.json")
    cli("bundle", "export", tmp_path / "b.json", "--format", "opencv", "--out", tmp_path / "o", check=0)
    X = np.array([[0.05, 0.02, 1.5], [-0.1, 0.05, 2.0], [0.2, -0.1, 1.8]])
    for n in rig.names:
        np.testing.assert_allclose(cv_project(tmp_path / "o" / f"{n}.yaml", X), rig.project(n, X), atol=1e-9)
    pairs = sorted(p.name for p in (tmp_path / "o").glob("stereo_*.yaml"))
    assert pairs == ["stereo_cam0_cam1.yaml", "stereo_cam0_cam2.yaml", "stereo_cam1_cam2.yaml"]
    fs = cv2.FileStorage(str(tmp_path / "o" / "stereo_cam0_cam2.yaml"), cv2.FILE_STORAGE_READ)
    K1, D1, K2, D2, R, T = (fs.getNode(k).mat() for k in ("K1", "D1", "K2", "D2", "R", "T"))
    R1, R2, P1, P2, Q = cv2.stereoRectify(K1, D1, K2, D2, (1280, 1024), R, T, alpha=0)[:5]
    for k, v in zip(("R1", "R2", "P1", "P2", "Q"), (R1, R2, P1, P2, Q)):
        np.testing.assert_allclose(fs.getNode(k).mat(), v, atol=1e-9)
    # rectified: the same point lands on the same row in both cameras
    X2 = invert(rig.rig_from_camera["cam0"]) @ np.r_[X[0], 1.0]
    q1 = cv2.undistortPoints(cv2.projectPoints(X2[:3], np.zeros(3), np.zeros(3), K1, D1)[0], K1, D1, R=R1, P=P1)
    q2 = cv2.undistortPoints(cv2.projectPoints(X2[:3], cv2.Rodrigues(R)[0], T, K2, D2)[0], K2, D2, R=R2, P=P2)
    assert abs(q1.ravel()[1] - q2.ravel()[1]) < 1e-6


def calibmar_import(text):
    """calibmar 1.1's ImportedParameters::ImportFromYaml, line by line (report.cpp): what calibmar reads."""
    out = {"camera_parameters": [], "housing_parameters": []}
    for line in text.splitlines():
        line = line.rstrip()
        if line.startswith("model:"):
            out["model"] = line[len("model: "):]
        elif line.startswith("parameters: ["):
            out["camera_parameters"] = [float(v) for v in line[len("parameters: ["):].rstrip("]").split(",") if v]
        elif line.startswith("non_svp_model:"):
            out["housing_model"] = line[len("non_svp_model: "):]
        elif line.startswith("non_svp_parameters: ["):
            out["housing_parameters"] = [float(v) for v in line[len("non_svp_parameters: ["):].rstrip("]").split(",")
                                         if v]
        elif line.startswith("# target: chessboard,"):
            c, r, s = line[len("# target: chessboard,"):].split(",")
            out["chessboard"] = (int(c), int(r), float(s))
    return out


def test_calibmar_layout_as_calibmar_writes_it(tmp_path):
    rig = in_air_rig(2)
    write_bundle(make_bundle(rig, water=1.0, method="test"), tmp_path / "b.json")
    cli("bundle", "export", tmp_path / "b.json", "--format", "calibmar", "--out", tmp_path / "c",
        "--target", "checkerboard:9x6:0.025", check=0)
    t0 = (tmp_path / "c" / "cam0" / "calibration_stereo.yaml").read_text()
    keys = [ln.split(":")[0] for ln in t0.splitlines() if ln and not ln.startswith("#")]
    assert keys == ["model", "parameters", "non_svp_model", "non_svp_parameters", "width", "height",
                    "cam_to_world_rotation_rowmajor", "cam_to_world_translation"]
    assert "non_svp_model: NONE\nnon_svp_parameters: []\n" in t0
    assert "cam_to_world_rotation_rowmajor: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]" in t0
    assert "cam_to_world_translation: [0.0, 0.0, 0.0]" in t0 and "# overall_rms:" in t0
    imp = calibmar_import(t0)
    assert imp["model"] == "OPENCV" and imp["housing_model"] == "NONE" and imp["housing_parameters"] == []
    assert imp["camera_parameters"] == list(rig.cameras["cam0"].lens.params)
    assert imp["chessboard"] == (9, 6, 0.025)  # inner corners (as the spec), metres
    # one camera: calibration.yaml
    one = Rig({"cam0": rig.cameras["cam0"]}, {"cam0": np.eye(4)})
    write_bundle(make_bundle(one, water=1.0, method="test"), tmp_path / "one.json")
    cli("bundle", "export", tmp_path / "one.json", "--format", "calibmar", "--out", tmp_path / "c1", check=0)
    assert [p.name for p in (tmp_path / "c1").iterdir()] == ["calibration.yaml"]


def test_calibmar_single_layer_flat_matches_calibmar_equations(tmp_path):
    """A one-layer flat port is exact in calibmar's format: its own refraction (Snell in vector form at
    n.x = int_dist and n.x = int_dist + int_thick) traces our pixel's ray to the same point."""
    from bubblebox_cal.geometry.housings.flat import FlatPort

    lens = LensModel("PINHOLE", [900.0, 900.0, 640.0, 512.0], 1280, 1024)
    n = np.array([0.02, -0.01, 1.0]) / np.linalg.norm([0.02, -0.01, 1.0])
    cam = Camera(lens, FlatPort(n, 0.02, [(0.012, 1.49)], 1.334))
    write_bundle(make_bundle(Rig({"cam0": cam}, {"cam0": np.eye(4)}), water=1.334, method="test"), tmp_path / "b.json")
    cli("bundle", "export", tmp_path / "b.json", "--format", "calibmar", "--out", tmp_path / "c", check=0)
    p = calibmar_import((tmp_path / "c" / "calibration.yaml").read_text())
    Nx, Ny, Nz, d, t, na, ng, nw = p["housing_parameters"]
    fx, fy, cx, cy = p["camera_parameters"]
    N = np.array([Nx, Ny, Nz])

    def refract(v, nrm, n1, n2):
        v = v / np.linalg.norm(v)
        c = -nrm @ v
        r = n1 / n2
        return r * v + (r * c - np.sqrt(1 - r * r * (1 - c * c))) * nrm

    px = np.array([[100.0, 80.0], [640.0, 512.0], [1200.0, 900.0]])
    X = cam.backproject(px)
    for (u, v), o_ours, d_ours in zip(px, *X):
        ray = np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
        p1 = ray * (d / (N @ ray))
        r1 = refract(ray, -N, na, ng)
        p2 = p1 + r1 * ((d + t - N @ p1) / (N @ r1))
        r2 = refract(r1, -N, ng, nw)
        # the same ray in the water: the point p2 lies on ours, and the directions agree
        assert np.linalg.norm(np.cross(p2 - o_ours, d_ours)) < 1e-12
        np.testing.assert_allclose(r2 / np.linalg.norm(r2), d_ours, atol=1e-12)


def test_import_opencv_export_back(tmp_path):
    rig = in_air_rig(2)
    write_bundle(make_bundle(rig, water=1.0, method="test"), tmp_path / "b.json")
    cli("bundle", "export", tmp_path / "b.json", "--format", "opencv", "--out", tmp_path / "o", check=0)
    X = np.array([[0.05, 0.02, 1.5], [-0.1, 0.05, 2.0]])
    # with the stereo file as --rig (it used to fail with "not valid JSON"), and from the per-camera R, T
    for extra in (["--rig", tmp_path / "o" / "stereo.yaml"], []):
        out = tmp_path / f"i{len(extra)}.json"
        cli("bundle", "import", "--camera", tmp_path / "o" / "cam0.yaml", "--camera", tmp_path / "o" / "cam1.yaml",
            *extra, "--water-index", "1.0", "--out", out, check=0)
        b = read_bundle(out)[0]
        from bubblebox_cal.bundle.format import rig_of

        r2 = rig_of(b)
        for n in rig.names:
            np.testing.assert_allclose(r2.project(n, X), rig.project(n, X), atol=1e-9)


def test_import_mrcal_extrinsics(tmp_path):
    import mrcal

    rig = in_air_rig(2)
    lens = rig.cameras["cam0"].lens
    for n in rig.names:  # as mrcal-calibrate-cameras writes them: rt_cam_ref, reference = camera 0
        Rt = np.vstack([invert(rig.rig_from_camera[n])[:3, :3], invert(rig.rig_from_camera[n])[:3, 3]])
        mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV4", np.r_[lens.intrinsics(), lens.distortion()[:4]]),
                          imagersize=np.array([1280, 1024]), rt_cam_ref=mrcal.rt_from_Rt(Rt)).write(
            str(tmp_path / f"{n}.cameramodel"))
    cli("bundle", "import", "--camera", tmp_path / "cam0.cameramodel", "--camera", tmp_path / "cam1.cameramodel",
        "--water-index", "1.0", "--out", tmp_path / "m.json", check=0)
    from bubblebox_cal.bundle.format import rig_of

    r2 = rig_of(read_bundle(tmp_path / "m.json")[0])
    np.testing.assert_allclose(r2.rig_from_camera["cam1"], rig.rig_from_camera["cam1"], atol=1e-9)


ROS_INFO = """image_width: 1280
image_height: 1024
camera_name: left
camera_matrix:
  rows: 3
  cols: 3
  data: [900.0, 0.0, 640.5, 0.0, 905.0, 511.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.08, 0.02, 0.0003, -0.0002, 0.001]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [900.0, 0.0, 640.5, 0.0, 0.0, 905.0, 511.0, 0.0, 0.0, 0.0, 1.0, 0.0]
"""


def test_ros_camera_info_and_filestorage_are_camera_files(tmp_path):
    from bubblebox_cal.io.camera_files import load_camera

    (tmp_path / "left.yaml").write_text(ROS_INFO)
    lens = load_camera(tmp_path / "left.yaml").lens
    P = np.array([[0.1, -0.05, 1.0], [-0.3, 0.2, 1.5]])
    q, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), np.array([[900.0, 0, 640.5], [0, 905.0, 511.0], [0, 0, 1]]),
                             np.array([-0.08, 0.02, 0.0003, -0.0002, 0.001]))
    np.testing.assert_allclose(lens.project(P)[0], q.reshape(-1, 2), atol=1e-9)
    fs = cv2.FileStorage(str(tmp_path / "cv.yml"), cv2.FILE_STORAGE_WRITE)  # as OpenCV's calibration sample writes
    fs.write("image_width", 1280)
    fs.write("image_height", 1024)
    fs.write("camera_matrix", np.array([[900.0, 0, 640.5], [0, 905.0, 511.0], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[-0.08, 0.02, 0.0003, -0.0002, 0.001]]))
    fs.release()
    np.testing.assert_allclose(load_camera(tmp_path / "cv.yml").lens.project(P)[0], q.reshape(-1, 2), atol=1e-9)
    # wherever a camera file is read: bundle import, caustic-check
    cli("bundle", "import", "--camera", tmp_path / "left.yaml", "--camera", tmp_path / "cv.yml", "--rig",
        _rig_json(tmp_path), "--water-index", "1.0", "--out", tmp_path / "r.json", check=0)
    cli("caustic-check", tmp_path / "left.yaml", "--range", "0.2:0.5", "--grid", "7", "--depths", "2", check=0)
    # malformed: the file, the field, exit 2
    (tmp_path / "bad.yaml").write_text(ROS_INFO.replace("distortion_model: plumb_bob", "distortion_model: wobbly"))
    r = cli("caustic-check", tmp_path / "bad.yaml", "--range", "0.2:0.5", check=2)
    assert "bad.yaml" in r.stderr and "distortion_model" in r.stderr


def _rig_json(d):
    (d / "rig.json").write_text(json.dumps({"rig_from_camera": [np.eye(4).tolist(), ry(-3, [0.1, 0, 0]).tolist()]}))
    return d / "rig.json"


def test_mrcal_only_lens_refused_in_one_line(tmp_path):
    import mrcal

    name = "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=8_Ny=6_fov_x_deg=90"
    n = mrcal.lensmodel_num_params(name)
    mrcal.cameramodel(intrinsics=(name, np.r_[600.0, 600.0, 639.5, 511.5, np.zeros(n - 4)]),
                      imagersize=np.array([1280, 1024])).write(str(tmp_path / "s.cameramodel"))
    r = cli("bundle", "import", "--camera", tmp_path / "s.cameramodel", "--water-index", "1.0", "--out",
            tmp_path / "s.json", check=2)
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "mrcal-only" in err[0] and "FULL_OPENCV" in err[0] and len(err[0]) < 400
    assert not (tmp_path / "s.json").exists()


def test_lens_convert_keeps_mrcal_solve_or_says_it_drops_it(tmp_path):
    import mrcal

    from bubblebox_cal.calibration.intrinsics import _mrcal_inputs
    from bubblebox_cal.calibration.targets import parse_target

    board = parse_target("checkerboard:9x6:0.03")
    lens = [800.0, 802.0, 639.5, 479.5, -0.1, 0.02, 0.0, 0.0]
    rng = np.random.default_rng(0)
    obs, poses = {}, {}
    P = board.corner_points()
    for f in range(6):
        T = ry(rng.uniform(-20, 20), [rng.uniform(-0.1, 0), rng.uniform(-0.1, 0), 0.6])
        pc = P @ T[:3, :3].T + T[:3, 3]
        obs[f] = (np.arange(len(P)), mrcal.project(pc, "LENSMODEL_OPENCV4", np.array(lens)))
        poses[f] = T
    inputs = _mrcal_inputs(obs, board, (1280, 960), "LENSMODEL_OPENCV4", lens, poses, list(obs))
    inputs["do_apply_outlier_rejection"] = False
    mrcal.optimize(**inputs)
    m = mrcal.cameramodel(optimization_inputs=inputs, icam_intrinsics=0)
    m.valid_intrinsics_region(np.array([[10.0, 10], [1200, 10], [1200, 900], [10, 900], [10, 10]]))
    m.write(str(tmp_path / "a.cameramodel"))
    r = cli("lens-convert", tmp_path / "a.cameramodel", tmp_path / "b.cameramodel", "--json", check=0)
    assert json.loads(r.stdout)["notes"] == []
    b = mrcal.cameramodel(str(tmp_path / "b.cameramodel"))
    assert b.optimization_inputs() is not None and b.valid_intrinsics_region() is not None
    q = np.array([[300.0, 200.0], [640.0, 480.0]])
    p = mrcal.unproject(q, *b.intrinsics(), normalize=True)
    np.testing.assert_allclose(mrcal.projection_uncertainty(p, model=b), mrcal.projection_uncertainty(p, model=m),
                               rtol=1e-6)
    r = cli("lens-convert", tmp_path / "a.cameramodel", tmp_path / "b.yaml", "--json", check=0)
    notes = " ".join(json.loads(r.stdout)["notes"])
    assert "optimization_inputs were dropped" in notes and "valid_intrinsics_region was dropped" in notes


def test_corners_vnl_read_by_mrcal(tmp_path):
    import mrcal

    from bubblebox_cal.calibration.board_detection import Detections, corners_vnl_text
    from bubblebox_cal.calibration.targets import parse_target

    board = parse_target("checkerboard:4x3:0.03")  # 4 x 3 inner corners
    ids = np.array([0, 1, 2, 5, 6, 7, 9, 11])
    px = np.c_[ids * 10.0 + 0.25, ids * 3.0 + 0.5]
    images = {0: {"file": "000000.png", "status": "found", "ids": ids.tolist(), "pixels": px.tolist()},
              1: {"file": "000001.png", "status": "not_found", "reason": "no board"}}
    cams = {"cam0": {"width": 640, "height": 480, "images": images}}
    det = Detections(board, str(tmp_path), cams, None)
    (tmp_path / "corners.vnl").write_text(corners_vnl_text(det))
    obs, idx, paths = mrcal.compute_chessboard_corners(4, 3, globs_per_camera=("cam0/*.png",),
                                                       corners_cache_vnl=str(tmp_path / "corners.vnl"))
    assert [os.path.relpath(p, tmp_path) for p in paths] == ["cam0/000000.png"]  # the image without a board: none
    assert obs.shape == (1, 3, 4, 3)
    flat = obs[0].reshape(-1, 3)
    np.testing.assert_array_equal(flat[ids, :2], px)
    assert np.all(flat[ids, 2] == 1.0) and np.all(np.delete(flat[:, 2], ids) < 0)


def test_caustic_check_export_perspective(tmp_path):
    """The dome's perspective model as OpenCV reads it (R, T = the virtual centre in the camera frame) projects
    corridor points within the worst error the check reports; the flat port's is refused unless --approximate."""
    r = cli("caustic-check", "default:dome", "--range", "0.110:0.306", "--export-perspective", tmp_path / "d.yaml",
            "--json", check=0)
    ex = json.loads(r.stdout)["export"]
    assert ex["format"] == "opencv" and ex["verdict"] == "perspective-ok"
    cam = default_camera("dome")
    X = corridor_points(Rig({"cam0": cam}, {"cam0": np.eye(4)}))
    e = np.linalg.norm(cv_project(tmp_path / "d.yaml", X) - cam.project(X), axis=1)
    assert e.max() <= ex["max_reprojection_error_px"] + 1e-6
    assert "caustic check perspective-ok" in (tmp_path / "d.yaml").read_text()
    r = cli("caustic-check", "default:flatport", "--range", "0.110:0.306", "--grid", "11", "--depths", "3",
            "--export-perspective", tmp_path / "f.yaml", check=2)
    assert "--approximate" in r.stderr and not (tmp_path / "f.yaml").exists()
    cli("caustic-check", "default:flatport", "--range", "0.110:0.306", "--grid", "11", "--depths", "3",
        "--export-perspective", tmp_path / "f.yaml", "--approximate", check=0)
    # lens-convert of a camera with a housing: calibmar exact, OpenCV refused / approximated by the same rule
    from bubblebox_cal.io.camera_files import save_camera

    save_camera(default_camera("flatport"), tmp_path / "flat.camera.json")
    cli("lens-convert", tmp_path / "flat.camera.json", tmp_path / "flat.yaml", check=2)
    assert not (tmp_path / "flat.yaml").exists()
    r = cli("lens-convert", tmp_path / "flat.camera.json", tmp_path / "flat.yaml", "--approximate", "--json", check=0)
    assert json.loads(r.stdout)["perspective_approximation"]["verdict"] == "refractive-required"


def test_exports_carry_the_world_frame(tmp_path):
    """OpenCV files hold world_from_rig (cameras) and world_from_camera1 (pairs) as matrices that map the rig's
    points to the bundle's world; calibmar and mrcal say it in their header; a bundle without one says so."""
    from bubblebox_cal.bundle import world as W

    rig = in_air_rig(2)
    Wm = ry(7.0, [0.01, -0.2, 0.03])
    write_bundle(make_bundle(rig, water=1.0, method="test", world=W.section(Wm, "given")), tmp_path / "w.json")
    cli("bundle", "export", tmp_path / "w.json", "--format", "opencv", "--out", tmp_path / "o", check=0)
    X_rig = np.array([[0.05, 0.02, 1.5], [-0.1, 0.05, 2.0]])
    X_world = X_rig @ Wm[:3, :3].T + Wm[:3, 3]
    for n in rig.names:
        fs = cv2.FileStorage(str(tmp_path / "o" / f"{n}.yaml"), cv2.FILE_STORAGE_READ)
        np.testing.assert_allclose(fs.getNode("world_from_rig").mat(), Wm, atol=1e-12)
    fs = cv2.FileStorage(str(tmp_path / "o" / "stereo.yaml"), cv2.FILE_STORAGE_READ)
    Wc1 = fs.getNode("world_from_camera1").mat()
    X_cam0 = X_rig @ invert(rig.rig_from_camera["cam0"])[:3, :3].T + invert(rig.rig_from_camera["cam0"])[:3, 3]
    np.testing.assert_allclose(X_cam0 @ Wc1[:3, :3].T + Wc1[:3, 3], X_world, atol=1e-12)
    cli("bundle", "export", tmp_path / "w.json", "--format", "calibmar", "--out", tmp_path / "c", check=0)
    head = [ln for ln in (tmp_path / "c" / "cam0" / "calibration_stereo.yaml").read_text().splitlines()
            if "world frame (given, +z up)" in ln]
    assert len(head) == 1 and head[0].lstrip().startswith("#")
    flat = np.array([float(v) for v in head[0].split("= [")[1].rstrip("]").split(",")]).reshape(4, 4)
    np.testing.assert_array_equal(flat, Wm)
    cli("bundle", "export", tmp_path / "w.json", "--format", "mrcal", "--out", tmp_path / "m", check=0)
    assert "world frame (given, +z up)" in (tmp_path / "m" / "cam1.cameramodel").read_text()
    write_bundle(make_bundle(rig, water=1.0, method="test"), tmp_path / "n.json")
    cli("bundle", "export", tmp_path / "n.json", "--format", "opencv", "--out", tmp_path / "n", check=0)
    fs = cv2.FileStorage(str(tmp_path / "n" / "cam0.yaml"), cv2.FILE_STORAGE_READ)
    assert fs.getNode("world_from_rig").empty()
    assert "world frame: none recorded in the bundle" in (tmp_path / "n" / "cam0.yaml").read_text()
