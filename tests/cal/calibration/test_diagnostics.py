"""calibration.diagnostics against independent truth: degenerate lens models (the issue's coefficients, a fold
found by dense sampling), refusal in favour of a smaller model in both intrinsics backends (judged by the true
lens over the whole image), RMS / outlier findings naming the images that carry the residual."""
import numpy as np
import pytest

from bubblebox_cal.calibration import diagnostics as D
from bubblebox_cal.calibration.intrinsics import calibrate_intrinsics
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.calibration.workflows import DegenerateInputError, _check_determined
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.simulation.render import corner_ground_truth
from ti_synth import random_poses

BOARD = parse_target("checkerboard:9x7:0.030")  # the issue's board: 8 x 6 inner corners, 30 mm
SIZE = (1440, 1080)
TRUE = LensModel("OPENCV", [2416, 2416, 720, 540, -0.1, 0.1, 0, 0], *SIZE)


def _obs(n, rng, noise=0.3, **kw):
    cam = Camera(TRUE)
    obs = {}
    for i, T in enumerate(random_poses(BOARD, n, rng, **kw)):
        px, vis = corner_ground_truth(cam, T, BOARD)
        ids = np.flatnonzero(vis)
        obs[i] = (ids, px[ids] + rng.normal(0, noise, (len(ids), 2)))
    return obs


def _grid_error(lens):
    """Worst pixel distance from the true projection, over the whole image, of the true rays at 1 m."""
    u, v = np.meshgrid(np.linspace(0, SIZE[0] - 1, 25), np.linspace(0, SIZE[1] - 1, 19))
    q = np.c_[u.ravel(), v.ravel()]
    rays, ok = TRUE.unproject(q)
    px, valid = lens.project(rays[ok], check_image=False)
    e = np.linalg.norm(px - q[ok], axis=1)
    return float(np.max(np.where(valid, e, np.inf)))


def test_the_issues_coefficients_are_beyond_a_real_lens():
    lens = LensModel("FULL_OPENCV", [2416, 2416, 720, 540, -26.9, 177, 0, 0, 59, 0, 0, 0], *SIZE)
    codes = {c for c, _ in D.lens_model_problems(lens)}
    assert "coefficients" in codes
    assert D.lens_model_problems(TRUE) == []


def test_a_fold_inside_the_image_is_found():
    """k1 = -1 folds at r = 1/sqrt(3) (distorted 0.385); the image corner is at 0.6: dense sampling of the
    radial map (independent of the model's closed-form fold radius) shows it decreasing inside the image."""
    lens = LensModel("OPENCV", [1000, 1000, 719.5, 539.5, -1.0, 0, 0, 0], *SIZE)
    r = np.linspace(0, 1.0, 2001)
    rd = np.hypot(*(lens.distort(np.c_[r, 0 * r]) - [719.5, 539.5]).T) / 1000
    corner = np.hypot(720, 540) / 1000
    assert np.any((np.diff(rd) < 0) & (rd[1:] < corner))
    assert "fold" in {c for c, _ in D.lens_model_problems(lens)}


def test_degenerate_full_opencv_is_refused_in_favour_of_a_smaller_model_opencv_backend():
    """8 near-fronto views of the issue's board at 1-1.3 m: OpenCV's rational fit goes absurd (|k| in the
    thousands; the true lens has |k| <= 0.1). Refused; the absurd model cannot even image the true rays of the
    whole image (no finite projection somewhere), the smaller model does, within tens of pixels of the truth (the
    views, all near the centre, leave the corners extrapolated)."""
    obs = _obs(8, np.random.default_rng(0), distance=(1.0, 1.3), tilt_deg=(5, 20), spread=0.03)
    kept = calibrate_intrinsics(obs, BOARD, SIZE, backend="opencv", model="FULL_OPENCV", keep_model=True,
                                uncertainty_distance_m=1.0)
    assert kept.model == "FULL_OPENCV" and "degenerate-model" in {f.code for f in kept.findings}
    r = calibrate_intrinsics(obs, BOARD, SIZE, backend="opencv", model="FULL_OPENCV", uncertainty_distance_m=1.0)
    assert r.model != "FULL_OPENCV"
    assert r.model_refusals[0]["model"] == "FULL_OPENCV"
    assert any("radial coefficients beyond" in x for x in r.model_refusals[0]["reasons"])
    assert any("FULL_OPENCV refused" in n for n in r.notes)
    assert np.max(np.abs(kept.lens.distortion())) > 100 * np.max(np.abs(TRUE.distortion()))
    assert not np.isfinite(_grid_error(kept.lens)) and _grid_error(r.lens) < 50


def test_too_uncertain_model_is_refused_mrcal_backend():
    """mrcal's regularized fit stays sane but its uncertainty at 1 m (mrcal's own figure) is several px: a smaller
    model that fits as well replaces it. (Over the unobserved image corners the smaller model is not closer to the
    truth in general - neither is determined there; the WARN that remains says to take more views.)"""
    obs = _obs(8, np.random.default_rng(0), distance=(1.0, 1.3), tilt_deg=(5, 20), spread=0.03)
    kept = calibrate_intrinsics(obs, BOARD, SIZE, backend="mrcal", model="FULL_OPENCV", keep_model=True,
                                uncertainty_distance_m=1.0)
    r = calibrate_intrinsics(obs, BOARD, SIZE, backend="mrcal", model="FULL_OPENCV", uncertainty_distance_m=1.0)
    assert kept.uncertainty["max_px"] > 1.0
    assert r.model != "FULL_OPENCV" and any("uncertainty" in x for x in r.model_refusals[0]["reasons"])
    assert r.uncertainty["max_px"] < kept.uncertainty["max_px"]
    assert r.rms_px < 1.05 * kept.rms_px


@pytest.mark.parametrize("backend", ["opencv", "mrcal"])
def test_good_views_keep_the_requested_model_and_verdict_ok(backend):
    obs = _obs(30, np.random.default_rng(1), distance=(0.5, 0.9), tilt_deg=(25, 50), spread=0.25)
    r = calibrate_intrinsics(obs, BOARD, SIZE, backend=backend, model="OPENCV", uncertainty_distance_m=1.0)
    assert r.model == "OPENCV" and r.model_refusals == []
    assert r.verdict == "OK", [f.line() for f in r.findings]
    # one RMS definition: residual length; 0.3 px per axis -> ~0.3 sqrt(2)
    assert abs(r.rms_px / (0.3 * np.sqrt(2)) - 1) < 0.1
    assert r.rms_px_per_axis == pytest.approx(r.rms_px / np.sqrt(2))


def test_wrong_detections_in_a_few_views_are_named():
    """Four of 20 views with their last row on the white border (2 squares off, the issue's failure): the
    finding names those views as the worst, and says it is bad detections in a few images."""
    rng = np.random.default_rng(2)
    obs = _obs(20, rng, distance=(0.9, 1.3), tilt_deg=(15, 45), spread=0.2)
    bad = [3, 8, 12, 17]
    labels = {f: f"img{f:03d}.png" for f in obs}
    W = BOARD.inner_x
    for f in bad:
        ids, px = obs[f]
        rows = ids // W
        step = px[rows == rows.max()].mean(0) - px[rows == rows.max() - 1].mean(0)
        px[rows == rows.max()] += 0.6 * step
    r = calibrate_intrinsics(obs, BOARD, SIZE, backend="opencv", model="OPENCV", uncertainty_distance_m=None,
                             labels=labels)
    f = {x.code: x for x in r.findings}
    assert r.verdict == "WARN" and "many-outliers" in f
    assert "bad detections in a few images" in f["many-outliers"].message
    assert {i["image"] for i in f["many-outliers"].images[:4]} == {labels[k] for k in bad}


def test_noise_everywhere_is_blamed_on_spec_or_model_not_a_few_images():
    obs = _obs(20, np.random.default_rng(3), noise=1.5, distance=(0.9, 1.3), tilt_deg=(15, 45), spread=0.2)
    r = calibrate_intrinsics(obs, BOARD, SIZE, backend="opencv", model="OPENCV", uncertainty_distance_m=None)
    f = {x.code: x for x in r.findings}
    assert "high-rms" in f and "spread over all images" in f["high-rms"].message
    assert "wrong target spec" in f["high-rms"].message


def test_principal_point_refusal_explains_the_decentring_trade_off():
    class R:
        rank_deficient = ["lens[cam0].cx", "target_pose[3].rx"]
    with pytest.raises(DegenerateInputError) as e:
        _check_determined(R())
    msg = str(e.value)
    assert "lens[cam0].cx" in msg and "decentring" in msg and "intrinsics" in msg and "--estimate-intrinsics" in msg
    assert "target_pose" not in msg


def test_a_smaller_model_that_fits_worse_does_not_replace_a_distorted_lens():
    """A real OPENCV lens (k1 -0.1) seen without corners near the image corners: the fitted OPENCV model's
    extrapolation folds just inside the corners, but a PINHOLE fits clearly worse than the noise allows (the
    lens is distorted): the model stays, with a degenerate-model WARN, and the focal length stays near truth."""
    from bubblebox_cal.calibration.intrinsics import calibrate_intrinsics
    from bubblebox_cal.calibration.targets import parse_target
    from bubblebox_cal.geometry.lenses import LensModel
    from ti_synth import random_poses

    board = parse_target("checkerboard:9x6:0.03")
    lens = LensModel("OPENCV", [900, 905, 640, 480, -0.1, 0.02, 1e-4, -2e-4], 1280, 960)
    rng = np.random.default_rng(3)
    obs = {}
    for f, T in enumerate(random_poses(board, 25, rng)):
        P = board.corner_points() @ T[:3, :3].T + T[:3, 3]
        px, ok = lens.project(P)
        obs[f] = (np.flatnonzero(ok), px[ok] + rng.normal(0, 0.3, (ok.sum(), 2)))
    r = calibrate_intrinsics(obs, board, (1280, 960), backend="opencv", model="OPENCV", source="synthetic",
                             uncertainty_distance_m=None)
    assert r.model == "OPENCV" and r.model_refusals == []
    assert abs(r.lens.params[0] / 900 - 1) < 3e-3
    assert any(f.code == "degenerate-model" for f in r.findings)
