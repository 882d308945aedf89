"""Dome ports (thick, decentred): checked against Snell's law at both spheres (angle form, sphere intersections
written here), Fermat's principle (optical path over vertices on both spheres, minimized independently) and
back-projection."""
import numpy as np
import pytest
from scipy.optimize import minimize

from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.base import HousingError
from bubblebox_cal.geometry.housings.dome import DomePort
from bubblebox_cal.geometry.lenses.models import LensModel

DOMES = {
    "centred": DomePort([0, 0, 0], 0.05, 0.008, 1.49, 1.333),
    "decentred 1 cm": DomePort([0.003, -0.002, 0.01], 0.05, 0.008, 1.49, 1.333),
    "strongly decentred thick": DomePort([0.012, 0.008, -0.02], 0.05, 0.02, 1.52, 1.34),
    "camera forward of centre": DomePort([0.0, 0.0, -0.015], 0.0635, 0.0127, 1.47, 1.333),
}
LENS = LensModel("OPENCV", [1000.0, 1000.0, 962.0, 598.0, -0.05, 0.01, 0.0005, -0.0002], 1920, 1200)


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def sphere_exit(x, d, c, r):
    """Point where the ray x + s d (x inside the sphere) leaves the sphere (c, r)."""
    b = d @ (x - c)
    s = -b + np.sqrt(b * b - ((x - c) @ (x - c) - r * r))
    return x + s * d


def snell_angle_form(d, m, n1, n2):
    cth = d @ m
    t = d - cth * m
    s = np.linalg.norm(t)
    if s < 1e-300:
        return d.copy()
    s2 = n1 / n2 * s
    assert s2 < 1
    return np.sign(cth) * np.sqrt(1 - s2 * s2) * m + s2 * t / s


def path(dome, d0):
    c = dome.centre
    x1 = sphere_exit(np.zeros(3), d0, c, dome.inner_radius)
    d1 = snell_angle_form(d0, unit(x1 - c), dome.inner_index, dome.glass_index)
    x2 = sphere_exit(x1, d1, c, dome.outer_radius)
    d2 = snell_angle_form(d1, unit(x2 - c), dome.glass_index, dome.outer_index)
    return x1, x2, d2


def field_points(dome, n, rng, near=0.01, far=1.5):
    d = unit(np.c_[rng.uniform(-0.9, 0.9, (n, 2)), np.ones(n)])
    o, v, ok = dome.trace_out(d)
    assert ok.all()
    return o + v * rng.uniform(near, far, (n, 1)), d


@pytest.mark.parametrize("name", list(DOMES))
def test_snell_at_both_surfaces(name):
    dome = DOMES[name]
    rng = np.random.default_rng(1)
    P, _ = field_points(dome, 150, rng)
    dirs, ok = dome.solve_in(P)
    assert ok.all()
    for p, d0 in zip(P, dirs):
        _, x2, d2 = path(dome, d0)
        lam = (p - x2) @ d2
        assert lam > 0 and np.linalg.norm(p - x2 - lam * d2) < 1e-12 * (1 + lam)


def test_centred_dome_does_not_bend_rays_through_its_centre():
    dome = DOMES["centred"]
    rng = np.random.default_rng(2)
    P = unit(rng.normal(size=(500, 3))) * rng.uniform(0.06, 3, (500, 1))
    dirs, ok = dome.solve_in(P)
    assert ok.all() and np.allclose(dirs, unit(P), atol=1e-15)
    o, v, ok = dome.trace_out(unit(P))
    assert ok.all() and np.allclose(v, unit(P), atol=1e-14)
    assert np.allclose(np.linalg.norm(o, axis=1), dome.outer_radius, atol=1e-15)


@pytest.mark.parametrize("name", ["decentred 1 cm", "strongly decentred thick", "camera forward of centre"])
def test_fermat_optical_path_is_stationary(name):
    """Vertices free on the inner and outer spheres (2 angles each); scipy minimizes the optical path from the
    centre to the point without any knowledge of refraction. Its first segment is solve_in's direction."""
    dome = DOMES[name]
    rng = np.random.default_rng(3)
    P, _ = field_points(dome, 6, rng, near=0.05)
    dirs, ok = dome.solve_in(P)
    assert ok.all()
    c = dome.centre
    idx = np.array([dome.inner_index, dome.glass_index, dome.outer_index])

    def on_sphere(th, ph, r):
        return c + r * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])

    for p, d0 in zip(P, dirs):
        def opl(x):
            a = on_sphere(x[0], x[1], dome.inner_radius)
            b = on_sphere(x[2], x[3], dome.outer_radius)
            return idx[0] * np.linalg.norm(a) + idx[1] * np.linalg.norm(b - a) + idx[2] * np.linalg.norm(p - b)

        g = unit(p - c)  # naive start: both vertices where the line from the dome centre to the point crosses
        th, ph = np.arccos(g[2]), np.arctan2(g[1], g[0])
        res = minimize(opl, [th, ph, th, ph], method="Nelder-Mead",
                       options={"xatol": 1e-12, "fatol": 1e-15, "maxiter": 20000, "maxfev": 40000})
        res = minimize(opl, res.x, method="BFGS", options={"gtol": 1e-12})
        a = on_sphere(res.x[0], res.x[1], dome.inner_radius)
        assert np.linalg.norm(unit(a) - d0) < 1e-6
        # the solve_in path is stationary: its optical length is not beaten by the optimizer
        x1, x2, _ = path(dome, d0)
        L0 = idx[0] * np.linalg.norm(x1) + idx[1] * np.linalg.norm(x2 - x1) + idx[2] * np.linalg.norm(p - x2)
        assert L0 <= res.fun + 1e-13


@pytest.mark.parametrize("name", list(DOMES))
def test_projection_exact_and_round_trip(name):
    cam = Camera(LENS, DOMES[name])
    rng = np.random.default_rng(4)
    px0 = rng.uniform([0, 0], [1919, 1199], (5000, 2))
    o, v = cam.backproject(px0)
    P = o + v * rng.uniform(0.0, 3.0, (5000, 1))
    px, ok = cam.project_valid(P)
    assert ok.all()
    assert np.abs(px - px0).max() < 1e-6
    # and from 3-D points: back-project the pixel, measure the ray's distance to the point
    P = rng.uniform([-1, -1, 0.1], [1, 1, 2], (5000, 3))
    px, ok = cam.project_valid(P)
    assert ok.mean() > 0.3
    o, v = cam.backproject(px[ok])
    rel = P[ok] - o
    lam = np.einsum("ij,ij->i", rel, v)
    miss = np.linalg.norm(rel - lam[:, None] * v, axis=1)
    assert (miss / np.linalg.norm(P[ok], axis=1) * 1000 * 2).max() < 1e-6


def test_invalid_points_are_nan_and_flagged():
    dome = DOMES["decentred 1 cm"]
    cam = Camera(LENS, dome)
    P = np.array([
        [0.0, 0.0, 0.02],                  # inside the dome
        dome.centre + [0.0, 0.0, 0.054],   # inside the glass
        [0.0, 0.0, -1.0],                  # behind the camera
        [np.nan, 0.0, 1.0],
        [3.0, 0.0, 0.5],                   # seen by the dome but outside the lens's image
    ])
    px, ok = cam.project_valid(P)
    assert not ok.any() and np.all(np.isnan(px))
    dirs, ok = dome.solve_in(P)
    assert ok.tolist() == [False, False, True, False, True]  # rays exist to the last two; the lens rejects them


def test_total_internal_reflection_flagged():
    """Oil-filled dome used in air: the steepest rays reflect totally at the outer surface."""
    dome = DomePort([0.0, 0.0, 0.045], 0.05, 0.005, 1.49, 1.0, inner_index=1.45)
    # sideways ray: 0.045 m from the dome centre -> n sin(theta) at the outer surface = 1.45 * 0.9 / 1.1 > 1
    d = unit(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.05]]))
    o, v, ok = dome.trace_out(d)
    assert ok.tolist() == [True, False]
    assert np.all(np.isnan(o[1])) and np.all(np.isnan(v[1]))


@pytest.mark.parametrize("kwargs, match", [
    (dict(inner_radius=0.0), "inner_radius"),
    (dict(inner_radius=-0.05), "inner_radius"),
    (dict(thickness=-0.001), "thickness"),
    (dict(glass_index=0.8), "glass_index"),
    (dict(outer_index=float("inf")), "outer_index"),
    (dict(centre=[0, 0, 0.06]), "outside the dome"),
    (dict(centre=[0, 0]), "3 finite"),
])
def test_bad_parameters_rejected(kwargs, match):
    args = dict(centre=[0, 0, 0.01], inner_radius=0.05, thickness=0.008, glass_index=1.49, outer_index=1.333)
    args.update(kwargs)
    with pytest.raises(HousingError, match=match):
        DomePort(**args)


def test_dict_round_trip():
    dome = DOMES["strongly decentred thick"]
    d = dome.to_dict()
    assert d["kind"] == "dome"
    assert DomePort.from_dict(d) == dome
    assert Camera.from_dict(Camera(LENS, dome).to_dict()).housing == dome
    assert dome.with_outer_index(1.345).outer_index == 1.345
    with pytest.raises(HousingError, match="missing field 'glass_index'"):
        DomePort.from_dict({k: v for k, v in d.items() if k != "glass_index"})


@pytest.mark.parametrize("name", ["centred", "strongly decentred thick"])
def test_jacobians_match_central_differences(name):
    cam = Camera(LENS, DOMES[name])
    rng = np.random.default_rng(5)
    px0 = rng.uniform([100, 100], [1800, 1100], (30, 2))
    o, v = cam.backproject(px0)
    P = o + v * rng.uniform(0.05, 1.5, (30, 1))
    px, ok, J_P, J_th, names = cam.project_jacobians(P)
    assert ok.all() and names[-3:] == ["centre_x", "centre_y", "centre_z"]
    h = 1e-6
    J_Pn = np.stack([(cam.project(P + h * e) - cam.project(P - h * e)) / (2 * h) for e in np.eye(3)], axis=2)
    assert np.abs(J_P - J_Pn).max() < 1e-6 * np.abs(J_Pn).max()
    k = len(LENS.param_names)
    J_Cn = np.stack([(cam.apply_update(np.r_[np.zeros(k), h * e]).project(P)
                      - cam.apply_update(np.r_[np.zeros(k), -h * e]).project(P)) / (2 * h) for e in np.eye(3)],
                    axis=2)
    assert np.abs(J_th[:, :, k:] - J_Cn).max() < 1e-6 * np.abs(J_Cn).max()


@pytest.mark.parametrize("centre", [[0.003, -0.002, 0.01], [0.0, 0.0, 0.04], [0.03, 0.0, 0.0]])
def test_all_directions_and_points_just_outside_the_dome(centre):
    """Every direction of the sphere (fisheye behind a hemisphere and beyond), points from 0 to 10 mm outside
    the glass, decentering up to 80 % of the radius: solve_in recovers the traced direction."""
    dome = DomePort(centre, 0.05, 0.008, 1.49, 1.333)
    rng = np.random.default_rng(6)
    d = unit(rng.normal(size=(20000, 3)))
    o, v, ok = dome.trace_out(d)
    assert ok.all()
    P = o + v * rng.uniform(0, 0.01, (len(d), 1))
    dirs, ok = dome.solve_in(P)
    assert ok.all()
    assert np.linalg.norm(dirs - d, axis=1).max() < 1e-12


def test_random_domes_round_trip():
    """150 random domes (radius 2-20 cm, decentred up to 80 %, thickness incl. 0, any indices). Without total
    internal reflection (inner index <= outer) every traced point projects back exactly. With it (oil-filled
    domes) two rays can reach a point and rays near the TIR edge fold: every answer is still a ray that really
    passes through the point, and at most 0.1 % of the reachable points are missed (NaN + False)."""
    rng = np.random.default_rng(12)
    missed = total_tir = 0
    for _ in range(150):
        R = rng.uniform(0.02, 0.2)
        c = unit(rng.normal(size=3)) * R * rng.uniform(0, 0.8)
        dome = DomePort(c, R, rng.choice([0.0, rng.uniform(0.001, 0.03)]), rng.uniform(1, 2), rng.uniform(1, 1.6),
                        inner_index=rng.choice([1.0, rng.uniform(1, 1.6)]))
        d = unit(rng.normal(size=(400, 3)))
        o, v, ok = dome.trace_out(d)
        P = o + v * rng.uniform(0, 3, (400, 1))
        dirs, ok2 = dome.solve_in(np.where(ok[:, None], P, np.nan))
        assert not (ok2 & ~ok).any()
        if dome.inner_index <= dome.outer_index:
            assert ok.all() and ok2.all()
            assert np.linalg.norm(dirs - d, axis=1).max() < 1e-12
        else:
            x, w, ok3 = dome.trace_out(dirs[ok2])
            rel = P[ok2] - x
            lam = np.einsum("ij,ij->i", rel, w)
            assert ok3.all() and (lam >= 0).all()
            assert (np.linalg.norm(rel - lam[:, None] * w, axis=1) / (1 + lam)).max() < 1e-9
            missed += (ok & ~ok2).sum()
            total_tir += ok.sum()
    assert total_tir > 10000 and missed <= 1e-3 * total_tir
