"""Virtual tank through refractive housings: OpenCV finds the rendered corners at the ground truth, and the ground
truth agrees with an independent Fermat/Snell computation and differs from a pinhole rendering of the scene as
much as the caustic check's perspective model says it should."""
import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from bubblebox_cal.analysis import caustic
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.simulation.default_cameras import bubblebox_dome_camera, bubblebox_flatport_camera
from bubblebox_cal.simulation.render import corner_ground_truth, render_board_view

FINE = parse_target("charuco:8x6:0.020:0.012:DICT_5X5_100")  # 60 % markers: room for cornerSubPix's window
SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)


def roi(camera: Camera, u0: int, v0: int, w: int, h: int) -> Camera:
    """A w x h window of the sensor starting at pixel (u0, v0): same rays, smaller image (cheap to render)."""
    p = camera.lens.params.copy()
    p[2] -= u0
    p[3] -= v0
    return Camera(LensModel(camera.lens.name, p, w, h), camera.housing)


def board_facing(board, camera_point, distance, tilt_rad=(0.35, -0.3), spin=0.2):
    """camera_from_board: board centre on the ray through the window's centre, tilted."""
    R = poses.matrix_from_rt([tilt_rad[0], tilt_rad[1], spin], [0, 0, 0])[:3, :3]
    w, h = board.size_m
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(camera_point) * distance - R @ np.array([w / 2, h / 2, 0])
    return T


@pytest.mark.parametrize("kind", ["flat", "dome"])
def test_refractive_render_detected_at_ground_truth(kind):
    full = bubblebox_flatport_camera() if kind == "flat" else bubblebox_dome_camera()
    cam = roi(full, 560, 140, 400, 360)  # off-centre: refraction is strongest towards the image edge
    o, d = cam.backproject(np.array([[200.0, 180.0]]))
    T = board_facing(FINE, d[0], 0.30)
    T[:3, 3] += o[0]
    img, gt, vis = render_board_view(cam, T, FINE, supersample=2, blur_sigma_px=0.7, noise_sigma=0.5,
                                     rng=np.random.default_rng(3))
    cc, ids, _, _ = cv2.aruco.CharucoDetector(FINE.cv2_board()).detectBoard(img)
    assert ids is not None and len(ids) >= 15
    cc = cv2.cornerSubPix(img, cc.astype(np.float32), (3, 3), (-1, -1), SUBPIX).reshape(-1, 2)
    err = np.linalg.norm(cc - gt[ids.ravel()], axis=1)
    assert vis[ids.ravel()].all()
    assert err.max() < 0.1, err
    # refraction is visible in the image: the in-air lens alone would put the corners far away
    px_air, ok_air = cam.lens.project(poses.transform(T, FINE.corner_points())[ids.ravel()], check_image=False)
    shift = np.linalg.norm(px_air - cc, axis=1)[ok_air]
    if kind == "flat":
        assert shift.min() > 5.0
    else:  # a dome centred on the lens barely refracts; this one is decentred by 0.4 mm: ~1 px
        assert np.median(shift) > 5 * np.median(err)


def fermat_pixel(camera: Camera, P: np.ndarray) -> np.ndarray:
    """Independent forward projection through a flat stack: minimize the optical path length over the radial
    crossing points on each interface (the path lies in the plane of the port normal and P), then project the
    first segment's direction with the in-air lens."""
    h = camera.housing
    n = np.asarray(h.normal)
    axial = P @ n
    radial_vec = P - axial * n
    rho = np.linalg.norm(radial_vec)
    e = radial_vec / rho
    thick = [h.distance] + [t for t, _ in h.layers]
    idx = [h.inner_index] + [i for _, i in h.layers]
    last = axial - sum(thick)
    thick.append(last)
    idx.append(h.outer_index)

    def grad(r):  # d(optical path)/d(crossing points) = the Snell conditions n_i sin(a_i) = n_i+1 sin(a_i+1)
        xs = np.concatenate([[0.0], r, [rho]])
        dx = np.diff(xs)
        s = np.array(idx) * dx / np.hypot(dx, thick)
        return s[:-1] - s[1:]

    r0 = rho * np.cumsum(thick)[:-1] / axial
    r = least_squares(grad, r0, xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    d = r[0] * e + thick[0] * n
    px, ok = camera.lens.project(d[None], check_image=False)
    return px[0]


def test_ground_truth_matches_fermat_and_the_caustic_checks_perspective_model():
    cam = bubblebox_flatport_camera()
    board = parse_target("charuco:10x7:0.030:0.022:DICT_5X5_100")
    T = poses.matrix_from_rt([0.3, -0.4, 0.1], [-0.14, -0.09, 0.26])
    gt, vis = corner_ground_truth(cam, T, board)
    assert vis.sum() > 30
    P = poses.transform(T, board.corner_points())[vis]
    fermat = np.array([fermat_pixel(cam, p) for p in P])
    assert np.abs(fermat - gt[vis]).max() < 1e-4
    # a pinhole rendering of the same scene (the in-air lens, no housing) is far off ...
    pin, _ = cam.lens.project(P, check_image=False)
    shift = np.linalg.norm(pin - gt[vis], axis=1)
    assert shift.max() > 50
    # ... and the caustic check's best perspective model predicts the ground truth to within the error it reports
    z = P[:, 2]
    chk = caustic.check(cam, (float(z.min()) - 0.01, float(z.max()) + 0.01), n=21, n_depths=5)
    fit_px = chk.fit.project(P)
    e = np.linalg.norm(fit_px - gt[vis], axis=1)
    assert e.max() <= chk.max_reprojection_error_px * 1.05 + 1e-3, (e.max(), chk.max_reprojection_error_px)
    assert e.max() < 0.02 * shift.max()
