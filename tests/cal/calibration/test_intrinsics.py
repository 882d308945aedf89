"""Intrinsic calibration against known truth, OpenCV's own result, and bad input."""
import json

import cv2
import mrcal
import numpy as np
import pytest

from bubblebox_cal.calibration.intrinsics import (
    CalibrationError,
    calibrate_intrinsics,
    write_outputs,
)
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.cli import main
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.io.camera_files import load_camera
from bubblebox_cal.simulation.render import corner_ground_truth
from bubblebox_core.session import CameraInfo, SessionWriter
from ti_synth import random_poses, render_view

BOARD = parse_target("charuco:16x12:0.025:0.018:DICT_5X5_250")
TRUE = {
    "OPENCV": LensModel("OPENCV", [620, 623, 515.2, 508.7, -0.12, 0.05, 0.0005, -0.0003], 1024, 1024),
    "FULL_OPENCV": LensModel("FULL_OPENCV", [620, 623, 515.2, 508.7, -0.12, 0.05, 0.0005, -0.0003,
                                             0.01, 0.02, 0.01, 0.005], 1024, 1024),
}


def projected_session(lens, n=30, noise=0.3, seed=0, board=BOARD, **pose_kw):
    """A virtual-tank in-air session's exact corners (virtual_tank.render.corner_ground_truth: forward
    projection through the true lens, in-image and facing-the-camera visibility) + Gaussian pixel noise.

    The truth is the LensModel given here, independent of both solvers. (Rendered images end to end:
    test_intrinsics_virtual_tank.py.)
    """
    rng = np.random.default_rng(seed)
    kw = dict(distance=(0.18, 0.36), tilt_deg=(30, 60), spread=0.4) | pose_kw
    cam = Camera(lens)
    obs, poses = {}, {}
    for i, T in enumerate(random_poses(board, n, rng, **kw)):
        px, visible = corner_ground_truth(cam, T, board)
        ids = np.flatnonzero(visible)
        obs[i] = (ids, px[ids] + rng.normal(0, noise, (len(ids), 2)))
        poses[i] = T
    return obs, poses


@pytest.mark.parametrize("backend", ["opencv", "mrcal"])
@pytest.mark.parametrize("model", ["OPENCV", "FULL_OPENCV"])
def test_accuracy_in_air_30_views(backend, model):
    """Targets: f within 0.05 %, principal point within 0.3 px, RMS within 10 % of 0.3 px.

    (Seeds 0..7 all pass for both models and backends; the worst was 0.031 % / 0.24 px.)"""
    true = TRUE[model]
    obs, poses = projected_session(true)
    r = calibrate_intrinsics(obs, BOARD, (1024, 1024), backend=backend, model=model,
                             uncertainty_distance_m=None)
    fx, fy, cx, cy = r.lens.intrinsics()
    tf = true.intrinsics()
    assert abs(fx / tf[0] - 1) < 5e-4 and abs(fy / tf[1] - 1) < 5e-4
    assert abs(cx - tf[2]) < 0.3 and abs(cy - tf[3]) < 0.3
    assert abs(r.rms_px_per_axis / 0.3 - 1) < 0.1
    assert not r.outliers
    # the whole lens, not only K: the fitted lens and poses reproduce the noise-free true pixels
    C = BOARD.corner_points()
    q_true, ok = true.project(np.concatenate([(poses[f][:3, :3] @ C.T).T + poses[f][:3, 3] for f in obs]))
    T = r.camera_from_board
    q_fit, ok2 = r.lens.project(np.concatenate([(T[f][:3, :3] @ C.T).T + T[f][:3, 3] for f in obs]))
    d = np.linalg.norm(q_true - q_fit, axis=1)[ok & ok2]
    assert np.percentile(d, 95) < 0.2
    # and the poses: board distance to 1 mm
    assert all(abs(r.camera_from_board[f][2, 3] - poses[f][2, 3]) < 1e-3 for f in obs)


@pytest.fixture
def one_opencv_thread():
    """cv2.calibrateCamera's multi-threaded reductions differ run to run at ~1e-7 relative (ill-conditioned
    rational terms amplify that): one thread makes the direct call and ours comparable at 1e-6."""
    n = cv2.getNumThreads()
    cv2.setNumThreads(1)
    yield
    cv2.setNumThreads(n)


@pytest.mark.parametrize("model", ["PINHOLE", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE"])
def test_opencv_backend_reproduces_cv2_directly(model, one_opencv_thread):
    true = TRUE["OPENCV"] if model != "PINHOLE" else LensModel("PINHOLE", [620, 623, 515.2, 508.7], 1024, 1024)
    obs, _ = projected_session(true, n=12, seed=3)
    r = calibrate_intrinsics(obs, BOARD, (1024, 1024), backend="opencv", model=model,
                             uncertainty_distance_m=None)
    assert not r.outliers
    # an independent call: object points straight from the board's corner layout, image points as detected
    frames = sorted(obs)
    objp = [BOARD.corner_points()[obs[f][0]].astype(np.float32) for f in frames]
    imgp = [obs[f][1].astype(np.float32) for f in frames]
    if model == "OPENCV_FISHEYE":
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        rms, K, D, _, tv = cv2.fisheye.calibrate([o.reshape(1, -1, 3).astype(np.float64) for o in objp],
                                                 [i.reshape(1, -1, 2).astype(np.float64) for i in imgp],
                                                 (1024, 1024), None, None, flags=flags, criteria=crit)
        ours = r.lens.params
        ref = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], D.ravel()]
    else:
        flags = {"PINHOLE": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
                 "OPENCV": cv2.CALIB_FIX_K3, "FULL_OPENCV": cv2.CALIB_RATIONAL_MODEL}[model]
        rms, K, D, _, tv = cv2.calibrateCamera(objp, imgp, (1024, 1024), None, None, flags=flags)
        D = D.ravel()
        ours = np.r_[r.lens.intrinsics(), r.lens.distortion()]
        ref = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], D[:8], np.zeros(8 - min(8, D.size))][:ours.size]
    assert r.opencv_flags == flags
    big = np.abs(ref) > 1e-3
    np.testing.assert_allclose(ours[big], ref[big], rtol=1e-6)
    np.testing.assert_allclose(ours[~big], ref[~big], atol=1e-9)
    assert r.rms_opencv_px == pytest.approx(rms, rel=1e-6)
    assert r.camera_from_board[frames[-1]][:3, 3] == pytest.approx(np.ravel(tv[-1]), rel=1e-6)


def test_mrcal_splined_model_fits_the_lens(tmp_path):
    true = TRUE["FULL_OPENCV"]
    obs, poses = projected_session(true, n=20, seed=4)
    r = calibrate_intrinsics(obs, BOARD, (1024, 1024), backend="mrcal",
                             model="LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=8_Ny=8_fov_x_deg=110",
                             uncertainty_distance_m=1.0)
    assert r.lens is None and r.model.startswith("LENSMODEL_SPLINED")
    assert abs(r.rms_px_per_axis / 0.3 - 1) < 0.1
    lm, intr = r.mrcal_model.intrinsics()
    # mrcal's fitted splined model at its fitted poses vs the noise-free true pixels
    C = BOARD.corner_points()
    q_true, ok = true.project(np.concatenate([(poses[f][:3, :3] @ C.T).T + poses[f][:3, 3] for f in obs]))
    T = r.camera_from_board
    P = np.concatenate([(T[f][:3, :3] @ C.T).T + T[f][:3, 3] for f in obs])
    q = mrcal.project(np.ascontiguousarray(P), lm, intr)
    d = np.linalg.norm(q - q_true, axis=1)[ok]
    assert np.percentile(d, 95) < 0.3
    u = r.uncertainty
    assert u and 0 < u["centre_px"] < u["max_px"] and np.isfinite(u["median_px"])
    files = write_outputs(r, tmp_path, name="cam0", plots=False)
    assert files["camera"] is None
    cam = load_camera(files["cameramodel"])  # the project's reader: a MrcalLens camera
    np.testing.assert_allclose(cam.project(P[:50]), q[:50], atol=1e-6)


def test_outliers_found_with_reason_both_backends():
    obs, _ = projected_session(TRUE["OPENCV"], n=20, seed=5)
    ids, px = obs[7]
    px = px.copy()
    px[10] += [6.0, -4.0]  # a gross mis-detection
    obs[7] = (ids, px)
    for backend in ("opencv", "mrcal"):
        r = calibrate_intrinsics(obs, BOARD, (1024, 1024), backend=backend, model="OPENCV",
                                 uncertainty_distance_m=None)
        hits = [o for o in r.outliers if o["frame"] == 7 and o["id"] == int(ids[10])]
        assert hits and hits[0]["residual_px"] > 5 and hits[0]["reason"], backend
        assert len(r.outliers) <= 3
        assert abs(r.rms_px_per_axis / 0.3 - 1) < 0.1


def test_advice_for_poor_coverage_and_face_on_views():
    lens = TRUE["OPENCV"]
    obs, _ = projected_session(lens, n=6, seed=6, distance=(0.6, 0.62), tilt_deg=(0, 5), spread=0.0)
    r = calibrate_intrinsics(obs, BOARD, (1024, 1024), backend="opencv", model="OPENCV")
    text = " ".join(r.advice)
    assert "only 6 usable views" in text
    assert "tilt the board more" in text
    assert "image corners" in text
    assert "same distance" in text
    obs, _ = projected_session(lens, n=30, seed=6)
    left = {f: (i[p[:, 0] > 600], p[p[:, 0] > 600]) for f, (i, p) in obs.items() if (p[:, 0] > 600).sum() > 8}
    r = calibrate_intrinsics(left, BOARD, (1024, 1024), backend="opencv", model="OPENCV")
    assert any("no corners in the top-left quarter" in a for a in r.advice)
    obs, _ = projected_session(lens, n=30, seed=6)
    r = calibrate_intrinsics(obs, BOARD, (1024, 1024), backend="opencv", model="OPENCV")
    assert r.advice == ["coverage, tilt and residuals look good"] or not any("tilt" in a for a in r.advice)


def test_bad_inputs_are_explained():
    with pytest.raises(CalibrationError, match="cam0.*no usable board detections"):
        calibrate_intrinsics({}, BOARD, (1024, 1024), source="session /x, camera cam0")
    obs, _ = projected_session(TRUE["OPENCV"], n=2)
    with pytest.raises(CalibrationError, match="only 2 usable views"):
        calibrate_intrinsics(obs, BOARD, (1024, 1024))
    with pytest.raises(CalibrationError, match="need --backend mrcal"):
        calibrate_intrinsics(obs, BOARD, (1024, 1024), backend="opencv", model="splined")
    with pytest.raises(CalibrationError, match="needs --backend opencv"):
        calibrate_intrinsics(obs, BOARD, (1024, 1024), backend="mrcal", model="OPENCV_FISHEYE")
    small = parse_target("charuco:5x4:0.025:0.018:DICT_5X5_250")
    with pytest.raises(CalibrationError, match="not made with charuco:5x4"):
        calibrate_intrinsics(projected_session(TRUE["OPENCV"], n=5)[0], small, (1024, 1024))


# ----------------------------------------------------------------------------- images end to end (CLI)
K_IMG = np.array([[560.0, 0, 319.5], [0, 560.0, 239.5], [0, 0, 1]])
SIZE = (640, 480)


def _image_session(root, spec, n=14, seed=11):
    b = parse_target(spec)
    rng = np.random.default_rng(seed)
    with SessionWriter(root, [CameraInfo("cam0", *SIZE)], source="virtual-tank", medium="air",
                       durable=False) as w:
        for i, T in enumerate(random_poses(b, n, rng, distance=(0.4, 0.6), tilt_deg=(20, 50), spread=0.2)):
            img, _ = render_view(b, K_IMG, T, SIZE, noise=2.0, rng=rng)
            w.write_frame("cam0", i, img)
    return b


@pytest.mark.xdist_group("ti_images")
def test_cli_intrinsics_from_images_both_backends(tmp_path, capsys):
    """Detected corners of warped images (a pinhole truth) -> PINHOLE fit within 0.1 % / 1 px, files valid."""
    spec = "charuco:10x7:0.03:0.022:DICT_5X5_100"
    _image_session(tmp_path / "s", spec, n=8)
    for backend in ("opencv", "mrcal"):
        out = tmp_path / backend
        rc = main(["intrinsics", str(tmp_path / "s"), "--target", spec, "--backend", backend, "--model",
                   "PINHOLE", "--out", str(out), "--json", "--no-progress", "--workers", "2",
                   "--detections", str(tmp_path / "det.json")] + (["--no-plots"] if backend == "mrcal" else []))
        assert rc == 0
        doc = json.loads(capsys.readouterr().out)
        cam = doc["cameras"]["cam0"]
        fx, fy, cx, cy = cam["lens"]["parameters"]
        assert fx == pytest.approx(560, rel=1e-3) and fy == pytest.approx(560, rel=1e-3)
        assert abs(cx - 319.5) < 1.0 and abs(cy - 239.5) < 1.0
        assert cam["rms_px_per_axis"] < 0.15
        assert cam["rms_px"] == pytest.approx(cam["rms_px_per_axis"] * np.sqrt(2))  # one definition: length
        assert "residual length" in doc["rms_definition"] and cam["verdict"] == "OK" and not cam["model_refusals"]
        m = mrcal.cameramodel(str(out / "cam0" / "cam0.cameramodel"))
        assert m.intrinsics()[0] == "LENSMODEL_PINHOLE"
        np.testing.assert_allclose(m.intrinsics()[1], [fx, fy, cx, cy], rtol=1e-9)
        lens = load_camera(out / "cam0" / "cam0.camera.json").lens
        assert lens.name == "PINHOLE" and np.allclose(lens.params, [fx, fy, cx, cy], rtol=1e-12)
        for png in ("residuals.png", "residual-histogram.png", "coverage.png", "uncertainty.png"):
            assert (out / "cam0" / png).exists() == (backend == "opencv")
            if backend == "opencv":
                assert (out / "cam0" / png).read_bytes()[:4] == b"\x89PNG"
        rep = json.loads((out / "cam0" / "intrinsics-report.json").read_text())
        assert len(rep["images"]) == 8 and rep["uncertainty_map"]["max_px"] > 0


@pytest.mark.xdist_group("ti_images")
def test_cli_wrong_spec_and_empty_session(tmp_path, capsys):
    spec = "charuco:10x7:0.03:0.022:DICT_5X5_100"
    _image_session(tmp_path / "s", spec, n=4)
    rc = main(["intrinsics", str(tmp_path / "s"), "--target", "charuco:7x10:0.03:0.022:DICT_5X5_100",
               "--out", str(tmp_path / "o1"), "--no-progress", "--workers", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and str(tmp_path / "s") in err and "no usable board detections" in err and "swapped" in err
    rc = main(["intrinsics", str(tmp_path / "s"), "--target", "charuco:10x7:0.03:0.015:DICT_5X5_100",
               "--out", str(tmp_path / "o2"), "--no-progress", "--workers", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "wrong marker size" in err
    empty = tmp_path / "empty"
    with SessionWriter(empty, [CameraInfo("cam0", 64, 64)], source="capture", durable=False):
        pass
    rc = main(["intrinsics", str(empty), "--target", spec, "--out", str(tmp_path / "o3"), "--no-progress"])
    assert rc == 2 and str(empty) in capsys.readouterr().err
    rc = main(["detect", str(tmp_path / "s"), "--target", spec, "--no-progress", "--workers", "1"])
    assert rc == 0 and "4 found" in capsys.readouterr().out


def test_checkerboard_rows_cols_swapped_is_a_rotation_not_nonsense():
    """A checkerboard's 9x6 vs 6x9 is a 90-degree turn of the same plane: the intrinsics must not change."""
    b = parse_target("checkerboard:9x6:0.025")
    obs, _ = projected_session(TRUE["OPENCV"], n=20, seed=8, board=b, distance=(0.15, 0.3))
    sw = parse_target("checkerboard:6x9:0.025")
    # the same corners, re-labelled as OpenCV labels them under patternSize (6, 9): id' = c * 6 + (5 - r)
    obs_sw = {}
    for f, (ids, px) in obs.items():
        r, c = np.divmod(ids, b.inner_x)
        obs_sw[f] = (c * sw.inner_x + (sw.inner_x - 1 - r), px)
    a = calibrate_intrinsics(obs, b, (1024, 1024), model="OPENCV", uncertainty_distance_m=None)
    s = calibrate_intrinsics(obs_sw, sw, (1024, 1024), model="OPENCV", uncertainty_distance_m=None)
    np.testing.assert_allclose(a.lens.params, s.lens.params, rtol=1e-5, atol=1e-8)


def test_write_outputs_fisheye_has_no_cameramodel_and_says_so(tmp_path):
    obs, _ = projected_session(TRUE["OPENCV"], n=10, seed=9)
    r = calibrate_intrinsics(obs, BOARD, (1024, 1024), backend="opencv", model="OPENCV_FISHEYE")
    files = write_outputs(r, tmp_path, plots=False)
    assert files["cameramodel"] is None and files["camera"]
    assert any("fisheye" in n for n in r.notes)
