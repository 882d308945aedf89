"""The reconstruction's settings: one frozen record instead of keyword arguments spread over the stages."""
from __future__ import annotations

import dataclasses

import numpy as np

from bubblebox_core.errors import InputError

SHAPE_METHODS = ("moments", "cone")
# ray depths (m from the housing) at which a centre's ray is projected into the other view: the refractive
# epipolar curve as a polyline spanning the corridor
EPIPOLAR_DEPTHS_M = np.linspace(0.005, 0.40, 80)


@dataclasses.dataclass(frozen=True)
class ReconstructionOptions:
    """Settings of `pipeline.reconstruct` (SI units; frames of the bundle's world, +z up).

    cams: two camera names = stereo (any pair of the rig), one = monocular mode.
    fps: frame rate (Hz) where frames carry no `timestamp_s`; None = use the timestamps.
    flux_plane_z_m: height (m, world frame) of the horizontal plane whose upward crossings give the flux.
    mono_distance_m: monocular mode: assumed camera-to-bubble distance (m) along the optical axis; None = the
        camera's distance to the corridor centre.
    min_track_frames / min_monocular_frames: observations a 3D / single-view track needs to be a bubble.
    min_track_s: and at least this long (s) at high frame rates (9 frames at 120 Hz, 5 at 60 Hz, 3 at 20 Hz).
    max_gap: frames a track may go unseen and continue.
    roi: None (whole image), "auto" (motion heat map) or {camera: (x, y, w, h)} in pixels.
    deblur: False, True or "auto" (blind PSF + Wiener deconvolution).
    preprocess_frames: frames (spread over the sequence) the preprocessing is fitted on.
    shape_method: "cone" (spheroid tangent to both viewing cones) or "moments" (silhouette second moments).
    workers: processes for the per-frame work; the result does not depend on it.
    epipolar_gate_px / max_ray_gap_m: a stereo pair's centre within this distance (px) of the other view's
        refractive epipolar curve, its two centre rays within this distance (m).
    error_bars: per-bubble standard deviations (`uncertainty.py`: calibration and silhouette shares); False
        skips them (the `*_std*` columns are then absent). edge_sigma_px: an extra edge-location
        uncertainty (px, persistent over a track) in the silhouette share of the size error bars, from the
        user's own validation (default 0: none; the share comes from each track's data).
    backlight_half_angle_deg: the back-light's angular radius seen from the bubbles (deg; a diffuser of radius
        r at distance D: atan(r / D)); the sizes are corrected for the grazing-reflection halo it puts on the
        bubbles' outline (`halo.py`: x 1 / cos(alpha / 2) in size). None: no correction.
    """
    cams: tuple = ("cam0", "cam1")
    fps: float | None = None
    flux_plane_z_m: float = 0.0
    mono_distance_m: float | None = None
    min_track_frames: int = 3
    min_monocular_frames: int = 3
    min_track_s: float = 0.075
    max_gap: int = 3
    roi: object = None
    deblur: object = False
    preprocess_frames: int = 40
    shape_method: str = "cone"
    workers: int = 1
    epipolar_gate_px: float = 4.0
    max_ray_gap_m: float = 0.003
    error_bars: bool = True
    edge_sigma_px: float = 0.0
    backlight_half_angle_deg: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "cams", tuple(self.cams))

    @property
    def mono(self) -> bool:
        return len(self.cams) == 1


class ReconstructionError(InputError):
    """Input the pipeline cannot reconstruct from (message names the input and the fix)."""
