"""Validation gates on synthetic stereo observations: board corners projected through a known rig plus noise.
The true rig passes; rigs 1 mm / 0.5 degrees off fail; thresholds come from an overridable profile."""
import json

import numpy as np
import pytest

from bubblebox_cal.bundle.validation import ProfileError, load_profile, validate_observations
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.geometry.rig import Rig
from bubblebox_cal.geometry.triangulation import triangulate_midpoint
from bundle_helpers import board_poses, rot, stereo_rig, synthetic_observations

BOARD = parse_target("checkerboard:9x6:0.02")


@pytest.fixture(scope="module")
def truth():
    rig = stereo_rig("OPENCV")
    return rig, synthetic_observations(rig, BOARD, board_poses(BOARD), sigma_px=0.3)


def by_name(v, name, camera=None):
    return [c for c in v["checks"] if c["name"] == name and c.get("camera") == camera][0]


def test_triangulation_recovers_ground_truth(truth):
    rig, _ = truth
    T = board_poses(BOARD, n=1)[0]
    X = BOARD.corner_points() @ T[:3, :3].T + T[:3, 3]
    o0, d0 = rig.backproject("cam0", rig.project("cam0", X))
    o1, d1 = rig.backproject("cam1", rig.project("cam1", X))
    Y, dist, ok = triangulate_midpoint(o0, d0, o1, d1)
    assert ok.all() and np.max(np.abs(Y - X)) < 1e-9 and np.max(dist) < 1e-9


def test_true_rig_passes(truth):
    rig, obs = truth
    v = validate_observations(rig, obs, BOARD)
    assert v["verdict"] == "PASS", v["reason"]
    # noise sigma 0.3 px: two-view reprojection RMS of the midpoint is about sigma / sqrt(2)
    assert 0.15 < by_name(v, "reprojection_rms_px", "cam0")["value"] < 0.3
    assert "px (residual length)" in by_name(v, "reprojection_rms_px", "cam0")["reason"]  # the one RMS definition
    assert abs(by_name(v, "scale_error")["scale"] - 1) < 3e-4
    assert by_name(v, "kfold_holdout_px")["status"] == "NOT_RUN"
    assert v["data"]["triangulated"] == 20 * BOARD.n_corners


def _moved(rig, R=np.eye(3), t=(0, 0, 0)):
    T = rig.rig_from_camera["cam1"].copy()
    T[:3, :3] = T[:3, :3] @ R
    T[:3, 3] += t
    return Rig(rig.cameras, {"cam0": rig.rig_from_camera["cam0"], "cam1": T})


BASELINE = np.array([0.3, 0, 0.3]) / np.linalg.norm([0.3, 0, 0.3])


@pytest.mark.parametrize("label,R,t,failing", [
    ("1 mm along the baseline", np.eye(3), 1e-3 * BASELINE, "scale_error"),
    ("1 mm vertical", np.eye(3), (0, 1e-3, 0), "epipolar_rms_m"),
    ("0.5 deg about cam1 x", rot([1, 0, 0], 0.5), (0, 0, 0), "epipolar_rms_m"),
    ("0.5 deg about cam1 y", rot([0, 1, 0], 0.5), (0, 0, 0), "reprojection_rms_px"),
    ("0.5 deg about cam1 z", rot([0, 0, 1], 0.5), (0, 0, 0), "reprojection_rms_px"),
])
def test_wrong_rig_fails(truth, label, R, t, failing):
    rig, obs = truth
    v = validate_observations(_moved(rig, R, np.asarray(t, float)), obs, BOARD)
    assert v["verdict"] == "FAIL", label
    assert failing in v["reason"]
    assert any(c["name"] == failing and c["status"] == "FAIL" for c in v["checks"])


def test_profile_overrides_and_warn(truth, tmp_path):
    rig, obs = truth
    p = tmp_path / "strict.toml"
    p.write_text('name = "strict"\n[thresholds.reprojection_rms_px]\nwarn_above = 0.1\n')
    prof = load_profile(p)
    assert prof["thresholds"]["reprojection_rms_px"] == {"warn_above": 0.1, "fail_above": 0.6}
    v = validate_observations(rig, obs, BOARD, prof)
    assert v["verdict"] == "WARN" and "reprojection_rms_px (cam0)" in v["reason"]
    (tmp_path / "bad.json").write_text(json.dumps({"thresholds": {"reprojection": {"warn_above": 1}}}))
    with pytest.raises(ProfileError, match="thresholds.reprojection is unknown"):
        load_profile(tmp_path / "bad.json")


def test_too_few_views_and_poor_coverage_fail(truth):
    rig, obs = truth
    few = {c: {f: v for f, v in d.items() if f == 0} for c, d in obs.items()}
    cut = {c: {0: (ids[:3], px[:3])} for c, d in few.items() for ids, px in [d[0]]}
    v = validate_observations(rig, cut, BOARD)
    assert v["verdict"] == "FAIL" and "only 3 corners" in v["reason"]
    assert by_name(v, "coverage", "cam0")["status"] == "FAIL"


def test_uncertainty_matches_monte_carlo(truth):
    """The propagated 1-sigma error at the corridor centre against a Monte-Carlo of noisy triangulations."""
    rig, obs = truth
    v = validate_observations(rig, obs, BOARD)
    c = by_name(v, "uncertainty_centre_m")
    X = np.array(c["centre_rig_m"])
    rng = np.random.default_rng(5)
    n = 4000
    p0 = rig.project("cam0", X[None])[0] + rng.normal(scale=0.3, size=(n, 2))
    p1 = rig.project("cam1", X[None])[0] + rng.normal(scale=0.3, size=(n, 2))
    o0, d0 = rig.backproject("cam0", p0)
    o1, d1 = rig.backproject("cam1", p1)
    Y, _, _ = triangulate_midpoint(o0, d0, o1, d1)
    worst = np.sqrt(np.linalg.eigvalsh(np.cov((Y - X).T)).max())
    assert c["value"] == pytest.approx(worst, rel=0.05)
    # the default corridor centre is where the principal rays of the two cameras meet: (0, 0, 0.3)
    np.testing.assert_allclose(X, [0, 0, 0.3], atol=2e-3)


def test_build_bundle_writes_a_validated_bundle(truth, tmp_path):
    from bubblebox_cal.bundle import load_bundle
    from bubblebox_cal.bundle.build import build_bundle
    from bubblebox_cal.geometry.water import WaterConditions
    rig, obs = truth
    doc, f = build_bundle(rig, out=tmp_path / "bundle", water=WaterConditions.tank_fresh_20c(), method="test",
                          observations=obs, board=BOARD)
    assert f == tmp_path / "bundle" / "bundle.json"
    b = load_bundle(tmp_path / "bundle")
    assert b.verdict == "PASS" and b.info.water_at_calibration["conditions"]["temperature_c"] == 20.0
    assert b.water_index == pytest.approx(WaterConditions.tank_fresh_20c().refractive_index())
