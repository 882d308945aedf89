"""The optics both renderers share: the thin-lens blur circle against an independent thin-lens derivation, one
value for the board renderer (`render.Defocus`) and the bubble simulator (`bubbles.circle_of_confusion_px`),
and the kernels' normalization and widths."""
import numpy as np
import pytest

from bubblebox_cal.geometry import poses
from bubblebox_cal.simulation import bubbles, optics
from bubblebox_cal.simulation.render import Defocus
from bubblebox_cal.simulation.rig_file import load_rig


@pytest.fixture(scope="module")
def rig():
    return load_rig("bubblebox-flatport").rig("water")


def _thin_lens_blur_m(f_m, aperture_m, focus_m, distance_m):
    """Blur-circle diameter on the sensor (m) of an ideal thin lens: the sensor sits where the focus distance
    is imaged (1/f = 1/S + 1/v), a point at S images at v, and the cone of the pupil through v cuts the sensor
    in a disc of diameter A |v - v_f| / v (similar triangles)."""
    v_f = 1.0 / (1.0 / f_m - 1.0 / focus_m)
    v = 1.0 / (1.0 / f_m - 1.0 / distance_m)
    return aperture_m * np.abs(v - v_f) / v


def test_blur_circle_is_the_thin_lens_one_without_the_focal_length_against_the_focus_distance():
    f_m, pitch, A, S_f = 0.004, 5.5e-6, 0.002, 0.2
    S = np.array([0.05, 0.12, 0.199, 0.2, 0.21, 0.5, 3.0])
    exact_px = _thin_lens_blur_m(f_m, A, S_f, S) / pitch
    got = optics.blur_circle_px(f_m / pitch, A, S_f, S)
    # the documented approximation: S_f - f ~ S_f (needs f in metres to be exact)
    np.testing.assert_allclose(got, exact_px * (S_f - f_m) / S_f, rtol=1e-12, atol=1e-12)
    assert got[3] == 0.0
    assert optics.blur_circle_px(f_m / pitch, A, S_f, np.inf) == pytest.approx(f_m / pitch * A / S_f, rel=1e-15)


def test_both_renderers_compute_one_blur_circle(rig):
    cam = "cam0"
    lens = rig.cameras[cam].lens
    # the paraxial focal length is the scale of the projection on the optical axis (numeric derivative)
    px, _ = lens.project(np.array([[0.0, 0.0, 1.0], [1e-5, 0.0, 1.0], [0.0, 1e-5, 1.0]]), check_image=False)
    scale = (abs(px[1, 0] - px[0, 0]) + abs(px[2, 1] - px[0, 1])) / 2e-5
    assert optics.focal_px(lens) == pytest.approx(scale, rel=1e-6)
    f_px = float(np.mean(lens.params[:2]))
    A, S_f = 0.006, 0.206
    # points in front of cam0 at distances 0.1 .. 0.4 m (rig frame)
    S = np.linspace(0.1, 0.4, 13)
    dirs = np.array([0.05, -0.03, 1.0]) / np.linalg.norm([0.05, -0.03, 1.0])
    P = poses.transform(rig.rig_from_camera[cam], S[:, None] * dirs[None, :])
    bubble_c = bubbles.circle_of_confusion_px(rig, cam, P, S_f, A)
    board_c = 4 * Defocus(aperture_m=A, focus_m=S_f).sigma_px(rig.cameras[cam], S)
    independent = f_px * A * np.abs(S - S_f) / (S * S_f)
    np.testing.assert_allclose(bubble_c, independent, rtol=1e-12)
    np.testing.assert_allclose(board_c, independent, rtol=1e-12)


@pytest.mark.parametrize("diameter", [3.0, 7.5, 12.0])
def test_disc_kernel_is_a_normalized_pillbox_of_its_diameter(diameter):
    k = optics.disc_kernel(diameter)
    n = k.shape[0] // 2
    assert k.shape == (2 * n + 1, 2 * n + 1) and k.sum() == pytest.approx(1.0, abs=1e-15)
    yy, xx = np.mgrid[-n:n + 1, -n:n + 1]
    np.testing.assert_allclose(k, k.T, atol=1e-15)
    # a uniform disc of radius r has a variance of r^2 / 4 per axis
    assert (k * xx ** 2).sum() == pytest.approx((diameter / 2) ** 2 / 4, rel=0.05)


def test_line_kernel_is_a_normalized_box_of_its_length():
    k = optics.line_kernel(9.0, 0.0)
    assert k.dtype == np.float32 and k.sum() == pytest.approx(1.0, abs=1e-6)
    n = k.shape[0] // 2
    xx = np.arange(-n, n + 1)
    assert np.all(k[np.arange(k.shape[0]) != n] == 0)             # horizontal: one row only
    assert (k[n] * xx ** 2).sum() == pytest.approx(9.0 ** 2 / 12, rel=0.05)
