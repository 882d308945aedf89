"""Caustic check: caustic vs the Treibitz closed form, single-viewpoint cameras, the perspective fit vs OpenCV,
the bubble-volume method, water conditions."""
import cv2
import numpy as np
import pytest

from bubblebox_cal.analysis import caustic as C
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.dome import DomePort
from bubblebox_cal.geometry.housings.flat import FlatPort
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.simulation import default_cameras as dc

LENS = LensModel("PINHOLE", [500.0, 500.0, 319.5, 239.5], 640, 480)


def _tilted(deg):
    t = np.radians(deg)
    return np.array([np.sin(t), 0.0, np.cos(t)])


@pytest.mark.parametrize("tilt_deg", [0.0, 6.0])
@pytest.mark.parametrize("layers", [[], [(0.0, 1.52)]], ids=["interface", "zero-thickness-glass"])
def test_thin_flat_port_caustic_is_treibitz_closed_form(tilt_deg, layers):
    """Treibitz et al. (PAMI 2012): a thin interface at distance d, relative index n; the ray crossing the
    interface at radius r touches the caustic at radius (1 - 1/n²) r³/d² on the far side of the axis and at
    d - d n (1 + (1 - 1/n²) r²/d²)^(3/2) along it. Derived independently of the envelope computation."""
    d, n = 0.015, 1.3343
    normal = _tilted(tilt_deg)
    cam = Camera(LENS, FlatPort(normal, d, layers, n))
    c = C.caustic(cam, n=21)
    # the axis found from the rays alone is the port normal through the projection centre
    assert np.allclose(c.axis_direction, normal, atol=1e-9)
    assert np.linalg.norm(c.axis_point) < 1e-9
    assert c.axis_rms_m < 1e-12
    o, _, _ = cam.backproject_valid(c.pixels)           # where each ray crosses the interface
    o_perp = o - (o @ normal)[:, None] * normal
    r = np.linalg.norm(o_perp, axis=1)
    R_tb, Z_tb = C.treibitz_thin_port_caustic(r, d, n)
    off = (c.sheet == 1) & (r > 1e-4)
    # signed radius along the ray's own radial direction: the caustic point is across the axis
    x_perp = c.points - (c.points @ normal)[:, None] * normal
    signed = np.einsum("ni,ni->n", x_perp, o_perp / np.maximum(r, 1e-300)[:, None])
    assert np.abs(signed[off] - R_tb[off]).max() < 1e-8
    assert np.abs(c.axial[off] - Z_tb[off]).max() < 1e-8
    # the other sheet lies on the axis where each ray crosses it: d - r / tan(theta_w) (Snell, by hand)
    on = c.sheet == 0
    sin_w = np.sin(np.arctan(r / d)) / n
    Z_axis = d - r / np.tan(np.arcsin(sin_w))
    assert c.radial[on].max() < 1e-8
    assert np.abs(c.axial[on & (r > 1e-4)] - Z_axis[on & (r > 1e-4)]).max() < 1e-8
    # extents: from the axis crossing of the most central ray to the tangential point of the most marginal one
    rmin, rmax = r.min(), r.max()
    R_t, Z_t = C.treibitz_thin_port_caustic(np.array([rmin, rmax]), d, n)
    z_axis_min = d - rmin / np.tan(np.arcsin(np.sin(np.arctan(rmin / d)) / n)) if rmin > 0 else d - n * d
    assert c.radial_extent_m == pytest.approx(abs(R_t[1]), rel=1e-6)
    assert c.axial_extent_m == pytest.approx(z_axis_min - Z_t[1], rel=1e-6)


def test_camera_without_housing_has_zero_caustic_and_is_perspective_ok():
    cam = Camera(dc.bubblebox_lens())
    c = C.caustic(cam, n=15)
    assert c.axial_extent_m == 0.0 and c.radial_extent_m == 0.0
    r = C.check(cam, (0.1, 0.3), n=15, n_depths=4)
    assert r.verdict == C.PERSPECTIVE_OK
    assert r.max_reprojection_error_px < 1e-6
    assert r.max_3d_error_m < 1e-9
    assert abs(r.bubble_volume_error_max) < 1e-9
    # the best perspective model of a perspective camera is that camera (OpenCV parameters, centre at 0)
    assert np.allclose(r.fit.lens.params, cam.lens.params, rtol=1e-7, atol=1e-9)
    assert np.linalg.norm(r.fit.virtual_centre) < 1e-9


def test_dome_centred_on_the_projection_centre_is_single_viewpoint():
    """Rays through a dome's centre hit both surfaces at normal incidence: no refraction, no caustic, and
    the in-air lens itself is the best perspective model."""
    lens = dc.bubblebox_lens()
    cam = Camera(lens, DomePort([0.0, 0.0, 0.0], 0.043, 0.007, 1.4734, 1.3444))
    c = C.caustic(cam, n=15)
    assert c.axial_extent_m < 1e-9 and c.radial_extent_m < 1e-9
    r = C.check(cam, (0.06, 0.3), n=15, n_depths=4)
    assert r.verdict == C.PERSPECTIVE_OK
    assert r.max_reprojection_error_px < 1e-6
    assert np.allclose(r.fit.lens.params, lens.params, rtol=1e-7, atol=1e-9)


def test_decentred_dome_axis_is_through_its_centre():
    cam = dc.bubblebox_dome_camera()
    c = C.caustic(cam, n=15)
    centre = cam.housing.centre
    assert np.allclose(c.axis_direction, centre / np.linalg.norm(centre), atol=1e-7)
    assert 1e-7 < c.axial_extent_m < 1e-3      # small but real


def test_default_flat_port_is_refractive_required():
    cam = dc.bubblebox_flatport_camera()
    r = C.check(cam, (0.110, 0.306), n=21, n_depths=5)
    assert r.verdict == C.REFRACTIVE_REQUIRED
    assert r.max_reprojection_error_px > 10 * C.DEFAULT_THRESHOLD_PX
    assert r.caustic_axial_extent_m > 5e-3 and r.caustic_radial_extent_m > 1e-3
    assert np.allclose(r.caustic.axis_direction, cam.housing.normal, atol=1e-9)
    # the same result is perspective-ok for a threshold above its worst error (the threshold is honoured)
    loose = C.check(cam, (0.110, 0.306), threshold_px=r.max_reprojection_error_px * 1.01, n=21, n_depths=5)
    assert loose.verdict == C.PERSPECTIVE_OK


def test_fit_error_shrinks_when_the_working_range_shrinks():
    cam = dc.bubblebox_flatport_camera()
    errs = [C.check(cam, rng, n=17, n_depths=5).max_reprojection_error_px
            for rng in [(0.11, 0.306), (0.16, 0.26), (0.195, 0.215)]]
    assert errs[0] > errs[1] > errs[2]


def test_perspective_fit_reaches_opencv_calibrate_camera_optimum():
    """Independent optimiser: cv2.calibrateCamera on the same pixel <-> point pairs as one non-planar view
    (intrinsic guess = the in-air lens, k3 fixed to match OPENCV) must not find a lower RMS than our fit."""
    cam = dc.bubblebox_flatport_camera()
    px, X, _, ok = C.points_at_depths(cam, C.pixel_grid(1024, 1024, 17), np.linspace(0.11, 0.306, 5))
    px, X = px[ok], X[ok]
    fit = C.fit_perspective(cam, (0.11, 0.306), samples=(px, X))
    ours = np.sqrt(np.mean(np.sum((fit.project(X) - px) ** 2, axis=1)))
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
    K0 = cam.lens.camera_matrix()
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 500, 1e-14)
    rms_cv, K, dist, rv, tv = cv2.calibrateCamera([X.astype(np.float32)], [px.astype(np.float32)], (1024, 1024),
                                                  K0.copy(), np.zeros(5), flags=flags, criteria=crit)
    # OpenCV works in float32 points; compare its solution evaluated in float64
    proj, _ = cv2.projectPoints(X, rv[0], tv[0], K, dist)
    rms_cv64 = np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - px) ** 2, axis=1)))
    assert ours <= rms_cv64 * (1 + 1e-4)
    assert ours == pytest.approx(rms_cv64, rel=2e-2)
    assert ours == pytest.approx(fit.cost_rms_px, rel=1e-9)


def test_bubble_volume_method_against_a_known_scale_error():
    """A perspective model whose focal length is s times the truth sees every length at a known depth 1/s
    times too small: the volume error is s^-3 - 1 everywhere."""
    cam = Camera(LENS)
    s = 1.02
    wrong = C.PerspectiveFit(lens=LENS.with_params(LENS.params * np.array([s, s, 1, 1])),
                             virtual_from_camera=np.eye(4), cost_rms_px=0.0, nfev=0)
    err, _ = C.bubble_volume_error(cam, wrong, depth=0.2, diameter=0.005, n=5)
    assert err.shape == (5 * 4,) and np.all(np.isfinite(err))   # every bubble of the inset grid is in view
    assert np.allclose(err, s ** -3 - 1, atol=1e-9)


def test_keeping_the_tank_calibration_at_depth():
    cam = dc.bubblebox_flatport_camera()
    same = C.water_effect(cam, dc.TANK_WATER_INDEX, (0.11, 0.306), n=11, n_depths=3)
    assert same["refractive_max_px"] < 1e-6
    small = C.water_effect(cam, dc.TANK_WATER_INDEX + 0.002, (0.11, 0.306), n=11, n_depths=3)
    deep = C.water_effect(cam, dc.DEEP_SEA_WATER_INDEX, (0.11, 0.306), n=11, n_depths=3)
    assert 0 < small["refractive_max_px"] < deep["refractive_max_px"]
    assert deep["refractive_max_px"] > 1.0          # 0.01 in n at 70° matters: re-index at deployment


def test_camera_in_water_floods_every_water_layer():
    """Snell: n sin(angle to the normal) is invariant through a parallel stack, so the deployed ray's angle
    follows from the in-air one and the new index alone, whatever the gap and wall are."""
    cam = C.camera_in_water(dc.bubblebox_flatport_camera(), 1.3444)
    px = C.pixel_grid(1024, 1024, 7)
    d_air, _ = cam.lens.unproject(px)
    _, d_w, _ = cam.backproject_valid(px)
    n = cam.housing.normal
    s_air = np.linalg.norm(np.cross(d_air, n), axis=1)
    s_w = np.linalg.norm(np.cross(d_w, n), axis=1)
    assert np.allclose(s_air, 1.3444 * s_w, atol=1e-12)
    assert [i for _, i in cam.housing.layers] == [dc.BOROSILICATE_INDEX, 1.3444, dc.PMMA_INDEX]


def test_bad_values_are_rejected():
    cam = dc.bubblebox_flatport_camera()
    with pytest.raises(ValueError, match="near < far"):
        C.check(cam, (0.3, 0.05))
    with pytest.raises(ValueError, match="outside the housing"):
        C.check(cam, (0.01, 0.02))
    with pytest.raises(ValueError, match="threshold"):
        C.check(cam, (0.11, 0.3), threshold_px=0)


def test_nested_models_and_the_rational_fold_guard():
    """FULL_OPENCV contains OPENCV, so its least-squares RMS can only be lower; and its fit must stay
    one-to-one at every sample (the rational model otherwise drifts past its fold radius on the dome)."""
    flat = dc.bubblebox_flatport_camera()
    a = C.check(flat, (0.11, 0.306), model="OPENCV", n=15, n_depths=4)
    b = C.check(flat, (0.11, 0.306), model="FULL_OPENCV", n=15, n_depths=4)
    assert b.fit.prior_px > 0 or b.rms_reprojection_error_px <= a.rms_reprojection_error_px * (1 + 1e-9)
    dome = C.check(dc.bubblebox_dome_camera(), (0.11, 0.306), model="FULL_OPENCV", n=31, n_depths=7)
    assert dome.invalid_samples == 0
    assert dome.verdict == C.PERSPECTIVE_OK


def test_gopro_centre_is_perspective_ok_whole_image_is_not():
    """The paper (§2.2.2): for the centre bubble area of a low-resolution GoPro mounted very close to the
    interface the caustic is negligible and a perspective calibration can be used — not for the whole image."""
    cam = dc.gopro_flat_camera()
    whole = C.check(cam, (0.15, 0.35), n=15, n_depths=4)
    centre = C.check(cam, (0.15, 0.35), n=15, n_depths=4, roi=(480, 260, 800, 460))
    assert whole.verdict == C.REFRACTIVE_REQUIRED
    assert centre.verdict == C.PERSPECTIVE_OK
    assert centre.caustic_radial_extent_m < 0.05 * whole.caustic_radial_extent_m
    with pytest.raises(ValueError, match="region of interest"):
        C.check(cam, (0.15, 0.35), roi=(800, 260, 480, 460))


def test_thick_tilted_multilayer_caustic_against_meridional_closed_form():
    """Any parallel stack (here the Bubble Box port + water gap + acrylic wall, tilted 1.5°): in the plane of
    refraction a ray leaving at angle θ to the normal reaches the last surface at radius ρ(θ) = Σ h_k tan θ_k
    (sin θ_k = sin θ / n_k) and continues at θ_w; the envelope of the lines R = ρ + (Z − D) tan θ_w is at
    Z = D − ρ'(θ) / (d tan θ_w / dθ). Independent of the 3-D determinant and the finite differences."""
    cam = dc.bubblebox_flatport_camera()
    h = cam.housing
    nrm = h.normal
    c = C.caustic(cam, n=15)
    assert np.allclose(c.axis_direction, nrm, atol=1e-9)
    m = c.sheet == 1
    d_air, _ = cam.lens.unproject(c.pixels[m])
    th = np.arccos(np.clip(d_air @ nrm, -1, 1))
    keep = th > 0.02                                   # away from the axis, where the sheets meet
    th = th[keep]
    heights = np.array([h.distance] + [t for t, _ in h.layers])
    indices = np.array([h.inner_index] + [i for _, i in h.layers])
    s = np.sin(th)[:, None] / indices[None, :]
    th_k = np.arcsin(s)
    rho = np.sum(heights * np.tan(th_k), axis=1)
    drho = np.sum(heights / np.cos(th_k) ** 2 * (np.cos(th)[:, None] / (indices * np.cos(th_k))), axis=1)
    th_w = np.arcsin(np.sin(th) / h.outer_index)
    dtan_w = np.cos(th) / (h.outer_index * np.cos(th_w) ** 3)
    D = heights.sum()
    Z = D - drho / dtan_w
    R = rho + (Z - D) * np.tan(th_w)
    assert np.abs(c.axial[m][keep] - Z).max() < 1e-8
    assert np.abs(c.radial[m][keep] - np.abs(R)).max() < 1e-8
