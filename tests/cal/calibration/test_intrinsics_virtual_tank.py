"""End to end on virtual-tank renders (in air): rendered images -> our detection -> both backends -> truth."""
import numpy as np
import pytest

from bubblebox_cal.calibration.board_detection import detect_session
from bubblebox_cal.calibration.intrinsics import calibrate_intrinsics
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.simulation.render import Lighting, camera_rays, render_board_view
from bubblebox_core.session import CameraInfo, SessionWriter
from ti_synth import random_poses

TRUE = LensModel("OPENCV", [490, 491, 319.3, 241.7, -0.06, 0.012, 0.0004, -0.0003], 640, 480)
BOARD = parse_target("charuco:8x6:0.035:0.021:DICT_5X5_100")


@pytest.fixture(scope="module")
def rendered_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("vt") / "session"
    cam = Camera(TRUE)
    rays = camera_rays(cam, 2)
    rng = np.random.default_rng(21)
    truth = {}
    with SessionWriter(root, [CameraInfo("cam0", 640, 480)], source="virtual-tank", medium="air",
                       meta={"target": BOARD.spec}, durable=False) as w:
        for i, T in enumerate(random_poses(BOARD, 14, rng, distance=(0.3, 0.5), tilt_deg=(25, 55), spread=0.35)):
            img, corners, visible = render_board_view(cam, T, BOARD, supersample=2, rays=rays, noise_sigma=1.0,
                                                      rng=rng, lighting=Lighting.air(realistic=True))
            w.write_frame("cam0", i, img)
            truth[i] = (corners, visible, T)
    return root, truth


@pytest.mark.xdist_group("ti_vt")
def test_detection_matches_renderer_truth(rendered_session, tmp_path):
    root, truth = rendered_session
    det = detect_session(root, BOARD.spec, out=tmp_path / "d.json", workers=2, progress=False)
    obs = det.observations("cam0")
    assert len(obs) >= 12
    err = np.concatenate([np.linalg.norm(px - truth[f][0][ids], axis=1) for f, (ids, px) in obs.items()])
    assert all(truth[f][1][ids].all() for f, (ids, _) in obs.items())  # never a corner that is not visible
    # a few corners on the board's outer row, strongly foreshortened against the background, are off by up
    # to ~1.5 px (cornerSubPix between blurred marker edges is unstable); outlier rejection handles them
    assert np.sqrt(np.mean(err ** 2)) < 0.15 and np.percentile(err, 99) < 0.5 and err.max() < 2.0


@pytest.mark.xdist_group("ti_vt")
@pytest.mark.parametrize("backend", ["opencv", "mrcal"])
def test_calibration_from_rendered_session(rendered_session, tmp_path, backend):
    root, truth = rendered_session
    det = detect_session(root, BOARD.spec, out=tmp_path / "d.json", workers=1, progress=False)
    r = calibrate_intrinsics(det.observations("cam0"), BOARD, (640, 480), backend=backend, model="OPENCV",
                             uncertainty_distance_m=0.5)
    fx, fy, cx, cy = r.lens.intrinsics()
    t = TRUE.intrinsics()
    assert abs(fx / t[0] - 1) < 1e-3 and abs(fy / t[1] - 1) < 1e-3
    assert abs(cx - t[2]) < 0.5 and abs(cy - t[3]) < 0.5
    assert r.rms_px_per_axis < 0.12
    # mrcal's projection uncertainty at the centre is consistent with the true error there
    assert 0 < r.uncertainty["centre_px"] < 0.2
    for f in r.frames:
        assert np.abs(r.camera_from_board[f][:3, 3] - truth[f][2][:3, 3]).max() < 2e-3
