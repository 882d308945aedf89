"""Ellipsoid from the two viewing cones (bubblebox_cal.reconstruction.shape) against independent truth:
analytic tangent rays (air geometry), and single bubbles rendered by the bubble simulator through the real
refractive cameras of the bubblebox-flatport-3cam rig (cam0/cam1 at 90 deg, cam0/cam2 at 20 deg: the same
bubbles seen by a wide and a small baseline), with the simulator's ground truth (`bubble_state`)."""
import cv2
import numpy as np
import pytest

from bubblebox_cal.geometry.triangulation import triangulate_pixels
from bubblebox_cal.reconstruction import shape
from bubblebox_cal.simulation import bubbles as simulator
from bubblebox_cal.simulation.rig_file import load_rig

RIM_LEVEL = 26.0  # the simulator's rim (0.10 of full scale): the threshold is halfway to the back-light


PAIRS = {90: ("cam0", "cam1"), 20: ("cam0", "cam2")}


class _Pair:
    """One camera pair of the 3-camera rig."""
    def __init__(self, rig, deg):
        self.rig, self.cams = rig, PAIRS[deg]


@pytest.fixture(scope="module")
def rigs():
    rig = load_rig("bubblebox-flatport-3cam").rig("water")
    return {deg: _Pair(rig, deg) for deg in PAIRS}


def _truth(d_m, centre, aspect=1.0, tilt_deg=0.0, heading=0.0):
    """Simulator ground truth of one bubble at t = 0 (no zig-zag offset, axes at their mean, full tilt)."""
    b = simulator.BubbleSpec(0, 0, d_m, np.asarray(centre, float), 0.2, 0.0, 4.0, 0.0, heading, aspect,
                             np.radians(tilt_deg))
    return simulator.bubble_state(b, 0.0)


def _views(pair, st, subpixel=True, noise=0.0, seed=0):
    """Render both views, detect the outer contour like the pipeline's detection (threshold halfway between
    the back-light median and the rim level, RETR_EXTERNAL), triangulate the contour centroids."""
    out, cen = [], []
    rng = np.random.default_rng(seed)
    rig = pair.rig
    for cam in pair.cams:
        img = simulator.render(rig, cam, [st], noise=noise, rng=rng)
        bg = float(np.median(img[::4, ::4]))
        thr = 0.5 * (bg + RIM_LEVEL)
        cs, _ = cv2.findContours((img < thr).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        c = max(cs, key=cv2.contourArea).reshape(-1, 2)
        out.append((cam, c, img, thr) if subpixel else (cam, c))
        cen.append(c.mean(0))
    X, _, ok = triangulate_pixels(rig, pair.cams[0], cen[0][None], pair.cams[1], cen[1][None])
    assert ok[0]
    return out, X[0]


def _vol_err(f, st):
    return f.volume_m3 / st["volume_m3"] - 1.0


def _axis_err_deg(f, st):
    """Angle between the true symmetry axis (the simulator's third axis) and the fitted third axis."""
    return float(np.degrees(np.arccos(min(1.0, abs(st["rig_from_bubble"][:, 2] @ f.rig_from_ellipsoid[:, 2])))))


# ------------------------------------------------------------------------------------------- the residual

def _random_ellipsoid(rng):
    c = rng.normal(scale=0.01, size=3)
    a = rng.uniform(1e-3, 4e-3, size=3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    return c, a, R


def test_tangent_rays_give_zero_residual_and_cutting_rays_negative():
    """Air geometry: rays built analytically tangent to a known ellipsoid (through a surface point, direction
    in its tangent plane) have residual 0; rays through an interior point are negative; rays offset outward
    along the surface normal by h are positive and, metric, equal h to first order."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        c, a, R = _random_ellipsoid(rng)
        u = rng.normal(size=(200, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        X = c + (u * a) @ R.T                                  # surface points
        nrm = (u / a) @ R.T
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)      # outward normals
        t = np.cross(nrm, rng.normal(size=(200, 3)))
        t /= np.linalg.norm(t, axis=1, keepdims=True)           # tangent directions
        o = X - 0.3 * t
        res, tc = shape.tangency_residuals(o, t, c, a, R)
        np.testing.assert_allclose(res, 0.0, atol=1e-12)
        np.testing.assert_allclose(tc, 0.3, atol=1e-9)         # the touching point is X
        inner = c + 0.7 * (u * a) @ R.T
        res_in, _ = shape.tangency_residuals(inner - 0.3 * t, t, c, a, R)
        assert np.all(res_in < 0)
        h = 1e-3 * a.min()
        res_out, _ = shape.tangency_residuals(o + h * nrm, t, c, a, R)
        np.testing.assert_allclose(res_out, h, rtol=5e-3)


def test_metric_residual_is_exact_for_a_sphere():
    rng = np.random.default_rng(4)
    c, r = np.array([0.01, -0.02, 0.03]), 2.5e-3
    d = rng.normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    off = np.cross(d, rng.normal(size=(50, 3)))
    off /= np.linalg.norm(off, axis=1, keepdims=True)
    D = rng.uniform(0.2, 3.0, 50) * r                          # true distance of each line from the centre
    o = c + D[:, None] * off - 0.2 * d
    res, _ = shape.tangency_residuals(o, d, c, np.full(3, r), np.eye(3))
    np.testing.assert_allclose(res, D - r, atol=1e-15)


def _silhouette_rays(view_dir, r, n=64):
    """Orthographic silhouette rays of a sphere of radius r at the origin seen along unit `view_dir`."""
    d = np.asarray(view_dir, float)
    d /= np.linalg.norm(d)
    e1 = np.cross(d, [0, 0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = r * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    return pts - 1.0 * d, np.tile(d, (n, 1))


def test_two_orthographic_silhouettes_leave_a_family():
    """The two-view ambiguity, independently of the fit: along x and y the silhouettes of a sphere and of a
    vertical-axis ellipsoid with a horizontal S_xy (axes r sqrt(1.5), r sqrt(0.5) at 45 deg yaw, 13 % less
    volume) are identical -- every silhouette ray of the sphere is tangent to both; a view at 20 deg from x
    tells them apart. (Hence the vertical-axis prior is a spheroid: a free yaw and two free horizontal axes
    are not determined by two views.)"""
    r = 2e-3
    c45, s45 = np.cos(np.pi / 4), np.sin(np.pi / 4)
    R = np.array([[c45, -s45, 0], [s45, c45, 0], [0, 0, 1.0]])
    a2 = np.array([r * np.sqrt(1.5), r * np.sqrt(0.5), r])
    for view in ([1.0, 0, 0], [0, 1.0, 0]):
        o, d = _silhouette_rays(view, r)
        np.testing.assert_allclose(shape.tangency_residuals(o, d, np.zeros(3), np.full(3, r), np.eye(3))[0], 0,
                                   atol=1e-15)
        np.testing.assert_allclose(shape.tangency_residuals(o, d, np.zeros(3), a2, R)[0], 0, atol=1e-15)
    o, d = _silhouette_rays([np.cos(np.radians(20)), np.sin(np.radians(20)), 0], r)
    assert np.max(np.abs(shape.tangency_residuals(o, d, np.zeros(3), a2, R)[0])) > 0.1 * r
    assert np.prod(a2) / r ** 3 == pytest.approx(np.sqrt(0.75))


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(5)
    c, a, R = _random_ellipsoid(rng)
    o = c + rng.normal(scale=3e-3, size=(40, 3)) - np.array([0.2, 0, 0])
    d = np.tile([1.0, 0, 0], (40, 1)) + rng.normal(scale=0.01, size=(40, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    _, _, J, _ = shape.tangency_residuals(o, d, c, a, R, metric=False, jacobian=True)

    def dl(c_, a_, R_):
        return shape.tangency_residuals(o, d, c_, a_, R_, metric=False)[0]
    e = 1e-7
    num = []
    for k in range(3):
        dc = np.zeros(3)
        dc[k] = e
        num.append((dl(c + dc, a, R) - dl(c - dc, a, R)) / (2 * e))
    for k in range(3):
        da = np.zeros(3)
        da[k] = e
        num.append((dl(c, a * np.exp(da), R) - dl(c, a * np.exp(-da), R)) / (2 * e))
    for k in range(3):
        w = np.zeros(3)
        w[k] = e
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        num.append((dl(c, a, R @ (np.eye(3) + K + K @ K / 2)) - dl(c, a, R @ (np.eye(3) - K + K @ K / 2))) / (2 * e))
    np.testing.assert_allclose(J, np.array(num).T, atol=1e-6 * np.abs(J).max())
    # the fit's own parametrisations (spheroid, Cholesky shape matrix) with the volume push row
    wt = rng.uniform(0.5, 2.0, 40)
    for prior, x in (("vertical-axis", np.array([0.1, -0.2, 0.05, 0.1, -0.2])),
                     ("none", np.array([0.1, -0.2, 0.05, 0.1, -0.2, 0.05, 0.3, -0.1, 0.2]))):
        vw = 0.1 if prior == "none" else 0.0
        r0 = float(np.cbrt(np.prod(a)))
        _, Jx = shape._residuals_jacobian(o, d, x, prior, c, r0, wt, vw)
        Jn = np.array([(shape._residuals_jacobian(o, d, x + dx, prior, c, r0, wt, vw)[0]
                        - shape._residuals_jacobian(o, d, x - dx, prior, c, r0, wt, vw)[0]) / (2 * e)
                       for dx in np.eye(len(x)) * e]).T
        np.testing.assert_allclose(Jx, Jn, atol=1e-6 * np.abs(Jx).max())


def test_contour_samples_are_even_and_outward():
    # a digital disk of radius 20 px: samples evenly spaced, normals radial and outward
    m = np.zeros((80, 80), np.uint8)
    cv2.circle(m, (40, 40), 20, 1, -1)
    cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    E, N = shape.contour_samples(cs[0].reshape(-1, 2), 48, edge_offset_px=0.0)
    ang = np.unwrap(np.arctan2(E[:, 1] - 40, E[:, 0] - 40))
    steps = np.abs(np.diff(ang))
    assert steps.max() < 1.25 * steps.mean()
    radial = (E - 40) / np.linalg.norm(E - 40, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", N, radial) > 0.97)


# --------------------------------------------------------------------------- against the simulator's truth

def test_pixel_centre_contour_offset_is_handled(rigs):
    """A 4 mm sphere ~0.2 m away is ~25 px wide: taking the boundary pixels' centres as the edge loses ~0.5 px
    per side (~-12 % volume); the 0.5 px outward offset removes most of it, the sub-pixel edge nearly all."""
    st = _truth(0.004, [0.0, 0.0, 0.0])
    v_sub, X = _views(rigs[90], st)
    v_px = [x[:2] for x in v_sub]
    raw = _vol_err(shape.ellipsoid_from_silhouettes(rigs[90].rig, v_px, X, edge_offset_px=0.0), st)
    half = _vol_err(shape.ellipsoid_from_silhouettes(rigs[90].rig, v_px, X), st)
    sub = _vol_err(shape.ellipsoid_from_silhouettes(rigs[90].rig, v_sub, X), st)
    assert raw < -0.08
    assert abs(half) < 0.035
    assert abs(sub) < 0.01
    assert abs(sub) < abs(half) < abs(raw)


CASES = [(d, pos, asp) for d in (0.002, 0.004, 0.007, 0.010)
         for pos in ((0.0, 0.0, 0.0), (0.03, -0.04, 0.05), (-0.04, 0.05, -0.06)) for asp in (1.0, 1.5)]


def test_wide_baseline_untilted_volume_axes_centre(rigs):
    """90 deg, spheres and oblate vertical spheroids 2-10 mm, three corridor positions, sub-pixel edges, both
    priors on the same renders. Prior: volume within 2 % from 4 mm up (3.5 % at 2 mm), axes within 2.5 %;
    general ellipsoid: 4.5 % (5 % at 2 mm; off-centre the rays are not quite 90 deg apart)."""
    errs = {p: [] for p in shape.PRIORS}
    ax_errs = []
    for d, pos, asp in CASES:
        st = _truth(d, pos, asp)
        v, X = _views(rigs[90], st)
        for prior in shape.PRIORS:
            f = shape.ellipsoid_from_silhouettes(rigs[90].rig, v, X, prior=prior)
            assert f.success, f.message
            e = _vol_err(f, st)
            errs[prior].append(e)
            if prior == "vertical-axis":
                ax_errs.append(np.max(np.abs(f.semi_axes_m / st["semi_axes_m"] - 1)))
            big = d >= 0.004
            tol = (0.02 if big else 0.035) if prior == "vertical-axis" else (0.045 if big else 0.05)
            assert abs(e) < tol, (prior, d, pos, asp, e)
            assert np.linalg.norm(f.centre_m - st["centre_m"]) < 0.03 * d + 1e-5
    assert max(ax_errs) < 0.025
    assert np.median(np.abs(errs["vertical-axis"])) < 0.006


def test_one_millimetre_bubbles_are_fitted_and_flagged_biased(rigs):
    """1 mm (~6 px): fitted, but the rim-dominated silhouette is small; volume within -25 %..+5 %."""
    st = _truth(0.001, [0.0, 0.0, 0.0])
    v, X = _views(rigs[90], st)
    f = shape.ellipsoid_from_silhouettes(rigs[90].rig, v, X)
    assert f.success and -0.25 < _vol_err(f, st) < 0.05


def test_general_fit_recovers_tilt_at_90_where_the_prior_cannot(rigs):
    """A 20 deg tilted oblate spheroid (tilt in the plane of cam0's viewing direction): the general ellipsoid
    recovers the axis within 2 deg and the volume within 1 %; the vertical prior cannot tilt (20 deg off) and
    misses the volume by more."""
    for d in (0.004, 0.008):
        st = _truth(d, [0.0, 0.0, 0.0], 1.5, 20.0, heading=0.0)
        v, X = _views(rigs[90], st)
        fn = shape.ellipsoid_from_silhouettes(rigs[90].rig, v, X, prior="none")
        fp = shape.ellipsoid_from_silhouettes(rigs[90].rig, v, X, prior="vertical-axis")
        assert fn.success and fp.success
        assert _axis_err_deg(fn, st) < 2.0
        assert abs(_axis_err_deg(fp, st) - 20.0) < 0.5
        assert abs(_vol_err(fn, st)) < 0.01
        assert abs(_vol_err(fp, st)) > 1.5 * abs(_vol_err(fn, st))
        np.testing.assert_allclose(np.sort(fn.semi_axes_m), np.sort(st["semi_axes_m"]), rtol=0.02)


def test_ambiguity_grows_toward_the_small_baseline(rigs):
    """Same bubbles seen at 90 and at 20 deg: the ambiguity grows (at least 3x on each bubble, >= 10x in the
    median); without the prior the 20 deg volumes err a lot (the largest tangent ellipsoid stretches along the
    views' bisector: the paper's small-baseline overestimate) while the prior stays within 2 %."""
    amb = {90: [], 20: []}
    err_none = {90: [], 20: []}
    err_prior20 = []
    for d, pos in ((0.003, (0.0, 0.0, 0.0)), (0.005, (0.03, -0.04, 0.05)), (0.008, (-0.04, 0.05, -0.06))):
        st = _truth(d, pos, 1.4)
        for deg in (90, 20):
            v, X = _views(rigs[deg], st)
            fp = shape.ellipsoid_from_silhouettes(rigs[deg].rig, v, X)
            fn = shape.ellipsoid_from_silhouettes(rigs[deg].rig, v, X, prior="none")
            assert fp.success and fn.success
            assert fn.ambiguity == pytest.approx(fp.ambiguity)   # a property of the data, not of the prior
            amb[deg].append(fp.ambiguity)
            err_none[deg].append(_vol_err(fn, st))
            if deg == 20:
                err_prior20.append(_vol_err(fp, st))
                np.testing.assert_allclose(fn.volume_spheroid_m3, fp.volume_m3)
    a90, a20 = np.array(amb[90]), np.array(amb[20])
    assert np.all(a20 > 3 * a90) and np.median(a20 / a90) > 10
    assert np.all(a20 > 0.1) and np.all(a90 < 0.06)
    assert np.max(np.abs(err_none[90])) < 0.04
    assert np.min(err_none[20]) > 0.5                        # > +50 %
    assert np.max(np.abs(err_prior20)) < 0.02


# ------------------------------------------------------------------------------------------------ failures

def test_failures_are_nan_and_flagged(rigs):
    rig = rigs[90].rig
    st = _truth(0.004, [0.0, 0.0, 0.0])
    other = _truth(0.004, [0.03, 0.04, 0.06])                 # a different bubble
    v, X = _views(rigs[90], st)
    vo, _ = _views(rigs[90], other)

    def check(f):
        assert not f.success and f.message
        assert np.isnan(f.volume_m3) and np.isnan(f.equivalent_diameter_m)
        assert np.all(np.isnan(f.centre_m)) and np.all(np.isnan(f.semi_axes_m))

    check(shape.ellipsoid_from_silhouettes(rig, v[:1], X))                       # one view
    check(shape.ellipsoid_from_silhouettes(rig, [v[0], (v[1][0], v[1][1][:2])], X))  # 2-pixel contour
    check(shape.ellipsoid_from_silhouettes(rig, v, np.full(3, np.nan)))           # no centre guess
    # a wrong match: cam0's silhouette of one bubble with cam1's of another (rays that do not meet)
    check(shape.ellipsoid_from_silhouettes(rig, [v[0], vo[1]], X, prior="vertical-axis"))
    check(shape.ellipsoid_from_silhouettes(rig, [v[0], vo[1]], X, prior="none"))
    o = np.full((40, 3), np.nan)
    check(shape.ellipsoid_from_rays(o, o, np.r_[np.zeros(20), np.ones(20)], X))  # invalid rays
    with pytest.raises(ValueError, match="prior"):
        shape.ellipsoid_from_silhouettes(rig, v, X, prior="sphere")


def test_noise_keeps_the_fit_close(rigs):
    """Read noise 2/255 on both images (the pipeline's sessions use 1): a 5 mm spheroid stays within 2 %."""
    st = _truth(0.005, [0.01, -0.01, 0.02], 1.3)
    errs = []
    for seed in range(3):
        v, X = _views(rigs[90], st, noise=2.0, seed=seed)
        f = shape.ellipsoid_from_silhouettes(rigs[90].rig, v, X)
        assert f.success
        errs.append(_vol_err(f, st))
    assert np.max(np.abs(errs)) < 0.02


def test_volume_helpers_kept():
    assert shape.ellipsoid_volume(1.0, 2.0, 3.0) == pytest.approx(8.0 * np.pi)
    assert shape.equivalent_diameter(np.pi / 6 * 0.004 ** 3) == pytest.approx(0.004)


def test_batch_of_one_frame_equals_single_fits(rigs):
    """Several bubbles of one frame: one back-projection per camera gives the same ellipsoids."""
    rig = rigs[90].rig
    sts = [_truth(0.003, [0.0, 0.0, 0.0], 1.2), _truth(0.005, [0.03, -0.02, 0.04], 1.4)]
    items = [_views(rigs[90], st) for st in sts]
    batch = shape.ellipsoids_from_silhouettes(rig, items)
    for (v, X), f, st in zip(items, batch, sts):
        g = shape.ellipsoid_from_silhouettes(rig, v, X)
        assert f.success and g.success
        np.testing.assert_allclose(f.semi_axes_m, g.semi_axes_m, rtol=1e-9)
        assert abs(_vol_err(f, st)) < 0.02


def test_a_third_view_removes_the_family(rigs):
    """Off-centre the two 90 deg rays are not 90 deg apart and the largest tangent ellipsoid misses a 20 deg
    tilt by several degrees; with the third (20 deg) camera the general ellipsoid is determined: axis within
    1.5 deg, volume within 1.5 %."""
    rig = rigs[90].rig
    b = simulator.BubbleSpec(0, 0, 0.005, np.array([0.03, -0.04, 0.05]), 0.2, 0.0, 4.0, 0.0, 0.8, 1.5,
                             np.radians(20.0))
    st = simulator.bubble_state(b, 0.0)
    v01, X = _views(rigs[90], st)
    v02, _ = _views(rigs[20], st)
    two = shape.ellipsoid_from_silhouettes(rig, v01, X, prior="none")
    three = shape.ellipsoid_from_silhouettes(rig, v01 + [v02[1]], X, prior="none")
    assert two.success and three.success and three.n_views == 3
    assert _axis_err_deg(two, st) > 5.0
    assert _axis_err_deg(three, st) < 1.5
    assert abs(_vol_err(three, st)) < 0.015


def test_a_silhouette_of_two_merged_bubbles_is_refused(rigs):
    """Two 4 mm bubbles one behind the other for cam0 (one merged blob) and side by side for cam1: pairing the
    merged blob with either cam1 silhouette is refused by both priors (NaN + flag), not measured as one
    bubble of ~1.5-2x the volume."""
    rig = rigs[90].rig
    A = _truth(0.004, [0.0, 0.0, 0.0], 1.3)
    b = simulator.BubbleSpec(1, 0, 0.004, np.array([0.01, 0.003, 0.0]), 0.2, 0.0, 4.0, 0.0, 0.0, 1.3, 0.0)
    B = simulator.bubble_state(b, 0.0)
    cont = {}
    for cam in ("cam0", "cam1"):
        img = simulator.render(rig, cam, [A, B])
        thr = 0.5 * (float(np.median(img[::4, ::4])) + RIM_LEVEL)
        cs, _ = cv2.findContours((img < thr).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cont[cam] = [(cam, c.reshape(-1, 2), img, thr) for c in cs]
    assert len(cont["cam0"]) == 1 and len(cont["cam1"]) == 2
    for v1 in cont["cam1"]:
        X, _, _ = triangulate_pixels(rig, "cam0", cont["cam0"][0][1].mean(0)[None], "cam1", v1[1].mean(0)[None])
        for prior in shape.PRIORS:
            f = shape.ellipsoid_from_silhouettes(rig, [cont["cam0"][0], v1], X[0], prior=prior)
            assert not f.success and np.isnan(f.volume_m3), (prior, f.volume_m3 / A["volume_m3"])


# --------------------------------------------------------------------------- the batched fit (pipeline path)

def test_batched_spheroids_equal_the_per_bubble_least_squares_fits(rigs):
    """The pipeline's cone fit (vertical spheroid, no ambiguity measure: every bubble of a frame in one numpy
    Levenberg-Marquardt) finds the minimum scipy's MINPACK LM finds bubble by bubble, and both meet the
    simulator's truth; a bubble with one usable view fails with a message, not a number."""
    rig = rigs[90].rig
    sts = [_truth(0.003, [0.0, 0.0, 0.0], 1.2), _truth(0.005, [0.03, -0.02, 0.04], 1.4),
           _truth(0.004, [-0.02, 0.03, -0.05], 1.0)]
    items = [_views(rigs[90], st) for st in sts]
    one_view = ([items[0][0][0], (items[0][0][1][0], np.zeros((2, 2)))], items[0][1])   # degenerate 2nd view
    batch = shape.ellipsoids_from_silhouettes(rig, items + [one_view], ambiguity=False)
    for (v, X), f, st in zip(items, batch, sts):
        g = shape.ellipsoid_from_silhouettes(rig, v, X, ambiguity=True)    # per bubble, scipy least_squares
        assert f.success and g.success, (f.message, g.message)
        np.testing.assert_allclose(f.semi_axes_m, g.semi_axes_m, rtol=2e-5)
        np.testing.assert_allclose(f.centre_m, g.centre_m, atol=1e-8)
        assert f.rms_m == pytest.approx(g.rms_m, rel=1e-3) and f.n_rays == g.n_rays and f.n_views == 2
        assert abs(_vol_err(f, st)) < 0.03
    assert not batch[-1].success and np.isnan(batch[-1].volume_m3) and "2 views" in batch[-1].message


def test_contour_samples_batch_equals_one_by_one():
    m = np.zeros((90, 120), np.uint8)
    cv2.circle(m, (30, 40), 17, 1, -1)
    cv2.ellipse(m, (85, 45), (22, 9), 30, 0, 360, 1, -1)
    cs = [c.reshape(-1, 2) for c in cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]]
    cs.append(np.array([[3, 3], [4, 4]]))                                   # too short: refused
    for off in (0.5, 0.0, "pixel-centre"):
        E, N, ok = shape.contour_samples_batch(cs, 48, edge_offset_px=off)
        assert ok.tolist() == [True, True, False] and np.all(np.isnan(E[2]))
        for c, e, n in zip(cs[:2], E, N):
            e1, n1 = shape.contour_samples(c, 48, edge_offset_px=off)
            np.testing.assert_allclose(e, e1, atol=1e-9)
            np.testing.assert_allclose(n, n1, atol=1e-9)


def test_silhouette_axes_batch_equals_one_by_one(rigs):
    rig = rigs[90].rig
    items = []
    for st in (_truth(0.003, [0.0, 0.0, 0.0], 1.2), _truth(0.005, [0.03, -0.02, 0.04], 1.4)):
        for cam in ("cam0", "cam1"):
            img = simulator.render(rig, cam, [st])
            vv, uu = np.nonzero(img < 0.5 * (np.median(img) + RIM_LEVEL))
            px = np.c_[uu, vv].astype(float)
            items.append((cam, px, st["centre_m"]))
    H, V, U = shape.silhouette_axes_batch(rig, [(c, rig.backproject(c, px), x) for c, px, x in items])
    for (c, px, x), h, v, u in zip(items, H, V, U):
        h1, v1, u1 = shape.silhouette_axes(rig, c, px, x)
        assert h == pytest.approx(h1, rel=1e-12) and v == pytest.approx(v1, rel=1e-12)
        np.testing.assert_allclose(u, u1, atol=1e-15)


def _spheroid_silhouette_rays(c, ah, av, n=48):
    """Orthographic silhouette rays of the vertical spheroid (ah, ah, av) at c seen along x and along y."""
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    o1 = c + np.c_[np.full(n, -1.0), ah * np.cos(phi), av * np.sin(phi)]
    o2 = c + np.c_[ah * np.cos(phi), np.full(n, -1.0), av * np.sin(phi)]
    return np.r_[o1, o2], np.r_[np.tile([1.0, 0, 0], (n, 1)), np.tile([0, 1.0, 0], (n, 1))]


def test_compiled_spheroid_solve_equals_the_numpy_batch_and_the_truth():
    """The pipeline's spheroid LM (numba, bubble by bubble) and the numpy batch (`_solve_spheroids_numpy`)
    reach the constructed spheroids (tangent rays of known semi-axes) with the same convergence flags, also
    with padded rows (an invalid ray, o = d = 0, weight 0): they used to turn the residuals NaN, and the
    bubble came back as the starting sphere flagged converged."""
    rng = np.random.default_rng(2)
    truth = [(np.array([0.01, -0.02, 0.3]), 0.002, 0.0015), (np.array([-0.03, 0.01, 0.25]), 0.0031, 0.0024),
             (np.array([0.0, 0.02, 0.35]), 0.0012, 0.0011)]
    O, D, M = [], [], []
    for b, (c, ah, av) in enumerate(truth):
        o, d = _spheroid_silhouette_rays(c, ah, av)
        m = np.ones(len(o))
        if b != 1:
            pad = rng.choice(len(o), 3, replace=False)
            o[pad], d[pad], m[pad] = 0.0, 0.0, 0.0
        O.append(o), D.append(d), M.append(m)
    O, D, M = np.stack(O), np.stack(D), np.stack(M)
    c0 = np.stack([c + 2e-4 for c, _, _ in truth])
    r0 = np.array([0.9 * ah for _, ah, _ in truth])
    with np.errstate(invalid="ignore", divide="ignore"):
        x0, ok0 = shape._solve_spheroids_numpy(O, D, M, c0, r0)
    x1, ok1 = shape._solve_spheroids(O, D, M, c0, r0)
    assert ok0.all() and ok1.all()
    np.testing.assert_allclose(x1, x0, rtol=0, atol=1e-7)
    for x in (x0, x1):
        for (c, ah, av), xb, cb, rb in zip(truth, x, c0, r0):
            np.testing.assert_allclose(cb + rb * xb[:3], c, rtol=0, atol=1e-9)
            np.testing.assert_allclose(rb * np.exp(xb[[3, 4]]), [ah, av], rtol=1e-7)
