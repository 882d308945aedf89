"""OpenCV FileStorage files: round trips, and cv2.FileStorage itself reads back exactly our numbers."""
import cv2
import numpy as np
import pytest

from bubblebox_cal.geometry.lenses.models import MODEL_NAMES, LensModel
from bubblebox_cal.io.opencv import (
    OpenCVIOError,
    read_opencv_camera,
    read_opencv_stereo,
    write_opencv_camera,
    write_opencv_stereo,
)

W, H = 1936, 1216
PARAMS = {
    "SIMPLE_PINHOLE": [1400.1, 968.3, 607.9],
    "PINHOLE": [1400.1, 1401.7, 968.3, 607.9],
    "SIMPLE_RADIAL": [1400.1, 968.3, 607.9, -0.11],
    "RADIAL": [1400.1, 968.3, 607.9, -0.11, 0.03],
    "OPENCV": [1400.1, 1401.7, 968.3, 607.9, -0.11, 0.03, 1e-3, -2e-4],
    "FULL_OPENCV": [1400.1, 1401.7, 968.3, 607.9, 0.2, -0.05, 1e-3, -2e-4, 0.01, 0.3, -0.02, 0.03],
    "OPENCV_FISHEYE": [900.0, 901.0, 968.3, 607.9, 0.05, -0.01, 0.002, -5e-4],
}


def jitter(name, seed=0):
    rng = np.random.default_rng(seed)
    p = np.asarray(PARAMS[name])
    return LensModel(name, p * (1 + 1e-4 * rng.normal(size=p.size)) if name[:6] != "SIMPLE" else p + rng.normal(
        size=p.size) * 1e-3, W, H)


@pytest.mark.parametrize("suffix", [".yaml", ".xml", ".json"])
@pytest.mark.parametrize("name", MODEL_NAMES)
def test_single_camera_round_trip(name, suffix, tmp_path):
    m = jitter(name)
    f = write_opencv_camera(tmp_path / f"cam{suffix}", m)
    assert read_opencv_camera(f) == m


def test_opencv_reads_back_exactly_our_numbers(tmp_path):
    m = jitter("FULL_OPENCV", 3)
    f = write_opencv_camera(tmp_path / "cam.yml", m)
    fs = cv2.FileStorage(str(f), cv2.FILE_STORAGE_READ)
    assert np.array_equal(fs.getNode("camera_matrix").mat(), m.camera_matrix())
    assert np.array_equal(fs.getNode("distortion_coefficients").mat().ravel(), m.distortion())
    assert fs.getNode("image_width").real() == W and fs.getNode("image_height").real() == H
    assert fs.getNode("model").string() == "FULL_OPENCV"
    # and OpenCV projects with them exactly as we do
    P = np.c_[np.random.default_rng(0).uniform(-0.5, 0.5, (50, 2)), np.ones(50)]
    q, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), fs.getNode("camera_matrix").mat(),
                             fs.getNode("distortion_coefficients").mat())
    np.testing.assert_allclose(q.reshape(-1, 2), m.project(P, check_image=False)[0], atol=1e-9)


def test_reads_files_written_by_opencv_with_aliases(tmp_path):
    K = np.array([[1000.0, 0, 960.5], [0, 1001.0, 600.25], [0, 0, 1]])
    D = np.array([[-0.1], [0.02], [0.0], [0.0], [0.001]])
    f = tmp_path / "opencv.yml"
    fs = cv2.FileStorage(str(f), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1920)
    fs.write("image_height", 1200)
    fs.write("cameraMatrix", K)
    fs.write("dist_coeffs", D)
    fs.release()
    m = read_opencv_camera(f)
    assert m.name == "FULL_OPENCV" and np.array_equal(m.camera_matrix(), K)
    assert np.array_equal(m.opencv_distortion(), D.ravel())


def test_stereo_round_trip_and_epipolar_geometry(tmp_path):
    l1, l2 = jitter("OPENCV", 1), jitter("OPENCV_FISHEYE", 2)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.05, -1.5, 0.02]))[0]  # ~90 degrees apart, as in the Bubble Box
    T[:3, 3] = [0.21, 0.01, 0.19]
    f = write_opencv_stereo(tmp_path / "stereo.yaml", l1, l2, T)
    a, b, T2 = read_opencv_stereo(f)
    assert a == l1 and b == l2 and np.array_equal(T2, T)
    fs = cv2.FileStorage(str(f), cv2.FILE_STORAGE_READ)
    R, t, F, E = (fs.getNode(k).mat() for k in ("R", "T", "F", "E"))
    assert np.array_equal(R, T[:3, :3]) and np.array_equal(t.ravel(), T[:3, 3])
    # F from the file satisfies the epipolar constraint for points seen by both (undistorted) cameras
    rng = np.random.default_rng(4)
    X1 = np.c_[rng.uniform(-0.1, 0.1, (20, 2)), rng.uniform(0.15, 0.35, 20)]
    X2 = X1 @ T[:3, :3].T + T[:3, 3]
    x1 = np.c_[X1 @ l1.camera_matrix().T]
    x2 = np.c_[X2 @ l2.camera_matrix().T]
    x1 /= x1[:, 2:]
    x2 /= x2[:, 2:]
    resid = np.einsum("ni,ij,nj->n", x2, F, x1)
    assert np.abs(resid).max() < 1e-9 * np.abs(F).max() * 1e6
    # E has the essential-matrix structure: two equal singular values and one zero
    s = np.linalg.svd(E, compute_uv=False)
    assert s[0] == pytest.approx(s[1], rel=1e-12) and s[2] < 1e-12


def test_stereo_with_different_image_sizes(tmp_path):
    l1 = jitter("PINHOLE")
    l2 = LensModel("PINHOLE", [1000, 1000, 640, 480], 1280, 960)
    f = write_opencv_stereo(tmp_path / "s.yml", l1, l2, np.eye(4))
    a, b, _ = read_opencv_stereo(f)
    assert (a.width, b.width) == (W, 1280)


def test_bad_files_named(tmp_path):
    with pytest.raises(OpenCVIOError, match="missing.yml: no such file"):
        read_opencv_camera(tmp_path / "missing.yml")
    f = tmp_path / "nok.yml"
    fs = cv2.FileStorage(str(f), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.eye(3))
    fs.release()
    with pytest.raises(OpenCVIOError, match="nok.yml: missing field 'distortion_coefficients'"):
        read_opencv_camera(f)
    f2 = tmp_path / "wrongmodel.yml"
    write_opencv_camera(f2, jitter("PINHOLE"))  # fx != fy
    text = f2.read_text().replace('model: PINHOLE', 'model: SIMPLE_PINHOLE')
    f2.write_text(text)
    with pytest.raises(OpenCVIOError, match="says SIMPLE_PINHOLE but"):
        read_opencv_camera(f2)
    f3 = tmp_path / "garbage.yml"
    f3.write_text("%YAML:1.0\n---\ncamera_matrix: [1, 2\n")
    with pytest.raises(OpenCVIOError, match="garbage.yml"):
        read_opencv_camera(f3)
    f4 = tmp_path / "badR.yml"
    write_opencv_stereo(f4, jitter("PINHOLE"), jitter("PINHOLE"), np.eye(4))
    fs = cv2.FileStorage(str(f4), cv2.FILE_STORAGE_READ)
    keys = {k: fs.getNode(k) for k in ("K1", "D1", "K2", "D2", "T")}
    out = cv2.FileStorage(str(f4), cv2.FILE_STORAGE_WRITE)
    out.write("image_width", W)
    out.write("image_height", H)
    for k, nd in keys.items():
        out.write(k, nd.mat())
    out.write("R", 2 * np.eye(3))
    out.release()
    with pytest.raises(OpenCVIOError, match="'R' is not a rotation"):
        read_opencv_stereo(f4)


def test_cli_lens_convert_mrcal_to_opencv_and_back(tmp_path, capsys):
    import json

    import mrcal

    from bubblebox_cal.cli import main
    from bubblebox_cal.io.mrcal import read_cameramodel

    intr = np.array([812.5, 809.25, 640.5, 470.75, -0.12, 0.03, 2e-4, -1e-4, -0.004, 0.1, 0.01, 0.002])
    src = tmp_path / "left.cameramodel"
    mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV8", intr), imagersize=np.array([W, H])).write(str(src))
    assert main(["lens-convert", str(src), str(tmp_path / "left.yaml"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["model"] == "FULL_OPENCV" and doc["to"] == "opencv"
    fs = cv2.FileStorage(str(tmp_path / "left.yaml"), cv2.FILE_STORAGE_READ)
    K, D = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    P = np.c_[np.random.default_rng(1).uniform(-0.5, 0.5, (100, 2)), np.ones(100)]
    q, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, D)
    np.testing.assert_allclose(q.reshape(-1, 2), mrcal.project(P, "LENSMODEL_OPENCV8", intr), atol=1e-9)
    assert main(["lens-convert", str(tmp_path / "left.yaml"), str(tmp_path / "back.cameramodel")]) == 0
    capsys.readouterr()
    back, _ = read_cameramodel(tmp_path / "back.cameramodel")
    assert np.array_equal(back.params, intr)
    # unconvertible and unknown inputs are usage errors naming the problem
    write_opencv_camera(tmp_path / "fish.yml", jitter("OPENCV_FISHEYE"))
    assert main(["lens-convert", str(tmp_path / "fish.yml"), str(tmp_path / "fish.cameramodel")]) == 2
    assert "no exact mrcal lens model" in capsys.readouterr().err
    assert main(["lens-convert", str(tmp_path / "x.txt"), str(tmp_path / "y.yaml")]) == 2
    err = capsys.readouterr().err
    assert "x.txt" in err and "No such file" in err
    assert main(["lens-convert", str(tmp_path / "left.yaml"), str(tmp_path / "y.txt")]) == 2
    assert "cannot tell the output format" in capsys.readouterr().err and not (tmp_path / "y.txt").exists()
