"""Flat ports (any stack of parallel layers): checked against Snell's law (angle form, written here), Fermat's
principle (an independent convex minimization of the optical path length) and back-projection."""
import numpy as np
import pytest
from scipy.optimize import minimize

from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.base import HousingError
from bubblebox_cal.geometry.housings.flat import FlatPort, tangent_basis
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.geometry.refraction import refract


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


TILTED = unit([0.08, -0.05, 1.0])
STACKS = {
    "calibmar air|glass|water": FlatPort(unit([0.0131, -0.0045, 0.9999]), 0.0253, [(0.01, 1.49)], 1.333),
    "thick glass, tilted": FlatPort(TILTED, 0.02, [(0.06, 1.52)], 1.34),
    "bubble box air|port|water|acrylic|water": FlatPort(
        TILTED, 0.03, [(0.012, 1.49), (0.05, 1.333), (0.008, 1.49)], 1.333),
    "tank air|water|air": FlatPort(unit([-0.03, 0.02, 1.0]), 0.4, [(0.3, 1.333)], 1.0),
    "bare interface air|water": FlatPort([0.0, 0.0, 1.0], 0.01, [], 1.333),
}
LENS = LensModel("OPENCV", [1400.0, 1395.0, 962.0, 598.0, -0.08, 0.03, 0.0008, -0.0004], 1920, 1200)


def snell_angle_form(d, m, n1, n2):
    """Textbook Snell: split d into the normal and tangential parts, keep the tangent, scale the sine."""
    c = d @ m
    t = d - c * m
    s = np.linalg.norm(t)
    if s < 1e-300:
        return d.copy()
    s2 = n1 / n2 * s
    assert s2 < 1
    return np.sqrt(1 - s2 * s2) * m + s2 * t / s


def path_from_direction(port, d0):
    """Vertices (on every surface) and segment directions of the ray leaving the centre along d0, built with
    the angle-form Snell law."""
    m = port.normal
    x = d0 * port.distance / (d0 @ m)
    verts, dirs = [x], [d0]
    d, n_prev = d0, port.inner_index
    for t, idx in port.layers:
        d = snell_angle_form(d, m, n_prev, idx)
        x = x + d * t / (d @ m)
        verts.append(x)
        dirs.append(d)
        n_prev = idx
    d = snell_angle_form(d, m, n_prev, port.outer_index)
    dirs.append(d)
    return verts, dirs


def random_points(port, n, rng, max_angle=0.55, near=0.02, far=2.5):
    """Points in the outer medium over a wide field (angles from the normal up to max_angle in water)."""
    t1, t2 = tangent_basis(port.normal)
    ang = rng.uniform(0, max_angle, n)
    az = rng.uniform(0, 2 * np.pi, n)
    h = port.total_depth + rng.uniform(near, far, n)
    lateral = np.tan(ang) * h
    return (h[:, None] * port.normal + lateral[:, None] * (np.cos(az)[:, None] * t1 + np.sin(az)[:, None] * t2))


@pytest.mark.parametrize("name", list(STACKS))
def test_snell_at_every_interface(name):
    port = STACKS[name]
    rng = np.random.default_rng(1)
    P = random_points(port, 200, rng)
    dirs, ok = port.solve_in(P)
    assert ok.all()
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1, atol=1e-14)
    for p, d0 in zip(P, dirs):
        verts, seg = path_from_direction(port, d0)
        x, v = verts[-1], seg[-1]
        lam = (p - x) @ v
        assert lam >= 0
        assert np.linalg.norm(p - x - lam * v) < 1e-11 * (1 + lam)


@pytest.mark.parametrize("name", list(STACKS))
def test_fermat_optical_path_is_stationary(name):
    """The optical path length over vertices free to slide on each surface is convex; its minimizer (found by
    scipy, knowing nothing of Snell) starts along the direction solve_in returns."""
    port = STACKS[name]
    rng = np.random.default_rng(2)
    P = random_points(port, 8, rng)
    dirs, ok = port.solve_in(P)
    assert ok.all()
    m = port.normal
    t1, t2 = tangent_basis(m)
    depths = np.cumsum([port.distance] + [t for t, _ in port.layers])
    idx = np.array([port.inner_index] + [i for _, i in port.layers] + [port.outer_index])
    for p, d0 in zip(P, dirs):
        T = np.stack([t1, t2], axis=1)  # (3,2): in-plane coordinates of each vertex

        def vertices(ab):
            ab = ab.reshape(-1, 2)
            return np.vstack([np.zeros(3), depths[:, None] * m + ab @ T.T, p])

        def opl(ab):
            seg = np.diff(vertices(ab), axis=0)
            L = np.linalg.norm(seg, axis=1)
            u = seg / L[:, None] * idx[:, None]
            g = u[:-1] - u[1:]  # d OPL / d vertex
            return float(idx @ L), (g @ T).ravel()

        def hess(ab):
            seg = np.diff(vertices(ab), axis=0)
            L = np.linalg.norm(seg, axis=1)
            k = len(depths)
            H = np.zeros((3 * k, 3 * k))
            for s_, (v, l, n_) in enumerate(zip(seg, L, idx)):
                uu = v / l
                B = n_ / l * (np.eye(3) - np.outer(uu, uu))
                a, b = s_ - 1, s_  # segment s_ joins vertex a (or the centre) to vertex b (or the point)
                for i in (a, b):
                    if 0 <= i < k:
                        H[3 * i:3 * i + 3, 3 * i:3 * i + 3] += B
                if 0 <= a < k and 0 <= b < k:
                    H[3 * a:3 * a + 3, 3 * b:3 * b + 3] -= B
                    H[3 * b:3 * b + 3, 3 * a:3 * a + 3] -= B
            TT = np.kron(np.eye(k), T)
            return TT.T @ H @ TT

        start = np.array([[(depths[k] * p / (p @ m)) @ t1, (depths[k] * p / (p @ m)) @ t2]
                          for k in range(len(depths))]).ravel()
        res = minimize(opl, start, jac=True, method="BFGS", options={"gtol": 1e-12})
        x = res.x
        for _ in range(5):  # polish: Newton on the stationarity condition grad OPL = 0 (values are too flat)
            x = x - np.linalg.solve(hess(x), opl(x)[1])
        assert np.abs(opl(x)[1]).max() < 1e-13
        ab = x.reshape(-1, 2)
        x1 = depths[0] * m + ab[0, 0] * t1 + ab[0, 1] * t2
        assert np.linalg.norm(unit(x1) - d0) < 1e-12
        # stationarity at the solve_in path itself: first-order change of OPL vanishes
        verts, _ = path_from_direction(port, d0)
        ab0 = np.array([[v @ t1, v @ t2] for v in verts]).ravel()
        L0, g0 = opl(ab0)
        assert np.abs(g0).max() < 1e-9
        assert L0 <= opl(x)[0] + 1e-12


@pytest.mark.parametrize("name", list(STACKS))
def test_projection_exact_against_backprojection(name):
    """<= 1e-6 px: project, back-project the pixel, measure the ray's distance to the point."""
    cam = Camera(LENS, STACKS[name])
    rng = np.random.default_rng(3)
    P = random_points(cam.housing, 20000, rng, max_angle=0.5)
    px, ok = cam.project_valid(P)
    assert ok.mean() > 0.3
    o, v = cam.backproject(px[ok])
    rel = P[ok] - o
    lam = np.einsum("ij,ij->i", rel, v)
    miss = np.linalg.norm(rel - lam[:, None] * v, axis=1)
    # miss distance at range -> angle -> pixels (focal length 1400 px, generous factor for distortion)
    err_px = miss / np.linalg.norm(P[ok], axis=1) * 1400 * 2
    assert err_px.max() < 1e-6
    # and the pixel round trip
    P2 = o + v * lam[:, None]
    assert np.abs(cam.project(P2) - px[ok]).max() < 1e-6
    # points outside the image are flagged, not clamped
    assert np.all(np.isnan(px[~ok]))
    q = LENS.project(cam.housing.solve_in(P[~ok])[0], check_image=False)[0]
    outside = ~LENS.in_image(q)
    assert outside.all()


@pytest.mark.parametrize("name", list(STACKS))
def test_backprojection_matches_angle_form_snell(name):
    port = STACKS[name]
    rng = np.random.default_rng(4)
    d = unit(np.c_[rng.uniform(-0.6, 0.6, (300, 2)), np.ones(300)])
    o, v, ok = port.trace_out(d)
    assert ok.all()
    for d0, oo, vv in zip(d, o, v):
        verts, seg = path_from_direction(port, d0)
        assert np.allclose(oo, verts[-1], atol=1e-13)
        assert np.allclose(vv, seg[-1], atol=1e-13)
        assert abs(oo @ port.normal - port.total_depth) < 1e-13


def test_refract_vector_law():
    rng = np.random.default_rng(5)
    m = unit(rng.normal(size=(500, 3)))
    d = unit(rng.normal(size=(500, 3)))
    t, ok = refract(d, m, 1.0, 1.49)
    assert ok.all()
    s = np.sign(np.einsum("ij,ij->i", d, m))[:, None]
    # tangential component scales by n1/n2 (n1 sin = n2 sin, coplanar), normal component keeps its side
    assert np.allclose(np.cross(t, m) * 1.49, np.cross(d, m) * 1.0, atol=1e-14)
    assert np.all(np.einsum("ij,ij->i", t, m * s) > 0)
    t, ok = refract(d, m, 1.49, 1.0)  # glass -> air: total internal reflection beyond asin(1/1.49)
    sin_i = np.linalg.norm(np.cross(d, m), axis=1)
    assert np.array_equal(ok, sin_i * 1.49 <= 1)
    assert np.all(np.isnan(t[~ok]))


def test_on_and_near_axis_points():
    port = STACKS["bubble box air|port|water|acrylic|water"]
    m = port.normal
    t1, _ = tangent_basis(m)
    P = np.array([0.5 * m, 0.5 * m + 1e-12 * t1, 0.5 * m + 1e-7 * t1, 1.2 * m - 1e-9 * t1])
    dirs, ok = port.solve_in(P)
    assert ok.all()
    assert np.allclose(dirs[0], m, atol=1e-15)
    o, v, _ = port.trace_out(dirs)
    rel = P - o
    lam = np.einsum("ij,ij->i", rel, v)
    assert np.linalg.norm(rel - lam[:, None] * v, axis=1).max() < 1e-15


def test_grazing_and_far_points_converge():
    port = STACKS["calibmar air|glass|water"]
    m = port.normal
    t1, t2 = tangent_basis(m)
    # up to 47 degrees in water (beyond the 48.6 degree critical angle no ray exists) and kilometres away
    ang = np.linspace(0, np.deg2rad(48.5), 2001)
    h = np.geomspace(1e-4, 2000, ang.size)
    P = (port.total_depth + h)[:, None] * m + (np.tan(ang) * h)[:, None] * t2
    dirs, ok = port.solve_in(P)
    assert ok.all()
    o, v, ok2 = port.trace_out(dirs)
    assert ok2.all()
    rel = P - o
    lam = np.einsum("ij,ij->i", rel, v)
    assert (np.linalg.norm(rel - lam[:, None] * v, axis=1) / (1 + lam)).max() < 1e-12


def test_invalid_points_are_nan_and_flagged():
    port = STACKS["bubble box air|port|water|acrylic|water"]
    cam = Camera(LENS, port)
    m = port.normal
    t1, _ = tangent_basis(m)
    P = np.array([
        0.01 * m,                          # between the centre and the first surface
        (port.distance + 0.03) * m,        # inside the water gap, not in the outer medium
        -0.5 * m,                          # behind the camera
        [np.nan, 0, 1],
        0.5 * m + 0.6 * t1,                # reachable but outside the image
    ])
    dirs, ok = port.solve_in(P[:4])
    assert not ok.any() and np.all(np.isnan(dirs))
    px, ok = cam.project_valid(P)
    assert not ok.any() and np.all(np.isnan(px))
    assert port.solve_in(P[4:])[1].all()


def test_total_internal_reflection_camera_in_water_looking_into_air():
    port = FlatPort([0, 0, 1], 0.02, [(0.01, 1.49)], 1.0, inner_index=1.333)
    d = unit(np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [1.5, 0.0, 1.0]]))
    o, v, ok = port.trace_out(d)
    # sin in air = 1.333 sin(theta0): 0 -> ok, 0.596 -> ok, 1.109 -> TIR
    assert ok.tolist() == [True, True, False]
    assert np.all(np.isnan(o[2])) and np.all(np.isnan(v[2]))
    P = np.array([[0.0, 0.0, 1.0], [5.0, 0.0, 1.0]])  # 78.7 deg in air from the port: needs sin > 1 in water
    dirs, ok = port.solve_in(P)
    assert ok.tolist() == [True, True]
    P = np.array([[500.0, 0.0, 0.04]])
    dirs, ok = port.solve_in(P)
    o, v, ok2 = port.trace_out(dirs)
    assert ok.all() and ok2.all()
    assert np.linalg.norm(np.cross(P[0] - o[0], v[0])) < 1e-10 * np.linalg.norm(P[0] - o[0])  # 89.99 deg: ill-conditioned


def test_zero_thickness_low_index_layer_blocks_steep_rays():
    """A zero-thickness air film between glass and water still refracts: steep rays reflect totally."""
    port = FlatPort([0, 0, 1], 0.02, [(0.01, 1.49), (0.0, 1.0), (0.01, 1.49)], 1.333, inner_index=1.2)
    o, v, ok = port.trace_out(unit(np.array([[0.0, 0, 1], [2.0, 0, 1]])))
    assert ok.tolist() == [True, False]
    P = np.array([[0.05, 0, 0.5], [100.0, 0, 0.05]])
    dirs, ok = port.solve_in(P)
    assert ok.tolist() == [True, False]
    assert np.all(np.isnan(dirs[1]))


@pytest.mark.parametrize("kwargs, match", [
    (dict(normal=[0, 0, 1.01]), "unit vector"),
    (dict(normal=[0, 0]), "3 finite"),
    (dict(distance=0.0), "camera side"),
    (dict(distance=-0.02), "camera side"),
    (dict(layers=[(-0.01, 1.49)]), "thickness"),
    (dict(layers=[(0.01, 0.9)]), "index"),
    (dict(layers=[(0.01,)]), r"layers\[0\]"),
    (dict(outer_index=0.5), "outer_index"),
    (dict(inner_index=float("nan")), "inner_index"),
])
def test_bad_parameters_rejected(kwargs, match):
    args = dict(normal=[0, 0, 1], distance=0.02, layers=[(0.01, 1.49)], outer_index=1.333)
    args.update(kwargs)
    with pytest.raises(HousingError, match=match):
        FlatPort(**args)


def test_dict_round_trip_and_outer_index():
    port = STACKS["bubble box air|port|water|acrylic|water"]
    d = port.to_dict()
    assert d["kind"] == "flat"
    again = FlatPort.from_dict(d)
    assert again == port
    assert np.array_equal(again.normal, port.normal) and again.layers == port.layers
    deep = port.with_outer_index(1.3420)
    assert deep.outer_index == 1.3420 and deep.layers == port.layers
    cam = Camera.from_dict(Camera(LENS, port).to_dict())
    assert cam.housing == port
    with pytest.raises(HousingError, match="missing field 'distance'"):
        FlatPort.from_dict({k: v for k, v in d.items() if k != "distance"}, source="x.camera.json")


def _fd_columns(cam, P, names):
    """Central finite differences of the projection w.r.t. each camera parameter (via apply_update)."""
    J = np.empty((P.shape[0], 2, len(names)))
    for k, name in enumerate(names):
        step = np.zeros(len(names))
        h = 1e-4 * max(abs(cam.lens.params[k]), 1.0) if k < len(cam.lens.params) else 1e-7
        step[k] = h
        J[:, :, k] = (cam.apply_update(step).project(P) - cam.apply_update(-step).project(P)) / (2 * h)
    return J


@pytest.mark.parametrize("name", ["thick glass, tilted", "bubble box air|port|water|acrylic|water",
                                  "tank air|water|air"])
def test_jacobians_match_central_differences(name):
    cam = Camera(LENS, STACKS[name])
    rng = np.random.default_rng(6)
    px0 = rng.uniform([100, 100], [1800, 1100], (40, 2))
    o, v = cam.backproject(px0)
    P = o + v * rng.uniform(0.05, 1.5, (40, 1))
    px, ok, J_P, J_th, names = cam.project_jacobians(P)
    assert ok.all() and np.abs(px - px0).max() < 1e-8
    assert names == list(LENS.param_names) + ["normal_a", "normal_b", "distance"] + \
        [f"thickness_{i}" for i in range(len(cam.housing.layers))]
    h = 1e-6
    J_Pn = np.stack([(cam.project(P + h * e) - cam.project(P - h * e)) / (2 * h) for e in np.eye(3)], axis=2)
    assert np.abs(J_P - J_Pn).max() < 1e-6 * np.abs(J_Pn).max()
    J_n = _fd_columns(cam, P, names)
    scale = np.abs(J_n).max(axis=(0, 1))
    scale = np.maximum(scale, scale.max() * 1e-3)
    assert (np.abs(J_th - J_n).max(axis=(0, 1)) / scale).max() < 2e-6
    # the water-gap thickness moves the wall but (equal indices) cannot change the image
    if name.startswith("bubble box"):
        assert np.abs(J_th[:, :, names.index("thickness_1")]).max() < 1e-9


def test_jacobians_invalid_rows_are_nan():
    cam = Camera(LENS, STACKS["calibmar air|glass|water"])
    P = np.array([[0.0, 0.0, 0.01], [0.01, 0.02, 0.8]])
    px, ok, J_P, J_th, _ = cam.project_jacobians(P)
    assert ok.tolist() == [False, True]
    assert np.all(np.isnan(J_P[0])) and np.all(np.isnan(J_th[0])) and np.all(np.isfinite(J_th[1]))


def test_normal_update_is_a_rotation_by_the_tangent_angles():
    port = STACKS["thick glass, tilted"]
    t1, t2 = tangent_basis(port.normal)
    moved = port.apply_update([0.01, 0.0, 0.0, 0.0])
    assert np.isclose(np.arccos(moved.normal @ port.normal), 0.01, rtol=1e-10)
    assert np.isclose(moved.normal @ t1, np.sin(0.01), rtol=1e-10)
    assert np.linalg.norm(moved.normal) == pytest.approx(1, abs=1e-15)


def test_jacobians_without_housing_and_fisheye_through_port():
    rng = np.random.default_rng(7)
    for cam in (Camera(LENS), Camera(LensModel("OPENCV_FISHEYE", [700.0, 700.0, 960.0, 600.0, 0.02, -0.01, 0.003,
                                                                   -0.001], 1920, 1200), STACKS["thick glass, tilted"])):
        P = rng.uniform([-0.3, -0.2, 0.5], [0.3, 0.2, 1.5], (30, 3))
        px, ok, J_P, J_th, names = cam.project_jacobians(P)
        assert ok.all() and names == cam.param_names
        assert np.allclose(px, cam.project(P), atol=1e-9)
        h = 1e-6
        J_Pn = np.stack([(cam.project(P + h * e) - cam.project(P - h * e)) / (2 * h) for e in np.eye(3)], axis=2)
        assert np.abs(J_P - J_Pn).max() < 1e-6 * np.abs(J_Pn).max()
        J_n = _fd_columns(cam, P, names)
        scale = np.maximum(np.abs(J_n).max(axis=(0, 1)), 1e-3 * np.abs(J_n).max())
        assert (np.abs(J_th - J_n).max(axis=(0, 1)) / scale).max() < 2e-6


def test_random_stacks_round_trip():
    """200 random ports (0-4 layers, indices 1-2 in any order, zero thicknesses, tilts to 35 deg, camera in air or
    oil): every traced ray's points project back onto the ray; TIR-blocked rays are flagged by both sides."""
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(200):
        k = rng.integers(0, 5)
        layers = [(float(rng.choice([0.0, rng.uniform(0.0005, 0.1)], p=[0.15, 0.85])), float(rng.uniform(1, 2)))
                  for _ in range(k)]
        tilt = rng.uniform(0, np.deg2rad(35))
        az = rng.uniform(0, 2 * np.pi)
        normal = [np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)]
        port = FlatPort(normal, rng.uniform(0.001, 0.5), layers, rng.uniform(1, 2),
                        inner_index=rng.choice([1.0, rng.uniform(1, 1.6)]))
        d = unit(np.c_[rng.uniform(-1.2, 1.2, (500, 2)), np.ones(500)])
        o, v, ok = port.trace_out(d)
        P = o + v * rng.uniform(0, 3, (500, 1))
        dirs, ok2 = port.solve_in(np.where(ok[:, None], P, np.nan))
        assert np.array_equal(ok2, ok)
        worst = max(worst, np.linalg.norm(dirs[ok] - d[ok], axis=1).max(initial=0))
    assert worst < 1e-12


def test_refract_at_one_plane_obeys_snell_like_the_general_law():
    """A constant normal with scalar indices takes the one-plane path: Snell's law (tangential component
    scaled by n1/n2, same side), total internal reflection and non-finite input flagged, either normal sign,
    and the same rays as the general per-row law."""
    rng = np.random.default_rng(6)
    n = unit(np.array([0.05, -0.03, 1.0]))
    d = unit(rng.normal(size=(2000, 3)))
    d[:3] = [np.nan, 0, 1], [np.inf, 0, 1], [0, 0, -1]
    for n1, n2 in ((1.0, 1.49), (1.49, 1.0), (1.333, 1.49)):
        for normal in (n, -n):
            t, ok = refract(d, normal, n1, n2)
            tg, okg = refract(d, np.broadcast_to(normal, d.shape).copy(), n1, n2)
            assert np.array_equal(ok, okg) and not ok[:2].any() and ok[2]
            np.testing.assert_allclose(t[ok], tg[ok], atol=1e-15)
            assert np.all(np.isnan(t[~ok]))
            m = np.broadcast_to(normal, d.shape)
            assert np.allclose(np.cross(t[ok], m[ok]) * n2, np.cross(d[ok], m[ok]) * n1, atol=1e-14)
            side = np.sign(d[ok] @ normal)
            assert np.all((t[ok] @ normal) * side > 0)
            sin_i = np.linalg.norm(np.cross(d[3:], n), axis=1)
            assert np.array_equal(ok[3:], sin_i * n1 / n2 <= 1)


@pytest.mark.parametrize("inner", [1.0, 1.1])
@pytest.mark.parametrize("name", list(STACKS))
def test_compiled_projection_equals_the_numpy_newton(name, inner):
    """`solve_in` (numba kernel, point blocks, per-block stopping) and the whole-array numpy Newton
    (`_solve_in_numpy`, written separately) agree to a few ulp on the directions and exactly on validity,
    across the hard cases: on the axis, grazing, far, inside the port, behind the camera, TIR, NaN / inf, more
    points than one block and a partial last block."""
    p = STACKS[name]
    port = FlatPort(p.normal, p.distance, p.layers, p.outer_index, inner)
    rng = np.random.default_rng(7)
    P = np.c_[rng.normal(0.0, 1.0, (3001, 2)), rng.uniform(-0.2, 3.0, 3001)]
    P[:12] = [[0, 0, 1], [np.nan, 0, 1], [np.inf, 0, 1], [0, 0, np.inf], [1e6, 0, 0.5], [0, 0, 0.0],
              [1e-30, 0, 1], [3, 0, port.total_depth + 1e-3], [-2, 1e-9, 0.1], [0, 0, -1], [0, -np.inf, 2],
              [5e3, 5e3, 1e3]]
    P[12:15] = port.normal * (port.total_depth + np.array([[0.0], [1e-12], [0.5]]))
    with np.errstate(invalid="ignore", over="ignore"):   # the numpy reference meets the NaN / inf rows as such
        d0, v0 = port._solve_in_numpy(P)
    d1, v1 = port.solve_in(P)
    assert np.array_equal(v0, v1)
    assert 0.5 < v1.mean() < 1 and not v1[[1, 2, 3, 5, 9, 10]].any()
    assert np.isnan(d1[~v1]).all() and np.isfinite(d1[v1]).all()
    tight = v1.copy()
    tight[11] = False   # 7 km off at grazing incidence: the root is ill-conditioned, both stop within ~1e-10
    assert np.abs(d1[tight] - d0[tight]).max() < 1e-13
    assert np.abs(d1[v1] - d0[v1]).max() < 1e-9
    assert np.allclose(np.linalg.norm(d1[v1], axis=1), 1.0, atol=1e-14, rtol=0)
