"""The grazing-reflection halo of back-lit bubbles: the correction of silhouette sizes for a back-light of
known angular extent.

A gas bubble in water totally reflects every ray that meets its surface beyond the critical angle (48.3 deg).
A camera ray meeting the surface at incidence theta is reflected through pi - 2 theta; where that deviation is
within the back-light's angular radius alpha, the reflected ray sees the light, and the bubble's outermost band
is as bright as the background. On a sphere of radius R the band is the impact parameters
rho = R sin(theta) >= R cos(alpha / 2): the dark silhouette's outline lies at R cos(alpha / 2), whatever the
threshold, and every linear size measured from the silhouettes is cos(alpha / 2) of the bubble's
(alpha = 20 deg: -1.5 % in radius, -4.5 % in volume; a collimated light of 4 deg: -0.05 %)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np


def halo_scale(backlight_half_angle_deg: float | None) -> float:
    """Silhouette outline / bubble outline (<= 1) for a back-light of angular radius `backlight_half_angle_deg`
    (deg, seen from the bubbles; None or 0: no halo, 1.0)."""
    if not backlight_half_angle_deg:
        return 1.0
    return math.cos(math.radians(float(backlight_half_angle_deg)) / 2.0)


def correct_observations(obs, backlight_half_angle_deg: float | None):
    """`obs` ([(frame, time, [Observation])]) with every size scaled to the bubble's: semi-axes / s, volumes
    / s^3 with s = `halo_scale` (new Observations; the frame results are not changed)."""
    s = halo_scale(backlight_half_angle_deg)
    if s == 1.0:
        return obs
    v = s ** 3
    return [(f, t, [dataclasses.replace(
        o, semi_axes_m=np.asarray(o.semi_axes_m) / s, volume_m3=o.volume_m3 / v,
        volume_noprior_m3=o.volume_noprior_m3 / v,
        volume_moments_m3=None if o.volume_moments_m3 is None else o.volume_moments_m3 / v) for o in bubbles])
        for f, t, bubbles in obs]
