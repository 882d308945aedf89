"""OpenPTV `.ori` / `.addpar` / `ptv.par` -> camera + pose: against OpenPTV itself (the `optv` package: cameras
built and written with its API, its multimedia projection, its exact ray-tracing triangulation, its target
recognition for the pixel origin), against liboptv's formulas written out here, and the refusals."""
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
    angles = Rotation.from_matrix(dm).as_euler("XYZ")       # OpenPTV's dm = Rx(omega) Ry(phi) Rz(kappa)
    rows = [" ".join(map(str, X0)), " ".join(f"{a:.12f}" for a in angles)] + [" ".join(map(str, r)) for r in dm] + \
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
    return np.c_[x1 / PIX + IMX / 2, -y1 / PIX + IMY / 2] - 0.5     # OpenPTV pixel corner-origin -> OpenCV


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
    ori = _write(tmp_path, dm, [0, 0, 500])
    lines = ori.read_text().splitlines()
    ori.write_text("\n".join([lines[0], "0 0 0.1"] + lines[2:]) + "\n")   # angles no longer those of dm
    with pytest.raises(OpenPTVError, match="angles"):
        load_camera(ori)


# --- against OpenPTV itself (optv, liboptv's Python bindings) ----------------------------------------------------
def _optv_scene(tmp, scx=1.0):
    """Two OpenPTV cameras built with optv's API and written with its own writer, a ptv.par read back by optv.
    Camera 1: principal-point offset, no distortion; camera 2: radial + decentering distortion and scx."""
    from optv.calibration import Calibration
    from optv.parameters import ControlParams
    (tmp / "parameters").mkdir(exist_ok=True)
    (tmp / "parameters" / "ptv.par").write_text("\n".join(
        ["2", "img/cam1", "cal/cam1.tif", "img/cam2", "cal/cam2.tif", "1", "0", "1", str(IMX), str(IMY), str(PIX),
         str(PIX), "0", "1.0", "1.49", "1.33", "5.0"]) + "\n")
    cpar = ControlParams(2)
    cpar.read_control_par(str(tmp / "parameters" / "ptv.par"))
    mm = cpar.get_multimedia_params()
    assert (mm.get_n1(), mm.get_n2()[0], mm.get_n3(), mm.get_d()[0]) == (1.0, 1.49, 1.33, 5.0)
    assert tuple(cpar.get_image_size()) == (IMX, IMY)
    specs = [dict(pos=[60.0, -20.0, 500.0], angs=[0.05, 0.12, 0.1], prim_point=[0.08, -0.05, 50.0],
                  rad_dist=[0, 0, 0], decent=[0, 0], affine=[1.0, 0]),
             dict(pos=[-70.0, 30.0, 520.0], angs=[-0.06, -0.13, -0.2], prim_point=[0.0, 0.0, 50.0],
                  rad_dist=[2e-5, -1e-8, 0], decent=[3e-5, -2e-5], affine=[scx, 0])]
    cals, cams = [], []
    for i, spec in enumerate(specs):
        cal = Calibration(glass=np.array([4.0, -3.0, 120.0]), **{k: np.array(v, float) for k, v in spec.items()})
        ori, add = tmp / f"cam{i + 1}.tif.ori", tmp / f"cam{i + 1}.tif.addpar"
        cal.write(str(ori).encode(), str(add).encode())
        back = Calibration()
        back.from_file(str(ori).encode(), str(add).encode())       # what OpenPTV itself makes of the files
        cals.append(back)
        cams.append(load_camera_with_pose(ori))
    rng = np.random.default_rng(3)
    P = rng.uniform(-40, 40, (60, 3)) * [1, 1, 0.5] - [0, 0, 30]   # mm, in the water below the glass (z < 120)
    ours = [cam.project(poses.transform(poses.invert(w), P * 1e-3)) for cam, w in cams]
    assert all(c.housing is not None for c, _ in cams) and not np.isnan(np.concatenate(ours)).any()
    return cpar, cals, P, ours


def test_pixel_origin_is_openptv_target_recognition():
    """OpenPTV's own detector reports a blob centred on pixel column i, row j at (i + 0.5, j + 0.5): its pixel
    coordinates have the first pixel's corner at 0, bubblebox's (OpenCV's) its centre."""
    from optv.parameters import ControlParams, TargetParams
    from optv.segmentation import target_recognition
    cpar = ControlParams(1, image_size=(64, 48), pixel_size=(0.01, 0.01))
    tpar = TargetParams(discont=5, gvthresh=[20] * 4, pixel_count_bounds=(1, 100), xsize_bounds=(1, 20),
                        ysize_bounds=(1, 20), min_sum_grey=10)
    img = np.zeros((48, 64), np.uint8)
    img[10:13, 20:23] = 100
    img[11, 21] = 200                                  # symmetric blob, centre pixel column 21, row 11
    img[30, 40] = 150                                  # a single pixel
    found = target_recognition(img, tpar, 0, cpar)
    pos = sorted(tuple(found[i].pos()) for i in range(len(found)))
    assert pos == [pytest.approx((21.5, 11.5), abs=1e-9), pytest.approx((40.5, 30.5), abs=1e-9)]


def test_projection_matches_optv_multimedia_projection(tmp_path):
    """Our exact refractive projection vs optv's image_coordinates (approximate multimedia model, issue 19:
    up to ~7e-3 px) + metric_to_pixel, in OpenPTV pixels (bubblebox + 0.5). scx = 1: optv 0.3.2's forward
    distortion also scales y by scx, its back-projection does not (module docstring); scx is tested below."""
    from optv.imgcoord import image_coordinates
    from optv.transforms import convert_arr_metric_to_pixel
    cpar, cals, P, ours = _optv_scene(tmp_path)
    for cal, got in zip(cals, ours):
        want = convert_arr_metric_to_pixel(image_coordinates(P, cal, cpar.get_multimedia_params()), cpar)
        assert np.abs(got + 0.5 - want).max() < 1e-2
        assert np.abs(got - want).max() > 0.49           # the half pixel is there, not inside the tolerance


def _flat(cpar, cal, px_openptv):
    """OpenPTV flat metric coordinates of OpenPTV pixels: pixel_to_metric, then optv's own forward distortion
    inverted by fixed-point iteration to round-off (optv's distorted_to_flat stops at ~4e-4 px), minus the
    principal point (liboptv flat_to_dist: distorted = distort(flat + (xh, yh)))."""
    from optv.transforms import convert_arr_pixel_to_metric, distort_arr_brown_affine
    m = convert_arr_pixel_to_metric(px_openptv, cpar)
    f = m.copy()
    for _ in range(100):
        f = f + (m - distort_arr_brown_affine(f, cal))
    assert np.abs(distort_arr_brown_affine(f, cal) - m).max() < 1e-12
    return f - cal.get_primary_point()[:2]


def test_projection_matches_optv_exact_ray_tracing(tmp_path):
    """Our pixels, taken to OpenPTV's flat metric coordinates with optv's functions and triangulated by optv's
    exact ray tracing through the glass (multi_cam_point_positions), give back the 3-D points to round-off: pose,
    lens, distortion, pixel origin and the glass as a flat port all agree with OpenPTV."""
    from optv.orientation import multi_cam_point_positions
    cpar, cals, P, ours = _optv_scene(tmp_path)
    targets = np.stack([_flat(cpar, cal, got + 0.5) for cal, got in zip(cals, ours)], axis=1)
    X, rcm = multi_cam_point_positions(targets, cpar, cals)
    assert np.abs(X - P).max() < 1e-8 and rcm.max() < 1e-8            # mm; 1 px ~ 0.1 mm here
    targets = np.stack([_flat(cpar, cal, got) for cal, got in zip(cals, ours)], axis=1)
    assert np.abs(multi_cam_point_positions(targets, cpar, cals)[0] - P).max() > 1e-2   # the half pixel matters


def test_affine_scale_follows_optv_back_projection(tmp_path):
    """scx != 1: the importer scales x only, as OpenPTV's back-projection (distorted_to_flat, used by its
    triangulation) does; optv's distorted_to_flat is iterative (~4e-4 px), hence the looser tolerance."""
    from optv.orientation import multi_cam_point_positions
    from optv.transforms import convert_arr_pixel_to_metric, distorted_to_flat
    cpar, cals, P, ours = _optv_scene(tmp_path, scx=1.001)
    targets = np.stack([distorted_to_flat(convert_arr_pixel_to_metric(got + 0.5, cpar), cal)
                        for cal, got in zip(cals, ours)], axis=1)
    X, _ = multi_cam_point_positions(targets, cpar, cals)
    assert np.abs(X - P).max() < 1e-3
