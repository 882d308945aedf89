"""The grazing-reflection halo correction (`reconstruction/halo.py`): the outline factor cos(alpha / 2) against
a direct trace of the reflection off a sphere (numpy, not the simulator's optics), and the corrected silhouette
of a physically shaded sphere (the simulator's Fresnel ray trace) against a dark-textured sphere of the same
size."""
import math

import numpy as np
import pytest

from bubblebox_cal.reconstruction import detection, halo
from bubblebox_cal.simulation import bubbles as S
from bubblebox_cal.simulation.rig_file import load_rig


@pytest.mark.parametrize("deg", [4.0, 20.0, 35.0])
def test_halo_scale_is_where_the_grazing_reflection_sees_the_light(deg):
    # rays along -z hit a unit sphere at impact parameter rho; the mirror ray sees the back-light (behind the
    # sphere, along -z) when it is within alpha of -z; beyond the critical angle the reflection is total
    rho = np.linspace(0.5, 1.0 - 1e-9, 200001)
    n = np.c_[rho, np.zeros_like(rho), np.sqrt(1 - rho ** 2)]
    d = np.array([0.0, 0.0, -1.0])
    r = d - 2 * (n @ d)[:, None] * n
    sees = np.degrees(np.arccos(np.clip(r @ d, -1, 1))) <= deg
    assert halo.halo_scale(deg) == pytest.approx(rho[np.argmax(sees)], abs=2e-5)
    assert np.all(sees[np.argmax(sees):])
    assert halo.halo_scale(None) == 1.0 and halo.halo_scale(0.0) == 1.0


def test_corrected_silhouette_of_a_physical_sphere_matches_the_sphere():
    rig = load_rig("bubblebox-flatport").rig("water")
    b = S.BubbleSpec(0, 0, 0.008, np.array([0.0, 0.0, 0.0]), 0.3, 0.0, 4.0, 0.0, 0.0, 1.0, 0.0)
    st = [S.bubble_state(b, 0.0)]
    area = {}
    for name in ("dark", "physical"):
        img = S.render(rig, "cam0", st, shading=name, supersample=4)
        (d,) = detection.detect(img)
        area[name] = d.area_px
    s = halo.halo_scale(math.degrees(S.SHADINGS["physical"].backlight_half_angle_rad))
    # the renderer's outline is cos(alpha/2) = 0.985 of the sphere's at its half level (exactly, along a ray);
    # at 19 px radius the 0.28 px halo band is partly lost to the pixel grid: the pixel-count silhouette is
    # ~0.9 % smaller in radius, the correction brings it closer (within 1 %; +0.6 % over on this sphere)
    r = math.sqrt(area["physical"] / area["dark"])
    assert r < 0.995
    assert abs(r / s - 1.0) < abs(r - 1.0) and r / s == pytest.approx(1.0, abs=0.01)
