"""In-air lens models against OpenCV's own projection, undistortion and Jacobians, and finite differences."""
import zlib

import cv2
import numpy as np
import pytest

from bubblebox_cal.geometry.lenses import MODEL_NAMES, PARAM_NAMES, LensModel, LensModelError, lens_from_dict

W, H = 1280, 960
PARAMS = {
    "SIMPLE_PINHOLE": [800.0, 641.3, 479.2],
    "PINHOLE": [800.0, 810.0, 641.3, 479.2],
    "SIMPLE_RADIAL": [800.0, 641.3, 479.2, -0.1],
    "RADIAL": [800.0, 641.3, 479.2, -0.1, 0.02],
    "OPENCV": [800.0, 810.0, 641.3, 479.2, -0.1, 0.02, 1e-3, -5e-4],
    "FULL_OPENCV": [800.0, 810.0, 641.3, 479.2, 0.3, -0.05, 1e-3, -5e-4, 0.01, 0.4, -0.02, 0.03],
    "OPENCV_FISHEYE": [600.0, 610.0, 641.3, 479.2, 0.05, -0.01, 0.002, -0.0005],
}
TIGHT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-15)


def lens(name):
    return LensModel(name, PARAMS[name], W, H)


def points_in_view(m, n=500, seed=0):
    """Points whose pixels fall on the imager: unproject random pixels with OpenCV, scale by depth."""
    rng = np.random.default_rng(seed)
    px = np.c_[rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)]
    K, D = m.camera_matrix(), m.opencv_distortion()
    if m.is_fisheye:
        xy = cv2.fisheye.undistortPoints(px.reshape(-1, 1, 2), K, D, criteria=TIGHT).reshape(-1, 2)
    else:
        xy = cv2.undistortPointsIter(px.reshape(-1, 1, 2), K, D, None, None, TIGHT).reshape(-1, 2)
    z = rng.uniform(0.2, 5.0, n)
    return np.c_[xy * z[:, None], z]


def cv_project(m, P):
    K, D = m.camera_matrix(), m.opencv_distortion()
    if m.is_fisheye:
        q, J = cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    else:
        q, J = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, D)
    return q.reshape(-1, 2), J


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_projection_matches_opencv(name):
    m = lens(name)
    P = points_in_view(m)
    px, valid = m.project(P)
    q, _ = cv_project(m, P)
    assert valid.all()
    np.testing.assert_allclose(px, q, rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_undistortion_matches_opencv(name):
    m = lens(name)
    rng = np.random.default_rng(1)
    px = np.c_[rng.uniform(0, W - 1, 500), rng.uniform(0, H - 1, 500)]
    K, D = m.camera_matrix(), m.opencv_distortion()
    if m.is_fisheye:
        ref = cv2.fisheye.undistortPoints(px.reshape(-1, 1, 2), K, D, criteria=TIGHT).reshape(-1, 2)
    else:
        ref = cv2.undistortPointsIter(px.reshape(-1, 1, 2), K, D, None, None, TIGHT).reshape(-1, 2)
    d, valid = m.unproject(px)
    assert valid.all()
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-15)
    xy = d[:, :2] / d[:, 2:]
    fx, fy = m.intrinsics()[:2]
    # compared in pixels (normalized difference times the focal length)
    np.testing.assert_allclose((xy - ref) * [fx, fy], 0.0, atol=1e-9)
    # and it is the inverse of OpenCV's projection
    q, _ = cv_project(m, np.c_[xy, np.ones(len(xy))])
    np.testing.assert_allclose(q, px, atol=1e-9)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_param_jacobian_matches_opencv_jacobian(name):
    """OpenCV's projectPoints Jacobian (d pixel / d f, c, dist and d tvec) is an independent truth."""
    m = lens(name)
    P = points_in_view(m, 50, seed=2)
    px, valid, Jpt, Jpar = m.project_with_jacobian(P, wrt_params=True)
    _, Jcv = cv_project(m, P)
    Jcv = Jcv.reshape(-1, 2, Jcv.shape[1])
    if m.is_fisheye:  # columns: f(2), c(2), k(4), om(3), T(3), alpha
        dfc, ddist, dT = Jcv[:, :, 0:4], Jcv[:, :, 4:8], Jcv[:, :, 11:14]
    else:  # columns: rvec(3), tvec(3), f(2), c(2), dist(len D)
        dfc, ddist, dT = Jcv[:, :, 6:10], Jcv[:, :, 10:], Jcv[:, :, 3:6]
    np.testing.assert_allclose(Jpt, dT, rtol=1e-9, atol=1e-9)
    names = m.param_names
    cv_cols = {"fx": dfc[:, :, 0], "fy": dfc[:, :, 1], "cx": dfc[:, :, 2], "cy": dfc[:, :, 3]}
    cv_cols["f"] = dfc[:, :, 0] + dfc[:, :, 1]
    order = ("k1", "k2", "k3", "k4") if m.is_fisheye else ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
    for i, k in enumerate(order[:ddist.shape[2]]):
        cv_cols[k] = ddist[:, :, i]
    for j, k in enumerate(names):
        np.testing.assert_allclose(Jpar[:, :, j], cv_cols[k], rtol=1e-9, atol=1e-9, err_msg=k)


def central_diff(f, x, h):
    x = np.asarray(x, float)
    cols = []
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = h[j] if np.ndim(h) else h
        cols.append((f(x + e) - f(x - e)) / (2 * e[j]))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_jacobians_match_central_differences(name):
    m = lens(name)
    P = points_in_view(m, 40, seed=3)
    _, _, Jpt, Jpar = m.project_with_jacobian(P, wrt_params=True)
    p0 = m.params
    hp = np.maximum(np.abs(p0), 1.0) * 1e-5
    num = central_diff(lambda p: m.with_params(p).project(P, check_image=False)[0], p0, hp)
    np.testing.assert_allclose(Jpar, num, rtol=1e-6, atol=1e-6)
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-6
        numi = (m.project(P + e, check_image=False)[0] - m.project(P - e, check_image=False)[0]) / 2e-6
        np.testing.assert_allclose(Jpt[:, :, i], numi, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_unproject_jacobians_match_central_differences(name):
    m = lens(name)
    rng = np.random.default_rng(4)
    px = np.c_[rng.uniform(0, W - 1, 40), rng.uniform(0, H - 1, 40)]
    d, valid, Jpx, Jpar = m.unproject_with_jacobian(px, wrt_params=True)
    assert valid.all()
    for i in range(2):
        e = np.zeros(2)
        e[i] = 1e-4
        num = (m.unproject(px + e)[0] - m.unproject(px - e)[0]) / 2e-4
        np.testing.assert_allclose(Jpx[:, :, i], num, atol=1e-10)
    p0 = m.params
    hp = np.maximum(np.abs(p0), 1.0) * 1e-5
    num = central_diff(lambda p: m.with_params(p).unproject(px)[0], p0, hp)
    np.testing.assert_allclose(Jpar, num, rtol=1e-5, atol=1e-8)


def test_fisheye_jacobian_on_axis():
    m = lens("OPENCV_FISHEYE")
    P = np.array([[0.0, 0.0, 1.0], [1e-7, -2e-7, 1.0], [3e-5, 1e-5, 1.0]])
    px, valid, Jpt, Jpar = m.project_with_jacobian(P, wrt_params=True, check_image=False)
    _, Jcv = cv_project(m, P)
    Jcv = Jcv.reshape(-1, 2, 15)
    np.testing.assert_allclose(Jpt, Jcv[:, :, 11:14], atol=1e-6)
    np.testing.assert_allclose(Jpar[:, :, :4], Jcv[:, :, :4], atol=1e-9)


def test_invalid_points_are_nan_and_flagged():
    m = lens("OPENCV")
    P = np.array([[0.1, 0.1, -1.0],    # behind
                  [0.0, 0.0, 0.0],     # at the centre
                  [5.0, 0.0, 1.0],     # far outside the image
                  [np.nan, 0, 1],      # NaN input
                  [0.1, 0.05, 1.0]])   # fine
    px, valid = m.project(P)
    assert valid.tolist() == [False, False, False, False, True]
    assert np.isnan(px[:4]).all() and np.isfinite(px[4]).all()
    _, valid, Jp, Jpar = m.project_with_jacobian(P, wrt_params=True)
    assert np.isnan(Jp[:4]).all() and np.isnan(Jpar[:4]).all() and np.isfinite(Jp[4]).all()


def test_folded_back_distortion_is_invalid_where_opencv_gives_a_plausible_pixel():
    # k1 < 0: r (1 + k1 r^2) peaks at r^2 = -1/(3 k1); beyond it the image folds back
    m = LensModel("SIMPLE_RADIAL", [500.0, 640.0, 480.0, -0.4], W, H)
    r_fold = np.sqrt(1 / 1.2)
    assert m.fold_radius == pytest.approx(r_fold, rel=1e-12)
    P = np.array([[0.8 * r_fold, 0.0, 1.0], [1.3 * r_fold, 0.0, 1.0]])
    q, _ = cv_project(m, P)
    assert m.in_image(q).all()  # OpenCV puts both on the imager...
    px, valid = m.project(P)
    assert valid.tolist() == [True, False]  # ...but the second is the folded-back ghost
    # the pixel beyond the largest distorted radius has no preimage
    r_max_px = 500 * r_fold * (1 - 0.4 * r_fold**2)
    d, ok = m.unproject(np.array([[640 + 0.99 * r_max_px, 480.0], [640 + 1.01 * r_max_px, 480.0]]))
    assert ok.tolist() == [True, False] and np.isnan(d[1]).all()
    # the one that exists lies inside the fold radius
    assert abs(d[0, 0] / d[0, 2]) < r_fold


def test_rational_denominator_zero_is_a_fold():
    m = LensModel("FULL_OPENCV", [500, 500, 640, 480, 0, 0, 0, 0, 0, -1.0, 0, 0], W, H)
    assert m.fold_radius <= 1.0
    _, valid = m.project(np.array([[1.2, 0, 1.0]]), check_image=False)
    assert not valid[0]


def test_fisheye_fold_and_unproject_limits():
    m = LensModel("OPENCV_FISHEYE", [300, 300, 640, 480, -0.3, 0, 0, 0], W, H)
    th_fold = np.sqrt(1 / 0.9)  # d theta_d/d theta = 1 - 0.9 theta^2
    assert m.fold_radius == pytest.approx(np.tan(th_fold), rel=1e-12)
    _, valid = m.project(np.array([[np.tan(th_fold * 0.9), 0, 1], [np.tan(th_fold * 1.05), 0, 1]]),
                         check_image=False)
    assert valid.tolist() == [True, False]


def test_outside_image_only_flagged_when_asked():
    m = lens("PINHOLE")
    P = np.array([[1.0, 0.0, 1.0]])  # u = 800 + 641 > 1280
    assert not m.project(P)[1][0]
    px, valid = m.project(P, check_image=False)
    assert valid[0] and px[0, 0] == pytest.approx(800 + 641.3)
    _, ok = m.unproject(px, check_image=True)
    assert not ok[0]


@pytest.mark.parametrize("args, msg", [
    (("OPENCV", [1, 2, 3], W, H), "takes 8 parameters"),
    (("opencv", PARAMS["OPENCV"], W, H), "upper case"),
    (("KANNALA", [1, 2, 3], W, H), "unknown"),
    (("LENSMODEL_OPENCV4", [1] * 8, W, H), "MrcalLens"),
    (("PINHOLE", [800, np.nan, 640, 480], W, H), "finite"),
    (("PINHOLE", [800, -800, 640, 480], W, H), "focal lengths must be > 0"),
    (("PINHOLE", [800, 800, 640, 480], 0, H), "width must be a positive integer"),
    (("PINHOLE", [800, 800, 640, 480], W, 479.5), "height must be a positive integer"),
])
def test_bad_parameters_rejected(args, msg):
    with pytest.raises(LensModelError, match=msg):
        LensModel(*args)


def test_from_dict_names_the_source_and_field():
    with pytest.raises(LensModelError, match="cam.yaml: lens: missing field 'width'"):
        lens_from_dict({"model": "PINHOLE", "parameters": [1, 1, 1, 1], "height": 3}, "cam.yaml: lens")


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_dict_round_trip_and_equality(name):
    m = lens(name)
    m2 = LensModel.from_dict(m.to_dict())
    assert m2 == m and hash(m2) == hash(m) and m2.param_names == PARAM_NAMES[name]
    assert m2 != m.with_params(m.params + 1e-9)
    with pytest.raises(AttributeError):
        m.width = 3
    with pytest.raises(ValueError):
        m.params[0] = 1.0


def test_from_opencv_picks_the_smallest_model():
    K = np.array([[800.0, 0, 640], [0, 810, 480], [0, 0, 1]])
    assert LensModel.from_opencv(K, [], W, H).name == "PINHOLE"
    assert LensModel.from_opencv(K, [0.1, 0, 0, 0], W, H).name == "OPENCV"
    m = LensModel.from_opencv(K, [0.1, 0, 0, 0, 0.01], W, H)
    assert m.name == "FULL_OPENCV" and m.opencv_distortion().size == 5
    assert LensModel.from_opencv(K, [0.1, 0, 0, 0], W, H, fisheye=True).name == "OPENCV_FISHEYE"
    with pytest.raises(LensModelError, match="thin-prism"):
        LensModel.from_opencv(K, np.r_[np.zeros(8), 1e-3, 0, 0, 0], W, H)
    with pytest.raises(LensModelError, match="no skew"):
        LensModel.from_opencv(np.array([[800.0, 1, 640], [0, 810, 480], [0, 0, 1]]), [], W, H)


def test_fisheye_pixels_beyond_90_degrees_are_invalid():
    # theta_d = 2 rad at the corner: no direction in front of the camera reaches it (OpenCV wraps tan(theta))
    m = LensModel("OPENCV_FISHEYE", [400.0, 400.0, 640.0, 480.0, 0, 0, 0, 0], W, H)
    d, valid = m.unproject(np.array([[1279.0, 959.0], [640.0 + 400 * 1.5, 480.0]]))
    assert valid.tolist() == [False, True]
    assert np.arctan2(np.hypot(d[1, 0], d[1, 1]), d[1, 2]) == pytest.approx(1.5, abs=1e-12)


def random_model(rng, name):
    f = rng.uniform(500, 1500)
    fx, fy = f, f * rng.uniform(0.98, 1.02)
    cx, cy = W / 2 + rng.normal(0, 20), H / 2 + rng.normal(0, 20)
    k = rng.normal(0, [0.3, 0.2, 0.002, 0.002, 0.05, 0.3, 0.1, 0.05])
    d = {"SIMPLE_PINHOLE": [fx, cx, cy], "PINHOLE": [fx, fy, cx, cy], "SIMPLE_RADIAL": [fx, cx, cy, k[0]],
         "RADIAL": [fx, cx, cy, k[0], k[1]], "OPENCV": [fx, fy, cx, cy, *k[:4]],
         "FULL_OPENCV": [fx, fy, cx, cy, *k], "OPENCV_FISHEYE": [fx, fy, cx, cy, *(k[[0, 1, 4, 6]] * 0.2)]}
    return LensModel(name, d[name], W, H)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_round_trips_on_random_models(name):
    """Property: every valid projection unprojects to its direction, every valid unprojection projects back
    to its pixel, and a pixel is unprojectable exactly when a valid direction reaches it (OpenCV agrees)."""
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    gx, gy = np.meshgrid(np.linspace(-0.5, W - 0.5, 41), np.linspace(-0.5, H - 0.5, 31))
    grid = np.c_[gx.ravel(), gy.ravel()]
    for _ in range(8):
        m = random_model(rng, name)
        P = np.c_[rng.uniform(-1.5, 1.5, (2000, 2)), np.ones(2000)] * rng.uniform(0.1, 3, (2000, 1))
        px, valid = m.project(P, check_image=False)
        d, ok = m.unproject(px[valid])
        assert ok.all()
        u = P[valid] / np.linalg.norm(P[valid], axis=1, keepdims=True)
        np.testing.assert_allclose(d, u, atol=1e-10)
        d, ok = m.unproject(grid)
        q, ok2 = m.project(d[ok], check_image=False)
        assert ok2.all()
        np.testing.assert_allclose(q, grid[ok], atol=1e-9)
        q_cv, _ = cv_project(m, d[ok])
        np.testing.assert_allclose(q_cv, grid[ok], atol=1e-9)
        # pixels we refuse lie beyond the largest radius the one-to-one part of the model reaches
        if (~ok).any():
            assert m.has_distortion and np.isfinite(m.fold_radius) or m.is_fisheye


def test_orientation_flip_from_tangential_terms_is_invalid():
    # with p1 = 0.3 the map's Jacobian determinant changes sign near y = -0.55 (on the optical axis column)
    m = LensModel("OPENCV", [500, 500, 640, 480, 0, 0, 0.3, 0], W, H)
    P = np.array([[0, -0.3, 1.0], [0, -0.9, 1.0]])
    _, valid = m.project(P, check_image=False)
    J = m.distort_with_jacobian(P[:, :2])[1]
    assert (np.linalg.det(J) > 0).tolist() == [True, False]
    assert valid.tolist() == [True, False]


def test_valid_image_fraction_flags_distortion_folding_inside_the_image():
    assert lens("OPENCV").valid_image_fraction() == 1.0
    m = LensModel("SIMPLE_RADIAL", [500.0, 640.0, 480.0, -0.4], W, H)
    r_fold = np.sqrt(1 / 1.2)
    r_max_px = 500 * r_fold * (1 - 0.4 * r_fold**2)  # the largest radius (px) the model reaches
    gx, gy = np.meshgrid(np.linspace(-0.5, W - 0.5, 65), np.linspace(-0.5, H - 0.5, 49))
    inside = np.hypot(gx - 640, gy - 480) < r_max_px
    assert m.valid_image_fraction() == pytest.approx(inside.mean(), abs=2 / inside.size)
    assert m.valid_image_fraction() < 0.9


@pytest.mark.parametrize("check_image", [True, False])
def test_pinhole_projection_equals_the_general_path(check_image):
    """PINHOLE / SIMPLE_PINHOLE project in a few whole-column operations; the general path (OPENCV with zero
    distortion) and a hand-written pinhole agree, including the points it must refuse: behind the camera,
    on the z = 0 plane, non-finite, off the imager."""
    rng = np.random.default_rng(11)
    P = np.c_[rng.uniform(-1.5, 1.5, (3000, 2)), rng.uniform(-0.5, 3.0, 3000)]
    P[:4] = [np.nan, 0, 1], [0, 0, 0], [1, 1, -1], [np.inf, 0, 1]
    for name, params, general in (("PINHOLE", [1400.0, 1390.0, 959.5, 599.5], [1400.0, 1390.0, 959.5, 599.5]),
                                  ("SIMPLE_PINHOLE", [1400.0, 959.5, 599.5], [1400.0, 1400.0, 959.5, 599.5])):
        m = LensModel(name, params, 1920, 1200)
        g = LensModel("OPENCV", general + [0.0] * 4, 1920, 1200)
        px, ok = m.project(P, check_image=check_image)
        pg, okg = g.project(P, check_image=check_image)
        assert np.array_equal(ok, okg) and not ok[:4].any()
        np.testing.assert_array_equal(px, pg)
        fx, fy, cx, cy = general
        z = P[ok, 2]
        np.testing.assert_allclose(px[ok], np.c_[fx * P[ok, 0] / z + cx, fy * P[ok, 1] / z + cy], atol=1e-9)
        assert np.all(np.isnan(px[~ok]))
        if check_image:
            assert np.all((px[ok] >= -0.5) & (px[ok] <= [1919.5, 1199.5]))
        assert ok.sum() > 500 and (~ok).sum() > 300


@pytest.mark.parametrize("name", ["SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"])
def test_compiled_distortion_equals_the_numpy_expressions(name):
    """The numba distortion kernel (taken without the distortion-coefficient Jacobian) and the numpy
    expressions (taken with it) give the same distorted points and 2x2 Jacobians, NaN / inf rows included."""
    from bubblebox_cal.geometry.lenses.models import _distort

    m = lens(name)
    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.9, 0.9, (1001, 2))
    xy[:4] = [[np.nan, 0.1], [np.inf, 0.0], [0.0, 0.0], [1e200, 1e200]]
    with np.errstate(all="ignore"):
        ref, J_ref, _ = _distort(m, xy, want_jacobian=True, want_dist_jacobian=True)
    out, J, Jd = _distort(m, xy, want_jacobian=True)
    out2, J2, _ = _distort(m, xy, want_jacobian=False)
    assert Jd is None and J2 is None
    np.testing.assert_allclose(out, ref, rtol=1e-15, atol=0)
    np.testing.assert_array_equal(out2, out)
    np.testing.assert_allclose(J, J_ref, rtol=1e-14, atol=1e-15)
