"""--estimate / --fix / --tie: names as result.json spells them, groups, wildcards, and the bad inputs (exit 2,
named, nothing written); out-of-domain trial steps and failed projections inside the solver."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import calib_scenes as S
from bubblebox_cal.calibration.adjustment import Adjustment, Estimate, View
from bubblebox_cal.calibration.correspondences import correspondences_document
from bubblebox_cal.calibration.parameters import ParameterSpecError, select
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.dome import DomePort
from bubblebox_cal.geometry.housings.flat import FlatPort


def _cams():
    return {"cam0": Camera(S.LENS, FlatPort([0, 0, 1], 0.02, [(0.01, 1.49), (0.3, 1.333)], 1.0)),
            "cam1": Camera(S.LENS, FlatPort([0, 0, 1], 0.03, [(0.01, 1.49), (0.3, 1.333)], 1.0))}


def test_groups_names_and_wildcards():
    cams = _cams()
    est, names = select(cams, "focal,housing[*].distance,housing[cam0].thickness_1,pose")
    assert est.lens == {"cam0": ["fx", "fy"], "cam1": ["fx", "fy"]}          # cx, cy are not freed with f
    assert est.housing == {"cam0": ["distance", "thickness_1"], "cam1": ["distance"]}
    assert list(est.camera_poses) == ["cam1"]                                   # the rig frame's is not
    est, _ = select(cams, "principal_point")
    assert est.lens == {"cam0": ["cx", "cy"], "cam1": ["cx", "cy"]}
    est, _ = select(cams, "housing,lens[cam1]", "housing[*].distance,lens[cam1].k1")
    assert est.housing == {"cam0": ["normal_a", "normal_b"], "cam1": ["normal_a", "normal_b"]}
    assert "k1" not in est.lens["cam1"] and "fx" in est.lens["cam1"]
    est, names = select(cams, "housing,pose", ties=[["cam0", "cam1"]])
    assert est.housing == {} and est.shared_interfaces["cam0+cam1"][1] == ["normal_a", "normal_b", "distance"]
    assert "interface[cam0+cam1].distance" in names


@pytest.mark.parametrize("estimate,fix,words", [
    ("housing[cam0].thicknes_1", "", ["thicknes_1", "housing[cam0].{normal_a,normal_b,distance,thickness_0"]),
    ("housing", "lens[cam9].fx", ["cam9", "lens[cam0].{fx,fy,cx,cy"]),
    ("housing[cam0].distance", "housing[cam0].distance", ["both estimated", "housing[cam0].distance"]),
    ("pose", "camera_pose[cam1].tx", ["estimated or fixed whole"]),
])
def test_bad_specs_name_the_entry_and_the_valid_names(estimate, fix, words):
    with pytest.raises(ParameterSpecError) as e:
        select(_cams(), estimate, fix)
    for w in words:
        assert w in str(e.value), str(e.value)


def _views_two_cameras(cams):
    rng = np.random.default_rng(2)
    X = S.BOARD.corner_points()
    T = poses.matrix_from_rt([0.2, 0.3, 0.0], [-0.05, -0.05, 0.5])
    return [View(k, 0, X, c.project(poses.transform(T, X)) + rng.normal(0, 0.1, (len(X), 2))) for k, c in cams.items()]


@pytest.mark.parametrize("args,words", [
    (["--estimate", "housing,lens[cam0].focal"], ["lens[cam0].focal", "valid"]),
    (["--estimate", "housing", "--fix", "housing"], ["both estimated"]),
    (["--estimate", "housing,housing[cam0].distance", "--fix", "housing[cam0].distance"], ["both estimated"]),
    (["--estimate", "pose,housing", "--tie", "cam0,cam1"], ["cam0", "cam1", "not the same interface"]),
    (["--estimate", "pose,housing", "--tie", "cam0,cam2"], ["no flat port", "cam2"]),
    (["--tie", "cam0,cam7"], ["cam7"]),
])
def test_cli_bad_selection_exit_2_nothing_written(tmp_path, args, words):
    cams = _cams()
    cams["cam1"] = Camera(S.LENS, FlatPort([0, 0, 1], 0.03, [(0.01, 1.52)], 1.0))   # another stack
    cams["cam2"] = Camera(S.LENS, DomePort([0, 0, 0], 0.05, 0.01, 1.49, 1.333))
    doc = correspondences_document(cams, _views_two_cameras(cams))
    (tmp_path / "c.json").write_text(json.dumps(doc))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "solve", str(tmp_path / "c.json"), "--out",
                        str(out), *args], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    for w in words:
        assert w in r.stderr, r.stderr
    assert not out.exists()


def _tank_adjustment(thickness0=0.3, lens=None, shift=(0.0, 0.0, 0.0)):
    truth = Camera(S.LENS, FlatPort([0, 0, 1], 0.05, [(0.3, 1.333)], 1.0))
    X = np.vstack([S.BOARD.corner_points(), poses.transform(poses.matrix_from_rt([0, 1.0, 0], [0.15, 0, 0]),
                                                              S.BOARD.corner_points())])
    T = poses.matrix_from_rt([0.2, -0.5, 0.0], [-0.05, -0.05, 0.7])
    px, ok = truth.project_valid(poses.transform(T, X))
    v = View("cam0", 0, X[ok], px[ok])
    start = Camera(S.LENS, FlatPort([0, 0, 1], 0.05, [(thickness0, 1.333)], 1.0))
    T0 = T.copy()
    T0[:3, 3] += shift
    return Adjustment({"cam0": start}, [v], {"cam0": np.eye(4)}, {0: T0},
                      Estimate(lens={"cam0": lens or []}, housing={"cam0": ["thickness_0"]})), T


def test_out_of_domain_trial_steps_cost_more_never_raise():
    """A negative thickness or focal length inside the solver: a finite penalty that grows with the violation
    (the step is rejected and shortened), not a HousingError / LensModelError."""
    adj, _ = _tank_adjustment(lens=["fx"])
    i_t = adj.parameter_names.index("housing[cam0].thickness_0")
    i_f = adj.parameter_names.index("lens[cam0].fx")
    c0 = float(np.sum(adj.residual_vector(adj.x0) ** 2))
    costs = []
    for dt in (-0.31, -0.5, -1.0):
        x = adj.x0.copy()
        x[i_t] = dt
        r = adj.residual_vector(x)
        assert np.all(np.isfinite(r))
        costs.append(float(np.sum(r ** 2)))
    assert c0 < costs[0] < costs[1] < costs[2]
    x = adj.x0.copy()
    x[i_f] = -100.0
    assert np.all(np.isfinite(adj.residual_vector(x))) and float(np.sum(adj.residual_vector(x) ** 2)) > c0
    # a solve from a far start (thickness 0.03 for 0.3) with the default soft-L1 loss neither raises nor
    # ends outside the domain
    adj, _ = _tank_adjustment(thickness0=0.03)
    res = adj.solve()
    assert res.cameras["cam0"].housing.layers[0][0] == pytest.approx(0.3, abs=2e-3)


def test_failed_projections_never_cheaper_than_the_start():
    """A start whose residuals exceed 100 px: the state where every projection fails (target behind the camera)
    costs more than the start, so the solver can never walk there (it did with a fixed 100 px)."""
    adj, T = _tank_adjustment(thickness0=0.05, shift=(0.25, 0.0, 0.0))
    r0 = adj.residual_vector(adj.x0)
    assert np.max(np.abs(r0)) > 100
    adj.solve(max_nfev=1)    # sets the rule for this solve from its start
    x = adj.x0.copy()
    i = adj.parameter_names.index("target_pose[0].tz")
    x[i] = -0.7                                                   # every point behind the camera
    assert np.isfinite(adj.residual_vector(x)).all()
    assert np.sum(adj.residual_vector(x) ** 2) > np.sum(r0 ** 2)


def test_housing_workflow_estimate_and_fix():
    """calibrate_housing (the `housing` CLI's library call) with --estimate / --fix: a fixed distance stays at its
    start, the glass thickness is estimated when named, the focal length alone is freed without cx, cy."""
    from bubblebox_cal.calibration.workflows import calibrate_housing

    rng = np.random.default_rng(6)
    truth = {"cam0": Camera(S.LENS, S.flat([0.01, 0.0, 1], 0.02))}
    views, _ = S.observe(truth, {"cam0": np.eye(4)}, S.board_poses(6, rng, bisector_deg=0.0, tilt_sigma=0.4,
                                                                   spread=0.05), rng)
    start = Camera(S.LENS, S.flat([0, 0, 1], 0.02))
    rep = calibrate_housing(start, views, estimate="housing,focal", fix="housing[cam0].distance",
                            compare_perspective=False)
    names = [n for n in rep.result.parameter_names if not n.startswith("target_pose")]
    assert names == ["lens[cam0].fx", "lens[cam0].fy", "housing[cam0].normal_a", "housing[cam0].normal_b"]
    assert rep.result.cameras["cam0"].housing.distance == 0.02
    assert rep.result.values[names.index("lens[cam0].fx")] == pytest.approx(S.LENS.params[0], rel=2e-3)
