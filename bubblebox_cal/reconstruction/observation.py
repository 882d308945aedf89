"""One bubble seen in one frame: what the frame stage measures and tracking links."""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class Observation:
    """A bubble in one frame (world frame of the rig the frame stage was given, metres).

    centre_m (3,), semi_axes_m (3,: two horizontal, then vertical), volume_m3 (with the prior: a vertical
    symmetry axis), volume_noprior_m3 (largest vertical-axis ellipsoid inside both viewing cones).
    monocular: seen in one view only (`camera`; its depth is a guess, `ray` = (origin, direction) of its centre).
    overlap: one silhouette of a pair merged in the other view (position from its chord, size not used;
    `first_view`: the camera of the clean silhouette, whose centre ray the position lies on; `chord_px`: (that
    silhouette's centre px, the chord's midpoint px in the other view, the epipolar curve's unit normal there,
    the midpoint's motion per px of sideways shift of the curve) -- for the error bars).
    sized: its size may enter the bubble's volume. positioned: its centre is a 3D measurement.
    merged: a single-view silhouette that looks like two bubbles. shape_failed: the cone fit failed (no size).
    volume_moments_m3: the second-moment volume where the cone fit replaced it; fit_rms_m / fit_rays: the cone
    fit's rms tangency residual (m) and number of rays (the error bars' edge-location scatter).
    epipolar_px / ray_gap_m (stereo pairs): distance of the second view's centre from the first view's
    refractive epipolar curve (px), and the distance between the two centre rays (m). view_rays: the two centre
    rays of a stereo pair (the ghost-track check). split: one view's silhouette was split from touching bubbles.

    Read access by field name (`obs["centre_m"]`, `obs.get("camera")`) serves record-style consumers.
    """
    centre_m: np.ndarray
    semi_axes_m: np.ndarray
    volume_m3: float
    volume_noprior_m3: float
    monocular: bool = False
    overlap: bool = False
    sized: bool = True
    positioned: bool = True
    camera: str | None = None
    first_view: str | None = None
    chord_px: tuple | None = None
    fit_rms_m: float | None = None
    fit_rays: int | None = None
    ray: tuple | None = None
    merged: bool = False
    shape_failed: bool = False
    volume_moments_m3: float | None = None
    epipolar_px: float | None = None
    ray_gap_m: float | None = None
    view_rays: dict | None = None      # stereo pairs: {camera: (origin, direction)} of each view's centre ray
    split: bool = False                # from a silhouette of touching bubbles split in one view (size not used)

    def __getitem__(self, key: str):
        if key not in _FIELDS:
            raise KeyError(key)
        return getattr(self, key)

    def get(self, key: str, default=None):
        return getattr(self, key, default) if key in _FIELDS else default


_FIELDS = frozenset(f.name for f in dataclasses.fields(Observation))
