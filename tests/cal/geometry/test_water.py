"""Water optics against published check values (sources named at each table)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from bubblebox_cal.geometry.water import (
    WaterConditions,
    WaterError,
    depth_from_pressure,
    millard_seaver_index,
    pressure_from_depth,
    quan_fry_index,
    seawater_index,
)

# Millard & Seaver (1990), Deep-Sea Res. 37(12), Table 2: N(T, S, p) at 589.26 nm, 6 decimals
# (T degC, S PSU, p dbar, n)
MS_TABLE2 = [
    (0, 0, 0, 1.333949), (5, 0, 0, 1.333884), (10, 0, 0, 1.333691), (15, 0, 0, 1.333387),
    (20, 0, 0, 1.332988), (25, 0, 0, 1.332503),
    (0, 35, 0, 1.340854), (5, 35, 0, 1.340630), (10, 35, 0, 1.340298), (15, 35, 0, 1.339878),
    (20, 35, 0, 1.339386), (25, 35, 0, 1.338838),
    (0, 40, 0, 1.341840), (25, 40, 0, 1.339743), (5, 30, 0, 1.339666), (25, 30, 0, 1.337933),
    (0, 0, 2000, 1.337122), (0, 0, 4000, 1.340168), (0, 0, 6000, 1.343089), (0, 0, 10000, 1.348552),
    (20, 0, 2000, 1.335871), (20, 0, 4000, 1.338647),
    (0, 35, 2000, 1.343948), (20, 35, 2000, 1.342228), (0, 35, 4000, 1.346916), (20, 35, 4000, 1.344962),
    (0, 35, 10000, 1.355065), (25, 35, 10000, 1.351836),
]
LAM_D = 589.26e-9


def test_millard_seaver_reproduces_its_table_2():
    t = np.array(MS_TABLE2)
    n = millard_seaver_index(t[:, 0], t[:, 1], t[:, 2], LAM_D)
    # the table has 6 decimals; the algorithm reproduces it to rounding
    np.testing.assert_allclose(n, t[:, 3], atol=1e-6, rtol=0)


def test_pressure_increase_matches_table_2():
    """Our combined index (Quan & Fry + M&S pressure terms) rises with pressure as Table 2 does."""
    t = np.array([r for r in MS_TABLE2 if r[2] > 0])
    surface = {(T, S): n for T, S, p, n in MS_TABLE2 if p == 0}
    ours = seawater_index(t[:, 0], t[:, 1], t[:, 2], LAM_D) - seawater_index(t[:, 0], t[:, 1], 0.0, LAM_D)
    table = t[:, 3] - np.array([surface[(T, S)] for T, S in t[:, :2]])
    np.testing.assert_allclose(ours, table, atol=2e-6, rtol=0)
    assert np.all(table > 0.0028)  # a real effect: > 2.8e-3 from 2000 dbar on


def test_quan_fry_agrees_with_millard_seaver_table_at_the_surface():
    """Two independent fits (Austin & Halikas data vs Tilton & Taylor / Mehu data) agree to 2.5e-5."""
    t = np.array([r for r in MS_TABLE2 if r[2] == 0])
    np.testing.assert_allclose(quan_fry_index(t[:, 0], t[:, 1], LAM_D), t[:, 3], atol=2.5e-5, rtol=0)


def test_quan_fry_against_daimon_masumura_2007_fresh_water_20c():
    """Daimon & Masumura (2007), Appl. Opt. 46, 3811: Sellmeier fit of distilled water at 20.0 degC
    (coefficients as published in the refractiveindex.info database), absolute index; divided by the
    index of standard air (Ciddor 1996) to compare with Quan & Fry's index relative to air."""
    B = [5.684027565e-1, 1.726177391e-1, 2.086189578e-2, 1.130748688e-1]
    C = [5.101829712e-3, 1.821153936e-2, 2.620722293e-2, 1.069792721e1]
    lam_um = np.linspace(0.4, 0.7, 13)
    l2 = lam_um**2
    n_abs = np.sqrt(1 + sum(b * l2 / (l2 - c) for b, c in zip(B, C)))
    n_air = 1.0 + (5792105.0 / (238.0185 - 1 / l2) + 167917.0 / (57.362 - 1 / l2)) / 1e8
    np.testing.assert_allclose(quan_fry_index(20.0, 0.0, lam_um * 1e-6), n_abs / n_air, atol=4e-5, rtol=0)


# Fofonoff & Millard (1983), UNESCO Tech. Pap. Mar. Sci. 44, p. 30: depth (m) for (p dbar, latitude deg)
UNESCO_DEPTH = [(500, 0, 496.65), (500, 30, 496.00), (500, 45, 495.34), (500, 90, 494.03),
                (5000, 0, 4915.04), (5000, 30, 4908.56), (5000, 45, 4902.08), (5000, 90, 4889.13),
                (10000, 0, 9725.47), (10000, 30, 9712.65), (10000, 45, 9699.84), (10000, 90, 9674.23)]


@pytest.mark.parametrize("p, lat, z", UNESCO_DEPTH)
def test_depth_pressure_unesco_1983(p, lat, z):
    assert depth_from_pressure(p, lat) == pytest.approx(z, abs=0.006)
    assert pressure_from_depth(z, lat) == pytest.approx(p, abs=0.01)


def test_check_value_and_exact_inverse():
    assert depth_from_pressure(10000.0, 30.0) == pytest.approx(9712.653, abs=5e-4)
    z = np.array([0.0, 10.0, 1500.0, 6000.0, 11000.0])
    np.testing.assert_allclose(depth_from_pressure(pressure_from_depth(z, 12.0), 12.0), z, atol=1e-8)


def test_presets_and_conditions():
    tank = WaterConditions.tank_fresh_20c()
    deep = WaterConditions.deep_sea()
    assert (deep.depth_m, deep.temperature_c, deep.salinity_psu) == (1500, 3, 35)
    n_tank, n_deep = tank.refractive_index(), deep.refractive_index()
    assert n_tank == pytest.approx(quan_fry_index(20, 0, 550e-9), abs=1e-15)
    # deep, cold, salty water is denser: the index rises by ~0.0097 (salt 0.0065, cold 0.0009, 1500 m 0.0023)
    assert 0.009 < n_deep - n_tank < 0.011
    assert deep.sea_pressure_dbar == pytest.approx(1517.8, abs=0.2)
    assert WaterConditions.from_dict(deep.to_dict()) == deep


@pytest.mark.parametrize("kwargs, msg", [
    (dict(temperature_c=20, salinity_psu=0, wavelength_m=550), "not a wavelength in metres"),
    (dict(temperature_c=20, salinity_psu=0, depth_m=-3), "depth_m must be >= 0"),
    (dict(temperature_c=20, salinity_psu=-1), "salinity_psu must be >= 0"),
    (dict(temperature_c=float("nan"), salinity_psu=0), "temperature_c must be finite"),
])
def test_bad_conditions_rejected(kwargs, msg):
    with pytest.raises(WaterError, match=msg):
        WaterConditions(**kwargs)


def test_out_of_range_needs_extrapolate():
    w = WaterConditions(-1.5, 34.9, 3000.0)  # Antarctic bottom water is below 0 degC
    with pytest.raises(WaterError, match="temperature_c = -1.5 is outside.*extrapolate=True"):
        w.refractive_index()
    assert 1.34 < w.refractive_index(extrapolate=True) < 1.35
    with pytest.raises(WaterError, match="wavelength_m"):
        seawater_index(20, 0, 0, 850e-9)


def test_cli_water_index_json_and_errors(capsys):
    cmd = ["water-index", "--temperature", "3", "--salinity", "35", "--depth", "1500", "--wavelength", "550",
           "--json"]
    # the installed console entry point, once
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal"] + cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["refractive_index"] == pytest.approx(WaterConditions.deep_sea().refractive_index(), abs=1e-12)
    assert doc["sea_pressure_dbar"] == pytest.approx(1517.8, abs=0.2)
    from bubblebox_cal.cli import main

    assert main(cmd[:-3] + ["--wavelength", "0.00000055"]) == 2  # metres given where nanometres belong
    assert "--wavelength" in capsys.readouterr().err
    assert main(["water-index", "--temperature", "-1.5", "--salinity", "34.9", "--depth", "3000"]) == 2
    assert "--extrapolate" in capsys.readouterr().err
    assert main(["water-index", "--temperature", "-1.5", "--salinity", "34.9", "--pressure", "3000",
                 "--extrapolate", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["extrapolated"] and doc["depth_m"] == pytest.approx(depth_from_pressure(3000.0, 45.0))


def test_apply_to_camera_sets_the_outer_index():
    from bubblebox_cal.geometry.camera import Camera
    from bubblebox_cal.geometry.housings.flat import FlatPort
    from bubblebox_cal.geometry.lenses.models import LensModel

    cam = Camera(LensModel("PINHOLE", [1000, 1000, 640, 480], 1280, 960),
                 FlatPort([0, 0, 1], 0.02, [(0.01, 1.49)], 1.333))
    deep = WaterConditions.deep_sea().apply_to(cam)
    assert deep.housing.outer_index == pytest.approx(WaterConditions.deep_sea().refractive_index(), abs=1e-15)
    # Snell through parallel layers: the exit angle obeys n_air sin(a_air) = n_water sin(a_water)
    d = np.array([[0.2, 0.0, 1.0]]) / np.hypot(0.2, 1.0)
    _, out, _ = deep.housing.trace_out(d)
    assert np.hypot(out[0, 0], out[0, 1]) * deep.housing.outer_index == pytest.approx(np.hypot(d[0, 0], d[0, 1]),
                                                                                        abs=1e-12)


def test_depth_pressure_agrees_with_teos10_gsw():
    """UNESCO 1983 (kept: water.py runs on the box, numpy only) against TEOS-10's gsw.p_from_z (standard ocean,
    no dynamic height): within 0.0003 dbar at 100 m, 0.002 dbar at 1500 m, 0.06 dbar at 4000 m, 1.8 dbar at 11000 m, at any latitude."""
    import gsw  # the test extra
    for lat in (0.0, 30.0, 45.0, 80.0):
        for z, tol in ((100.0, 3e-4), (1500.0, 2e-3), (4000.0, 0.06), (11000.0, 1.8)):
            assert pressure_from_depth(z, lat) == pytest.approx(gsw.p_from_z(-z, lat), abs=tol)
    # what it means for the refractive index at the Bubble Box's 1500 m: < 1e-8 (Millard & Seaver: 0.4-80 ppm)
    n_unesco = seawater_index(3.0, 35.0, pressure_from_depth(1500.0, 45.0), 550e-9)
    n_gsw = seawater_index(3.0, 35.0, float(gsw.p_from_z(-1500.0, 45.0)), 550e-9)
    assert abs(n_unesco - n_gsw) < 1e-8
