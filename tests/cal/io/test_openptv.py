"""OpenPTV `.ori` / `.addpar` / `ptv.par` -> camera + pose, against OpenPTV's own formulas written out here
(liboptv img_coord / flat_to_dist / distort_brown_affin / metric_to_pixel), and the refusals."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bubblebox_cal import load_camera
from bubblebox_cal.geometry import poses
from bubblebox_cal.io.camera_files import load_camera_with_pose
from bubblebox_cal.io.openptv import OpenPTVError

IMX, IMY, PIX = 1280, 1024, 0.012


def _write(tmp, dm, X0, xh=0.0, yh=0.0, cc=60.0, glass=(0.0, 0.0, 0.0), add=(0, 0, 0, 0, 0, 1, 0), d=5.0):
    rows = [" ".join(map(str, X0)), "0 0 0"] + [" ".join(map(str, r)) for r in dm] + \
           ["", f"{xh} {yh}", str(cc), "", " ".join(map(str, glass))]
    (tmp / "cam1.tif.ori").write_text("\n".join(rows) + "\n")
    (tmp / "cam1.tif.addpar").write_text(" ".join(map(str, add)) + "\n")
    (tmp / "parameters").mkdir(exist_ok=True)
    (tmp / "parameters" / "ptv.par").write_text("\n".join(
        ["1", "img/cam1", "cal/cam1.tif", "1", "0", "1", str(IMX), str(IMY), str(PIX), str(PIX), "0",
         "1.0", "1.49", "1.33", str(d)]) + "\n")
    return tmp / "cam1.tif.ori"


def _ptv_pixels(P, dm, X0, xh, yh, cc, add):
    """OpenPTV's own chain for points P (mm, world), no multimedia."""
    k1, k2, k3, p1, p2, scx, she = add
    p = (P - X0) @ dm                        # dm^T (X - X0)
    x = -cc * p[:, 0] / p[:, 2] + xh
    y = -cc * p[:, 1] / p[:, 2] + yh
    r2 = x * x + y * y
    rad = k1 * r2 + k2 * r2**2 + k3 * r2**3
    x1 = x + x * rad + p1 * (r2 + 2 * x * x) + 2 * p2 * x * y
    y1 = y + y * rad + p2 * (r2 + 2 * y * y) + 2 * p1 * x * y
    x1, y1 = scx * x1 - np.sin(she) * y1, np.cos(she) * y1
    return np.c_[x1 / PIX + IMX / 2, -y1 / PIX + IMY / 2]


@pytest.mark.parametrize("xh,yh,add", [(0.1, -0.05, (0, 0, 0, 0, 0, 1.0, 0)),
                                       (0.0, 0.0, (2e-5, -1e-8, 0, 3e-5, -2e-5, 1.001, 0))])
def test_projection_matches_openptv(tmp_path, xh, yh, add):
    dm = Rotation.from_rotvec([0.03, -0.02, 0.2]).as_matrix()   # OpenPTV cameras look along -z of their frame
    X0 = np.array([20.0, -30.0, 600.0])
    ori = _write(tmp_path, dm, X0, xh, yh, 60.0, add=add)
    cam, world_from_camera = load_camera_with_pose(ori)
    rng = np.random.default_rng(1)
    P = rng.uniform(-50, 50, (50, 3)) * [1, 1, 0.3]                   # mm, near the world origin
    want = _ptv_pixels(P, dm, X0, xh, yh, 60.0, add)
    got = cam.project(poses.transform(poses.invert(world_from_camera), P * 1e-3))
    ok = np.all((want > 0) & (want < [IMX, IMY]), axis=1)
    assert ok.sum() > 20
    assert np.max(np.abs(got[ok] - want[ok])) < 1e-6


def test_glass_vector_becomes_a_flat_port(tmp_path):
    dm = np.eye(3)
    X0 = np.array([0.0, 0.0, 500.0])
    cam = load_camera(_write(tmp_path, dm, X0, glass=(0.0, 0.0, 100.0), d=5.0))
    h = cam.housing
    # glass from z = 100 (water side) to 105 mm; camera at z = 500 looking down: 395 mm of air, normal +z (camera)
    assert h.distance == pytest.approx(0.395) and h.layers[0] == pytest.approx((0.005, 1.49))
    assert h.normal == pytest.approx([0, 0, 1]) and h.outer_index == pytest.approx(1.33)


def test_refusals(tmp_path):
    dm = np.eye(3)
    ori = _write(tmp_path, dm, [0, 0, 500], add=(0, 0, 0, 0, 0, 1, 0.01))
    with pytest.raises(OpenPTVError, match="shear"):
        load_camera(ori)
    ori = _write(tmp_path, dm, [0, 0, 500], xh=0.5, add=(1e-4, 0, 0, 0, 0, 1, 0))
    with pytest.raises(OpenPTVError, match="principal point"):
        load_camera(ori)
    ori = _write(tmp_path, dm * 1.1, [0, 0, 500])
    with pytest.raises(OpenPTVError, match="rotation"):
        load_camera(ori)
