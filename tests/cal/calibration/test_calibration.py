"""Refractive housing and stereo calibration against ground truth, and degenerate inputs explained."""
import json
import subprocess
import sys

import numpy as np
import pytest

import calib_scenes as S
from bubblebox_cal.calibration.adjustment import View
from bubblebox_cal.calibration.correspondences import correspondences_document
from bubblebox_cal.calibration.initialization import InitializationError
from bubblebox_cal.calibration.workflows import DegenerateInputError, calibrate_housing, calibrate_stereo
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.triangulation import triangulate_midpoint


def _check_rotation(result, err):
    """Rig rotation error within the issue's 0.02° and within 3 sigma of the reported covariance (sigma: the
    RMS length of the rotation error, sqrt(trace); ~0.0065° for 40 pairs of the 247-corner board, so 0.02° is
    ~3 sigma - see docs/calibration.md for the seed sweep)."""
    e = np.degrees(np.linalg.norm(poses.rt_from_matrix(err)[0]))
    sd = np.degrees(np.linalg.norm(list(result.std_of("camera_pose[cam1].r").values())))
    assert 0 < sd < 0.0085
    assert e <= 0.02 and e < 3 * sd, (e, sd)


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(a @ b, -1, 1)))


@pytest.fixture(scope="module")
def flat_stereo():
    """The Bubble Box flat ports (air | 10 mm glass | 78 mm water | 6 mm acrylic wall | water), two cameras at
    90°, 40 synchronized pairs of the 247-corner board in the corridor (the recommended protocol), 0.3 px noise;
    started from the design port (normal on the optical axis)."""
    from bubblebox_cal.geometry.housings.flat import FlatPort
    from bubblebox_cal.simulation.default_cameras import bubblebox_flatport_camera

    rng = np.random.default_rng(7)
    cam = bubblebox_flatport_camera()
    h = cam.housing
    truth = {"cam0": cam,
             "cam1": Camera(cam.lens, h.apply_update(np.r_[0.008, -0.006, 0.0005, np.zeros(len(h.layers))]))}
    rig = S.rig_90()
    boards = S.corridor_board_poses(40, rng, board=S.STEREO_BOARD)
    views, exact = S.observe(truth, rig, boards, rng, board=S.STEREO_BOARD)
    nominal = {k: Camera(cam.lens, FlatPort([0, 0, 1], 0.012, h.layers, h.outer_index)) for k in truth}
    rep = calibrate_stereo(nominal, views, refine_housings=True, n_samples=50)
    return truth, rig, boards, views, exact, rep


@pytest.mark.xdist_group("flat_stereo")
def test_flat_stereo_recovers_housings_and_rig(flat_stereo):
    truth, rig, _, _, _, rep = flat_stereo
    r = rep.result
    for k in truth:
        h, ht = r.cameras[k].housing, truth[k].housing
        assert abs(h.distance - ht.distance) < 0.1e-3, k
        assert _angle_deg(h.normal, ht.normal) < 0.1, k
    err = poses.invert(rig["cam1"]) @ r.rig_from_camera["cam1"]
    assert np.linalg.norm(err[:3, 3]) < 0.1e-3
    _check_rotation(r, err)
    # 0.3 px per coordinate -> 2-D RMS about 0.3 * sqrt(2)
    assert 0.35 < r.rms_px < 0.50
    assert not r.rank_deficient and r.n_invalid == 0


@pytest.mark.xdist_group("flat_stereo")
def test_flat_stereo_3d_distances_at_the_corridor(flat_stereo):
    """Triangulate the exact corner pixels through the calibrated rig; board distances within 0.1 mm RMS."""
    truth, rig, boards, views, exact, rep = flat_stereo
    r = rep.result
    X = S.STEREO_BOARD.corner_points()
    errs = []
    for f in range(len(boards)):
        if ("cam0", f) not in exact or ("cam1", f) not in exact:
            continue
        ids0, px0 = exact[("cam0", f)]
        ids1, px1 = exact[("cam1", f)]
        common, i0, i1 = np.intersect1d(ids0, ids1, return_indices=True)
        if len(common) < 4:
            continue
        rays = []
        for k, px in (("cam0", px0[i0]), ("cam1", px1[i1])):
            o, d = r.cameras[k].backproject(px)
            T = r.rig_from_camera[k]
            rays.append((poses.transform(T, o), poses.rotate(T, d)))
        P = triangulate_midpoint(rays[0][0], rays[0][1], rays[1][0], rays[1][1])[0]
        D = np.linalg.norm(P[:, None] - P[None], axis=-1)
        Dt = np.linalg.norm(X[common][:, None] - X[common][None], axis=-1)
        errs.append((D - Dt)[np.triu_indices(len(common), 1)])
    errs = np.concatenate(errs)
    assert errs.size > 1000
    assert np.sqrt(np.mean(errs ** 2)) < 0.1e-3


@pytest.mark.xdist_group("flat_stereo")
def test_perspective_fit_is_measurably_worse_for_flat_ports(flat_stereo):
    """Measurably: more than 5 % above the refractive RMS, the trust rule's margin (~20 standard errors of an RMS
    of ~19 000 residuals); ~1.10x here with the boards held inside the corridor."""
    rep = flat_stereo[-1]
    assert rep.perspective["rms_px"] > 1.05 * rep.result.rms_px
    assert rep.trust.startswith("refractive")


@pytest.mark.xdist_group("flat_stereo")
def test_uncertainty_covers_the_truth(flat_stereo):
    truth, rig, _, _, _, rep = flat_stereo
    r = rep.result
    for k in truth:
        s = r.std_of(f"housing[{k}].distance")[f"housing[{k}].distance"]
        assert 0 < s < 0.2e-3
        assert abs(r.cameras[k].housing.distance - truth[k].housing.distance) < 4 * s + 1e-6
    assert 0 < rep.triangulation_std_m < 0.5e-3


def test_housing_jointly_with_intrinsics_when_no_in_air_calibration_exists():
    """Lens and housing from underwater views alone (start 2 % off in focal length): weaker than with in-air
    intrinsics, as expected, but the truth lies within the reported uncertainty."""
    from bubblebox_cal.simulation.default_cameras import bubblebox_flatport_camera

    rng = np.random.default_rng(1)
    cam = bubblebox_flatport_camera()
    views, _ = S.observe({"cam0": cam}, {"cam0": np.eye(4)},
                         S.board_poses(30, rng, bisector_deg=0.0, tilt_sigma=0.5, spread=0.06), rng)
    p = cam.lens.params.copy()
    p[:2] *= 1.02
    p[2] += 5
    h0 = cam.housing.apply_update(np.r_[0.01, -0.01, 0.002, np.zeros(len(cam.housing.layers))])
    rep = calibrate_housing(Camera(cam.lens.with_params(p), h0), views, lens_params=cam.lens.param_names,
                            compare_perspective=False)
    r = rep.result
    got = r.cameras["cam0"]
    sd = r.std_of("lens[cam0].fx")["lens[cam0].fx"]
    assert abs(got.lens.params[0] - cam.lens.params[0]) < max(4 * sd, 0.05) and sd < 2.0  # px
    sd = r.std_of("housing[cam0].distance")["housing[cam0].distance"]
    assert abs(got.housing.distance - cam.housing.distance) < 4 * sd and sd < 1e-3
    assert r.rms_px < 0.45


def test_dome_housing_centre_offset():
    rng = np.random.default_rng(3)
    c_true = np.array([0.0012, -0.0008, 0.0015])
    truth = {"cam0": Camera(S.LENS, S.dome(c_true))}
    boards = S.board_poses(25, rng, bisector_deg=0.0, tilt_sigma=0.35, spread=0.05)
    views, _ = S.observe(truth, {"cam0": np.eye(4)}, boards, rng)
    rep = calibrate_housing(Camera(S.LENS, S.dome([0, 0, 0])), views, compare_perspective=False)
    c = rep.result.cameras["cam0"].housing.centre
    assert np.linalg.norm(c - c_true) < 0.1e-3


def test_fronto_parallel_boards_are_refused():
    rng = np.random.default_rng(4)
    truth = {"cam0": Camera(S.LENS, S.flat([0, 0, 1], 0.02))}
    boards = S.board_poses(12, rng, fronto=True, spread=0.05)
    views, _ = S.observe(truth, {"cam0": np.eye(4)}, boards, rng)
    with pytest.raises(DegenerateInputError, match="fronto-parallel"):
        calibrate_housing(Camera(S.LENS, S.flat([0, 0, 1], 0.025)), views)


def test_too_few_views_are_refused():
    rng = np.random.default_rng(5)
    truth = {"cam0": Camera(S.LENS, S.flat([0, 0, 1], 0.02))}
    views, _ = S.observe(truth, {"cam0": np.eye(4)}, S.board_poses(2, rng, bisector_deg=0.0), rng)
    with pytest.raises(DegenerateInputError, match="at least"):
        calibrate_housing(Camera(S.LENS, S.flat([0, 0, 1], 0.025)), views)


def test_board_seen_by_only_one_camera_at_a_time_is_explained():
    rng = np.random.default_rng(6)
    cams = {k: Camera(S.LENS, S.flat([0, 0, 1], 0.02)) for k in ("cam0", "cam1")}
    rig = S.rig_90()
    boards = S.board_poses(12, rng)
    views, _ = S.observe(cams, rig, boards, rng)
    views = [v for v in views if (v.camera == "cam0") == (v.frame % 2 == 0)]  # never both in one frame
    with pytest.raises(InitializationError, match="share no synchronized frame"):
        calibrate_stereo(cams, views, compare_perspective=False)


def test_unsynchronized_pairs_are_detected():
    rng = np.random.default_rng(8)
    cams = {k: Camera(S.LENS, S.flat([0, 0, 1], 0.02)) for k in ("cam0", "cam1")}
    rig = S.rig_90()
    boards = S.board_poses(16, rng)
    v0, _ = S.observe({"cam0": cams["cam0"]}, rig, boards, rng)
    # cam1 saw the board 1/30 s later: it moved by ~5 mm and rotated a little in every frame
    moved = [poses.matrix_from_rt(rng.normal(0, 0.02, 3), rng.normal(0, 0.005, 3)) @ T for T in boards]
    v1, _ = S.observe({"cam1": cams["cam1"]}, rig, moved, rng)
    with pytest.raises(DegenerateInputError, match="unsynchronized"):
        calibrate_stereo(cams, v0 + v1, compare_perspective=False)


def test_solve_cli_single_image_of_a_3d_target(tmp_path):
    """One image of a non-planar target (two boards at 90°) -> the flat-port housing, through the CLI."""
    rng = np.random.default_rng(9)
    truth = Camera(S.LENS, S.flat([0.015, 0.01, 1], 0.021))
    X = S.BOARD.corner_points()
    B = poses.matrix_from_rt([0, np.radians(90), 0], [0.2, 0, 0])  # second board at 90° to the first
    target = np.vstack([X, poses.transform(B, X)])
    T = poses.matrix_from_rt([0.1, np.radians(225), 0.05], [0.0, -0.07, 0.18])
    px, ok = truth.project_valid(poses.transform(T, target))
    assert ok.sum() > 80
    views = [View("cam0", 0, target[ok], px[ok] + rng.normal(0, 0.1, (int(ok.sum()), 2)))]
    doc = correspondences_document({"cam0": Camera(S.LENS, S.flat([0, 0, 1], 0.025))}, views)
    (tmp_path / "corr.json").write_text(json.dumps(doc))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "solve", str(tmp_path / "corr.json"),
                        "--estimate", "housing,pose", "--out", str(out), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "result.json").read_text())
    assert res["rms_px"] < 0.3
    h = res["cameras"]["cam0"]["housing"]
    s = res["parameters"]["housing[cam0].distance"]["std"]
    assert 0 < s < 1e-3  # one image determines the distance to about half a millimetre
    assert abs(h["distance"] - 0.021) < max(4 * s, 1e-4)
    assert _angle_deg(np.asarray(h["normal"]), truth.housing.normal) < 0.5
    assert (out / "cam0.camera.json").exists()


def test_solve_cli_bad_input_exit_2(tmp_path):
    (tmp_path / "c.json").write_text(json.dumps({"format": "bubblebox-correspondences", "version": 1,
                                                 "cameras": {}, "images": []}))
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "solve", str(tmp_path / "c.json"),
                        "--estimate", "housing", "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and "c.json" in r.stderr and "cameras" in r.stderr


def test_solver_jacobian_matches_central_differences():
    """The analytic sparse Jacobian (lens, housing, poses) against central differences of the residuals, at a
    port normal 2° away from the start (as when refining the design port to the real one): the solver's housing
    coordinates are a delta from the start, so the local derivatives must be chained through the update."""
    from bubblebox_cal.calibration.adjustment import Adjustment, Estimate
    from bubblebox_cal.calibration.initialization import initial_poses

    rng = np.random.default_rng(11)
    truth = {k: Camera(S.LENS, S.flat([0.02, -0.01, 1], 0.02)) for k in ("cam0", "cam1")}
    views, _ = S.observe(truth, S.rig_90(), S.corridor_board_poses(4, rng), rng)
    st = initial_poses(truth, views)
    adj = Adjustment(truth, st.views, st.rig_from_camera, st.rig_from_target,
                     Estimate(lens={"cam0": ["fx", "k1"]},
                              housing={"cam1": ["normal_a", "normal_b", "distance", "thickness_1"]},
                              camera_poses=["cam1"]))
    x = adj.x0 + rng.normal(0, 1e-4, adj.x0.size)
    i = adj.parameter_names.index("housing[cam1].normal_a")
    x[i:i + 2] = [0.03, -0.02]
    Ja = adj.solver_jacobian(x).toarray()
    Jn = adj.jacobian(x, step=1e-6).toarray()
    names = adj.parameter_names
    # every column here has the same meaning in both; a zero column (a water gap between water layers moves
    # nothing) is compared on the scale of the whole Jacobian
    scale = np.maximum(np.abs(Jn).max(axis=0), 1e-4 * np.abs(Jn).max())
    assert np.max(np.abs(Ja - Jn) / scale) < 1e-5, names


def test_kfold_holdout_generalizes_on_good_data_and_runs_in_validation():
    """Held-out frames reproject about as well as the calibrated ones (0.3 px noise -> ~0.42 px 2-D RMS)."""
    from bubblebox_cal.bundle.validation import load_profile, validate_observations
    from bubblebox_cal.geometry.rig import Rig

    rng = np.random.default_rng(12)
    truth = {k: Camera(S.LENS, S.flat([0.01, 0.01, 1], 0.02)) for k in ("cam0", "cam1")}
    rig = S.rig_90()
    views, _ = S.observe(truth, rig, S.board_poses(16, rng, tilt_sigma=0.5, spread=0.06), rng)
    obs = {}
    for v in views:
        obs.setdefault(v.camera, {})[v.frame] = (v.ids, v.pixels)
    prof = load_profile(None)
    prof["kfold_folds"] = 3
    res = validate_observations(Rig(truth, rig), obs, S.BOARD, prof)
    kf = next(c for c in res["checks"] if c["name"] == "kfold_holdout_px")
    assert kf["status"] == "PASS", kf
    assert 0.35 < kf["value"] < 0.6 and kf["value"] < 1.3 * kf["train_rms_px"]


def test_deepsea_dome_stereo_against_ground_truth():
    """The default deep-sea cameras (10 cm domes, decentred): 40 pairs at 90° (the recommended protocol), 0.3 px
    noise; domes refined."""
    from bubblebox_cal.simulation.default_cameras import bubblebox_dome_camera

    rng = np.random.default_rng(0)
    cam = bubblebox_dome_camera()
    truth = {"cam0": cam, "cam1": cam}
    rig = S.rig_90()
    views, _ = S.observe(truth, rig, S.corridor_board_poses(40, rng, board=S.STEREO_BOARD), rng,
                         board=S.STEREO_BOARD)
    start = {k: Camera(cam.lens, cam.housing.apply_update([0.001, -0.001, 0.001])) for k in truth}
    r = calibrate_stereo(start, views, refine_housings=True, compare_perspective=False, n_samples=0).result
    for k in truth:
        assert np.linalg.norm(r.cameras[k].housing.centre - cam.housing.centre) < 0.1e-3
    err = poses.invert(rig["cam1"]) @ r.rig_from_camera["cam1"]
    assert np.linalg.norm(err[:3, 3]) < 0.1e-3
    _check_rotation(r, err)


def test_stereo_tells_its_phases():
    """`calibrate_stereo(log=...)` says each phase as it starts (the stereo CLI prints them: progress in a log)."""
    rng = np.random.default_rng(8)
    cams = {k: Camera(S.LENS, S.flat([0, 0, 1], 0.02)) for k in ("cam0", "cam1")}
    rig = S.rig_90()
    views, _ = S.observe(cams, rig, S.board_poses(16, rng), rng)
    said = []
    calibrate_stereo(cams, views, compare_perspective=False, n_samples=5, log=said.append)
    assert [s.split(" ")[0] for s in said] == ["initial", "bundle", "triangulation"]
