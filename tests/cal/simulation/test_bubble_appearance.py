"""Bubble appearance options of the simulator (issue 20): physically shaded bubbles (Fresnel ray trace through a
gas ellipsoid in water against a back-light of given angular extent) against an independent derivation of a
sphere's optics, the appearance presets, uneven back-light and particles."""
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from bubblebox_cal.simulation import bubbles as S
from bubblebox_cal.simulation import optics
from bubblebox_cal.simulation.rig_file import load_rig

N_W = 1.34


@pytest.fixture(scope="module")
def rig():
    return load_rig("bubblebox-flatport").rig("water")


def _sphere(d=0.008):
    b = S.BubbleSpec(0, 0, d, np.array([0.0, 0.0, 0.0]), 0.3, 0.0, 4.0, 0.0, 0.0, 1.0, 0.0)
    return [S.bubble_state(b, 0.0)]


def test_fresnel_against_textbook_values():
    R0 = ((N_W - 1.0) / (N_W + 1.0)) ** 2
    R, ct = optics.fresnel_reflectance(np.array([1.0]), N_W, 1.0)
    assert R[0] == pytest.approx(R0, rel=1e-12) and ct[0] == pytest.approx(1.0)
    crit = math.asin(1.0 / N_W)                               # total internal reflection water -> gas beyond it
    R, ct = optics.fresnel_reflectance(np.cos([crit - 1e-3, crit + 1e-3]), N_W, 1.0)
    assert R[0] < 1.0 and R[1] == 1.0 and np.isnan(ct[1])
    # reciprocity: the reflectance is the same from both sides at conjugate angles (Stokes)
    i = np.radians([10.0, 30.0, 45.0])
    Rw, ctw = optics.fresnel_reflectance(np.cos(i), N_W, 1.0)
    Rg, _ = optics.fresnel_reflectance(ctw, 1.0, N_W)
    np.testing.assert_allclose(Rw, Rg, rtol=1e-12)
    # Snell's law of the vector refraction
    d = np.array([[math.sin(0.3), 0.0, -math.cos(0.3)]])
    t = optics.refract(d, np.array([[0.0, 0.0, 1.0]]), N_W)
    assert N_W * math.sin(0.3) == pytest.approx(math.hypot(t[0, 0], t[0, 1]), rel=1e-12)


def _core_radius(alpha):
    """Impact parameter (fraction of the radius) where a ray through a gas sphere in water is deviated by alpha:
    deviation 2 (t - i), sin t = n sin i (the sphere is a diverging lens)."""
    return brentq(lambda r: 2 * (math.asin(N_W * r) - math.asin(r)) - alpha, 1e-6, 1 / N_W - 1e-9)


@pytest.mark.parametrize("deg", [12.0, 20.0, 30.0])
def test_physical_bright_core_radius_and_level_follow_the_optics(rig, deg):
    sh = S.Shading("physical", backlight_half_angle_rad=math.radians(deg))
    st = _sphere()
    img, info, _ = S._render_float(rig, "cam0", st, supersample=4, shading=sh, want_info=True)
    sil = info["silhouettes"][0]
    u, v = (int(round(c)) for c in sil["centroid_px"])
    # centre: normal incidence in and out, (1 - R0)^2 of the back-light
    R0 = ((N_W - 1) / (N_W + 1)) ** 2
    assert img[v, u] == pytest.approx(S.BACKGROUND * (1 - R0) ** 2, rel=0.01)
    # the bright core (above half the centre level, inside the silhouette) has the derived radius
    x0, y0, x1, y1 = sil["bbox_px"]
    patch = img[y0:y1 + 1, x0:x1 + 1]
    yy, xx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    r_sil = math.sqrt(sil["area_px"] / math.pi)
    inside = np.hypot(xx - sil["centroid_px"][0], yy - sil["centroid_px"][1]) < 0.9 * r_sil
    core = (patch > 0.5 * img[v, u]) & inside
    rho = math.sqrt(core.sum() / sil["area_px"])
    assert rho == pytest.approx(_core_radius(math.radians(deg)), abs=0.04)


def test_narrow_back_light_gives_a_dark_disc_and_wide_one_a_ring(rig):
    st = _sphere()
    frac = {}
    for name in ("physical-narrow", "physical"):
        img, info, _ = S._render_float(rig, "cam0", st, supersample=2, shading=S.SHADINGS[name], want_info=True)
        sil = info["silhouettes"][0]
        x0, y0, x1, y1 = sil["bbox_px"]
        yy, xx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        r_sil = math.sqrt(sil["area_px"] / math.pi)
        inside = np.hypot(xx - sil["centroid_px"][0], yy - sil["centroid_px"][1]) < r_sil - 0.5
        bright = ((img[y0:y1 + 1, x0:x1 + 1] > 0.5 * S.BACKGROUND) & inside).sum()
        frac[name] = bright / inside.sum()
    # narrow (4 deg): only rays within ~4 % of the radius reach the light: a dark disc
    assert frac["physical-narrow"] < 0.03
    # wide (20 deg): the core out to rho* bright, plus the grazing-reflection halo
    assert frac["physical"] == pytest.approx(_core_radius(math.radians(20)) ** 2, abs=0.05)


def test_texture_presets_levels(rig):
    st = _sphere(0.006)
    for name, (rim, core) in {"dark": (0.12, 0.27), "low-contrast": (0.62 / 0.9, 0.82 / 0.9)}.items():
        img = S.render(rig, "cam0", st, shading=name, supersample=2)
        bg = float(np.median(img))
        v, u = np.unravel_index(np.argmin(np.abs(img.astype(float) - img.min())), img.shape)
        ys, xs = np.nonzero(img < bg - 5)
        c = img[int(round(ys.mean())), int(round(xs.mean()))]
        assert c / bg == pytest.approx(core, abs=0.02), name
        assert img.min() / bg == pytest.approx(rim, abs=0.05), name
    with pytest.raises(S.InputError):
        S.shading_from("glossy")


def test_uneven_back_light_and_particles(rig, tmp_path):
    il = S.Illumination(gradient=0.2, vignetting=0.1, particles=25, seed=3)
    img, info = S.render_frame(rig, "cam0", [], 0.0, illumination=il, quantize=False, frame=4)
    H, W = img.shape
    f = il.field(W, H)
    # the back-light: 0.9 x the field (no bubbles), +-10 % along u, 10 % darker at the corners
    ok = np.abs(img - S.BACKGROUND * f) < 1e-12
    assert ok.mean() > 0.99                                   # everywhere but the specks
    assert f[H // 2, -1] / f[H // 2, 0] == pytest.approx(1.1 / 0.9, rel=0.02)
    assert f[0, W // 2] == pytest.approx(1 - 0.1 * 0.25 / 0.5, rel=0.02)
    import cv2
    n, _ = cv2.connectedComponents((~ok).astype(np.uint8))
    assert 20 <= n - 1 <= 25                                  # the specks (a few may touch)
    again, _ = S.render_frame(rig, "cam0", [], 0.0, illumination=il, quantize=False, frame=4)
    assert np.array_equal(img, again)                         # drawn from the seed and the frame
    truth = S.simulate_sequence(rig, tmp_path / "s", S.random_bubbles(2, seed=1, frames=2), frames=2,
                                shading="dark", illumination=il)
    assert truth["shading"]["kind"] == "texture" and truth["illumination"]["particles_per_frame"] == 25
