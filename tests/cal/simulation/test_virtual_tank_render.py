"""Virtual-tank renderer: OpenCV's own detectors find the rendered corners where the ground truth says."""
import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.simulation.render import (
    Lighting,
    camera_rays,
    corner_ground_truth,
    render_board_view,
    render_radiance,
)

CHARUCO = parse_target("charuco:10x7:0.030:0.022:DICT_5X5_100")
# markers at 60 % of the square leave a white gap wide enough for cornerSubPix's window (the detector's limit,
# not the renderer's: with 73 % markers the window reaches the marker edges and biases the corner)
FINE = parse_target("charuco:8x6:0.035:0.021:DICT_5X5_100")
CHECKER = parse_target("checkerboard:9x6:0.030")
SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)


@pytest.fixture(scope="module")
def air_camera():
    return Camera(LensModel("OPENCV", [490, 491, 319.3, 241.7, -0.06, 0.012, 0.0004, -0.0003], 640, 480))


@pytest.fixture(scope="module")
def air_rays(air_camera):
    return camera_rays(air_camera, 2)


POSES = [poses.matrix_from_rt([0.3, -0.25, 0.1], [-0.14, -0.1, 0.40]),
         poses.matrix_from_rt([-0.45, 0.35, -0.3], [-0.12, -0.1, 0.36])]


def charuco_errors(img, gt, board=FINE, win=3):
    det = cv2.aruco.CharucoDetector(board.cv2_board())
    cc, ids, _, _ = det.detectBoard(img)
    assert ids is not None and len(ids) >= 20
    cc = cv2.cornerSubPix(img, cc.astype(np.float32), (win, win), (-1, -1), SUBPIX)
    return np.linalg.norm(cc.reshape(-1, 2) - gt[ids.ravel()], axis=1), ids.ravel()


@pytest.mark.parametrize("pose", range(len(POSES)))
def test_charuco_corners_match_ground_truth_in_air(air_camera, air_rays, pose):
    img, gt, vis = render_board_view(air_camera, POSES[pose], FINE, supersample=2, blur_sigma_px=0.7,
                                     noise_sigma=0.5, rng=np.random.default_rng(1), rays=air_rays)
    assert img.dtype == np.uint8 and img.shape == (480, 640)
    err, ids = charuco_errors(img, gt)
    assert vis[ids].all()
    assert err.max() < 0.1, err


def test_checkerboard_sb_matches_ground_truth_in_air(air_camera, air_rays):
    img, gt, vis = render_board_view(air_camera, POSES[0], CHECKER, supersample=2, blur_sigma_px=0.7,
                                     rays=air_rays)
    ok, corners = cv2.findChessboardCornersSB(img, (9, 6), flags=cv2.CALIB_CB_ACCURACY)
    assert ok and vis.all()
    d, _ = cKDTree(gt).query(corners.reshape(-1, 2))
    assert d.max() < 0.1, d.max()


def test_charuco_layout_is_opencvs(air_camera, air_rays):
    """The spec'd board (73 % markers) is found by CharucoDetector with the right ids."""
    img, gt, vis = render_board_view(air_camera, POSES[0], CHARUCO, supersample=2, blur_sigma_px=0.7,
                                     rays=air_rays)
    cc, ids, _, _ = cv2.aruco.CharucoDetector(CHARUCO.cv2_board()).detectBoard(img)
    assert ids is not None and len(ids) >= 0.8 * vis.sum()
    assert np.linalg.norm(cc.reshape(-1, 2) - gt[ids.ravel()], axis=1).max() < 0.3


def test_visible_corners_are_inside_the_image(air_camera):
    # board half out of view, and a board seen from behind
    T = poses.matrix_from_rt([0.1, 0.2, 0.0], [0.05, -0.05, 0.35])
    px, vis = corner_ground_truth(air_camera, T, CHARUCO)
    assert 0 < vis.sum() < len(vis)
    assert np.all((px[vis] >= -0.5) & (px[vis] <= np.array([639.5, 479.5])))
    back = poses.matrix_from_rt([0.0, np.pi, 0.0], [0.15, -0.1, 0.4])
    _, vis_back = corner_ground_truth(air_camera, back, CHARUCO)
    assert not vis_back.any()


def test_pinhole_render_matches_an_independent_homography_warp():
    """Through a pinhole camera the board image is a homography of the texture: cv2.warpPerspective of a
    300 px/square texture at 6x the resolution, area-averaged, must agree with the ray-traced image."""
    cam = Camera(LensModel("PINHOLE", [490, 491, 319.3, 241.7], 640, 480))
    T = POSES[0]
    k, m, S, s = 300, 0.5, 6, CHECKER.square_size
    tex = CHECKER.image(px_per_square=k, margin_squares=m).astype(np.float32) / 255
    # board texel (u, v) -> board (x, y) m -> camera -> S-times finer pixel grid (pixel centres at integers)
    A = np.array([[s / k, 0, (0.5 / k - m) * s], [0, s / k, (0.5 / k - m) * s], [0, 0, 1]])
    up = np.array([[S, 0, (S - 1) / 2], [0, S, (S - 1) / 2], [0, 0, 1]])
    H = up @ cam.lens.camera_matrix() @ np.c_[T[:3, 0], T[:3, 1], T[:3, 3]] @ A
    big = cv2.warpPerspective(tex, H, (640 * S, 480 * S), flags=cv2.INTER_LINEAR, borderValue=-100.0)
    ref = cv2.resize(big, (640, 480), interpolation=cv2.INTER_AREA)
    rad, cov = render_radiance(cam, T, CHECKER, supersample=4, lighting=Lighting(board_white=1.0, board_black=0.0))
    inside = cv2.erode((ref > -0.01).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert inside.sum() > 50000 and np.all(cov[inside] == 1)
    d = np.abs(rad - ref)[inside] * 255
    assert d.mean() < 0.3 and np.percentile(d, 99.5) < 6 and d.max() < 20, (d.mean(), d.max())


def test_depth_of_field_blurs_what_is_out_of_focus():
    from bubblebox_cal.simulation.render import Defocus
    cam = Camera(LensModel("PINHOLE", [490, 491, 319.3, 241.7], 640, 480))
    T = poses.matrix_from_rt([0.0, 0.9, 0.0], [-0.12, -0.08, 0.40])  # tilted: 0.19 m to 0.38 m away
    img, gt, vis = render_board_view(cam, T, CHECKER, supersample=2,
                                     defocus=Defocus(aperture_m=0.008, focus_m=0.38))
    z = poses.transform(T, CHECKER.corner_points())[:, 2]
    g = np.hypot(*np.gradient(img.astype(float)))

    def sharpness(i):
        u, v = np.rint(gt[i]).astype(int)
        return g[v - 6:v + 7, u - 6:u + 7].max()
    inside = vis & np.all((gt > 8) & (gt < [631, 471]), axis=1)
    assert inside.sum() > 30
    zi = np.where(inside, z, np.nan)
    # thin lens: blur-disc diameter 490 px * 8 mm * |1/0.38 - 1/0.21| = 8 px at the near end, ~0 at the far end
    assert sharpness(int(np.nanargmax(zi))) > 2.0 * sharpness(int(np.nanargmin(zi)))
