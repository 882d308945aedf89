"""mrcal interop: our projection vs mrcal.project, .cameramodel round trips, mrcal-only (splined) models."""
import cv2
import mrcal
import numpy as np
import pytest

from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses import LensModel, LensModelError, lens_from_dict
from bubblebox_cal.io.mrcal import (
    MrcalIOError,
    MrcalLens,
    from_cameramodel,
    mrcal_lensmodel,
    read_cameramodel,
    to_cameramodel,
    write_cameramodel,
)

W, H = 1280, 960
SPLINED = "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=100"
MAPPED = {
    "SIMPLE_PINHOLE": ([800.0, 641.3, 479.2], "LENSMODEL_PINHOLE"),
    "PINHOLE": ([800.0, 810.0, 641.3, 479.2], "LENSMODEL_PINHOLE"),
    "SIMPLE_RADIAL": ([800.0, 641.3, 479.2, -0.1], "LENSMODEL_OPENCV4"),
    "RADIAL": ([800.0, 641.3, 479.2, -0.1, 0.02], "LENSMODEL_OPENCV4"),
    "OPENCV": ([800.0, 810.0, 641.3, 479.2, -0.1, 0.02, 1e-3, -5e-4], "LENSMODEL_OPENCV4"),
    "FULL_OPENCV": ([800.0, 810.0, 641.3, 479.2, 0.3, -0.05, 1e-3, -5e-4, 0.01, 0.4, -0.02, 0.03],
                    "LENSMODEL_OPENCV8"),
}


def view_points(n=300, seed=0, half=0.7):
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.3, 4.0, n)
    return np.c_[rng.uniform(-half, half, (n, 2)) * z[:, None], z]


def pose(seed=0):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rng.normal(0, 0.5, 3))[0]
    T[:3, 3] = rng.normal(0, 0.3, 3)
    return T


@pytest.mark.parametrize("name", MAPPED)
def test_projection_and_jacobians_match_mrcal(name):
    params, expected = MAPPED[name]
    m = LensModel(name, params, W, H)
    lm, intr = mrcal_lensmodel(m)
    assert lm == expected
    P = view_points()
    q, dq_dp, dq_di = mrcal.project(P, lm, intr, get_gradients=True)
    px, valid, Jp, Jpar = m.project_with_jacobian(P, check_image=False, wrt_params=True)
    assert valid.all()
    np.testing.assert_allclose(px, q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(Jp, dq_dp, rtol=1e-9, atol=1e-9)
    if name == "FULL_OPENCV":  # identical parameter vectors: the whole d pixel/d params must agree
        np.testing.assert_allclose(Jpar, dq_di, rtol=1e-9, atol=1e-9)


def test_opencv5_when_rational_terms_are_zero():
    m = LensModel("FULL_OPENCV", [800, 810, 640, 480, 0.1, -0.01, 0, 0, 0.002, 0, 0, 0], W, H)
    lm, intr = mrcal_lensmodel(m)
    assert lm == "LENSMODEL_OPENCV5" and intr.size == 9
    P = view_points()
    np.testing.assert_allclose(m.project(P, check_image=False)[0], mrcal.project(P, lm, intr), atol=1e-9)


@pytest.mark.parametrize("name", MAPPED)
def test_cameramodel_file_round_trip(name, tmp_path):
    params, _ = MAPPED[name]
    rng = np.random.default_rng(1)
    m = LensModel(name, np.asarray(params) * (1 + 1e-3 * rng.normal(size=len(params))), W, H)
    T = pose(2)
    f = write_cameramodel(tmp_path / "cam.cameramodel", m, T)
    assert not list(tmp_path.glob(".*tmp"))  # atomic write left no temp file
    # mrcal itself reads exactly our numbers
    mm = mrcal.cameramodel(str(f))
    lm, intr = mrcal_lensmodel(m)
    assert mm.intrinsics()[0] == lm and np.array_equal(mm.intrinsics()[1], intr)
    assert list(mm.imagersize()) == [W, H]
    np.testing.assert_allclose(mm.Rt_cam_ref()[:3], T[:3, :3], atol=1e-15)
    np.testing.assert_allclose(mm.Rt_cam_ref()[3], T[:3, 3], atol=1e-15)
    back, T2 = read_cameramodel(f)
    np.testing.assert_allclose(T2, T, atol=1e-15)
    P = view_points(seed=3)
    np.testing.assert_allclose(back.project(P, check_image=False)[0], m.project(P, check_image=False)[0],
                               rtol=0, atol=1e-12)
    if name in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
        assert back == m  # the canonical models come back identical


def test_reads_a_model_written_by_mrcal(tmp_path):
    intr = np.array([812.5, 809.25, 640.5, 470.75, -0.12, 0.03, 2e-4, -1e-4, -0.004, 0.1, 0.01, 0.002])
    f = tmp_path / "mrcal.cameramodel"
    mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV8", intr), imagersize=np.array([W, H])).write(str(f))
    lens, T = read_cameramodel(f)
    assert lens.name == "FULL_OPENCV" and np.array_equal(T, np.eye(4))
    P = view_points()
    np.testing.assert_allclose(lens.project(P, check_image=False)[0],
                               mrcal.project(P, *mrcal.cameramodel(str(f)).intrinsics()), atol=1e-9)


def test_opencv12_maps_only_without_thin_prism():
    intr = np.r_[800, 800, 640, 480, 0.1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.0]
    m = mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV12", intr), imagersize=np.array([W, H]))
    assert from_cameramodel(m)[0].name == "FULL_OPENCV"
    intr[12] = 1e-3
    m = mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV12", intr), imagersize=np.array([W, H]))
    lens = from_cameramodel(m)[0]
    assert isinstance(lens, MrcalLens) and lens.param_names[12] == "s1"
    P = view_points()
    np.testing.assert_allclose(lens.project(P, check_image=False)[0], mrcal.project(P, *m.intrinsics()),
                               atol=0)


def test_fisheye_has_no_mrcal_equivalent():
    m = LensModel("OPENCV_FISHEYE", [600, 600, 640, 480, 0.01, 0, 0, 0], W, H)
    with pytest.raises(MrcalIOError, match="OPENCV_FISHEYE has no exact mrcal lens model"):
        to_cameramodel(m)


def test_bad_files_named(tmp_path):
    with pytest.raises(MrcalIOError, match="nope.cameramodel: no such"):
        read_cameramodel(tmp_path / "nope.cameramodel")
    bad = tmp_path / "bad.cameramodel"
    bad.write_text("{ 'lensmodel': 'LENSMODEL_OPENCV4', 'intrinsics': [1, 2] ")
    with pytest.raises(MrcalIOError, match="bad.cameramodel: not a readable mrcal"):
        read_cameramodel(bad)


def splined(seed=0):
    n = mrcal.lensmodel_num_params(SPLINED)
    rng = np.random.default_rng(seed)
    intr = np.r_[560.0, 565.0, 640.0, 480.0, rng.normal(0, 0.02, n - 4)]
    return MrcalLens(SPLINED, intr, W, H)


def test_splined_model_projects_and_unprojects_consistently():
    m = splined()
    P = view_points(500, seed=4, half=0.8)
    px, valid = m.project(P)
    assert valid.sum() > 400
    np.testing.assert_allclose(px[valid], mrcal.project(P[valid], m.name, m.params), atol=0)
    d, ok = m.unproject(px[valid])
    assert ok.all()
    u = P[valid] / np.linalg.norm(P[valid], axis=1, keepdims=True)
    np.testing.assert_allclose(d, u, atol=1e-9)
    # off the imager, behind the camera and outside the spline's domain are all invalid
    far = np.array([[np.tan(np.radians(75)), 0, 1.0], [0, 0, -1.0], [0.01, 0, 1.0]])
    q, v = m.project(far, check_image=False)
    assert v.tolist() == [False, False, True] and np.isnan(q[:2]).all()


def test_splined_jacobians_match_central_differences():
    m = splined(1)
    P = view_points(20, seed=5, half=0.5)
    _, valid, Jp, Ji = m.project_with_jacobian(P, wrt_params=True)
    assert valid.all()
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-6
        num = (m.project(P + e)[0] - m.project(P - e)[0]) / 2e-6
        np.testing.assert_allclose(Jp[:, :, i], num, atol=1e-4, rtol=1e-6)
    for j in (0, 2, 4 + 2 * (6 * 16 + 8), 5 + 2 * (6 * 16 + 8)):
        dp = np.zeros(m.n_params)
        dp[j] = 1e-5
        num = (m.with_params(m.params + dp).project(P)[0] - m.with_params(m.params - dp).project(P)[0]) / 2e-5
        np.testing.assert_allclose(Ji[:, :, j], num, atol=1e-5, rtol=1e-6)
    d, ok, Jq = m.unproject_with_jacobian(np.array([[600.0, 500.0]]))
    e = 1e-3
    num = (m.unproject(np.array([[600.0 + e, 500.0]]))[0] - m.unproject(np.array([[600.0 - e, 500.0]]))[0]) / (2 * e)
    np.testing.assert_allclose(Jq[0, :, 0], num[0], atol=1e-9)


def test_splined_model_file_round_trip_and_camera(tmp_path):
    m = splined(2)
    f = write_cameramodel(tmp_path / "s.cameramodel", m)
    back, _ = read_cameramodel(f)
    assert isinstance(back, MrcalLens) and back == m
    # through the generic dict path (what Camera.from_dict uses)
    cam = Camera.from_dict({"lens": m.to_dict()})
    assert isinstance(cam.lens, MrcalLens)
    P = view_points(50, seed=6, half=0.5)
    px = cam.project(P)
    o, d = cam.backproject(px)
    np.testing.assert_allclose(o, 0.0)
    np.testing.assert_allclose(d, P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-9)


def test_mrcal_lens_rejects_bad_input():
    with pytest.raises(LensModelError, match="not understood by mrcal"):
        MrcalLens("LENSMODEL_BOGUS", [1, 2, 3, 4], W, H)
    with pytest.raises(LensModelError, match="takes 388 parameters"):
        MrcalLens(SPLINED, np.ones(10), W, H)
    with pytest.raises(LensModelError, match="cam.json: lens: .*focal lengths"):
        lens_from_dict({"model": "LENSMODEL_STEREOGRAPHIC", "parameters": [-1, 1, 2, 3], "width": W,
                        "height": H}, "cam.json: lens")


def test_mrcal_lens_behind_a_flat_port():
    """Camera(MrcalLens, FlatPort): back-projected rays pass through the points that projected to them."""
    from bubblebox_cal.geometry.housings.flat import FlatPort
    from bubblebox_cal.geometry.water import WaterConditions

    n_water = WaterConditions.deep_sea().refractive_index()
    port = FlatPort([0.02, -0.01, np.sqrt(1 - 0.0005)], 0.03, [(0.012, 1.49)], n_water)
    cam = Camera(splined(3), port)
    P = view_points(40, seed=7, half=0.4) + [0, 0, 0.1]
    px, valid = cam.project_valid(P)
    assert valid.sum() > 30
    o, d = cam.backproject(px[valid])
    v = P[valid] - o
    miss = np.linalg.norm(v - (v * d).sum(1, keepdims=True) * d, axis=1)
    assert miss.max() < 1e-9


def test_other_mrcal_models_and_noncentral_rejected():
    m = MrcalLens("LENSMODEL_CAHVOR", [800, 805, 640, 480, 0.001, -0.002, 0.01, 0.002, -0.001], W, H)
    P = view_points(50, seed=8, half=0.5)
    px, valid = m.project(P)
    assert valid.all()
    np.testing.assert_allclose(px, mrcal.project(P, m.name, m.params), atol=0)
    d, ok = m.unproject(px)
    assert ok.all()
    np.testing.assert_allclose(d, P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-8)
    assert not m.project(np.array([[0.0, 0.0, -1.0]]), check_image=False)[1][0]  # cannot see behind
    with pytest.raises(LensModelError, match="noncentral"):
        MrcalLens("LENSMODEL_CAHVORE_linearity=0.00", np.r_[800, 800, 640, 480, np.zeros(8)], W, H)
