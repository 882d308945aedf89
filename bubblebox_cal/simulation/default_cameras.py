"""The default Bubble Box cameras (and a GoPro-class tank camera) as plain constructors.

Numbers come from the Bubble Box paper (Jordt et al., Sensors 2015, §2.1: 1024 x 1024 machine-vision
cameras with a 70° field of view, 10 cm dome ports, the corridor seen from 10 cm, 20 cm corridor with 6 mm
acrylic walls; a light-weight version with 1280 x 720 GoPro Hero3 cameras in flat housings) and from typical
hardware where the paper is silent (marked "typical" below). Frames: camera frame, OpenCV axes, metres.

The housing stores geometry; water is a condition: every constructor takes `outer_index` (default: the tank,
fresh water at 20 °C) and `Camera.with_outer_index` swaps it for deployment conditions.

Indices are for green light (550 nm, the water module's default; glass and plastics at the mercury e-line,
546.1 nm), relative to air:

| constant                 | value   | source |
|--------------------------|---------|--------|
| TANK_WATER_INDEX         | 1.3343  | fresh water, 20 °C, surface (`water.WaterConditions.tank_fresh_20c`) |
| DEEP_SEA_WATER_INDEX     | 1.3444  | 1500 m, 3 °C, 35 PSU (`water.WaterConditions.deep_sea`) |
| BOROSILICATE_INDEX       | 1.4734  | borosilicate 3.3 (Schott Borofloat 33, n_e), typical deep-sea port and dome glass |
| BK7_INDEX                | 1.5187  | Schott N-BK7, n_e |
| PMMA_INDEX               | 1.4936  | acrylic (PMMA, "Perspex"), 546 nm |
| POLYCARBONATE_INDEX      | 1.5907  | polycarbonate, 546 nm (GoPro-class housings) |
"""
from __future__ import annotations

import numpy as np

from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.dome import DomePort
from bubblebox_cal.geometry.housings.flat import FlatPort
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.geometry.water import WaterConditions

TANK_WATER = WaterConditions.tank_fresh_20c()
DEEP_SEA_WATER = WaterConditions.deep_sea()
TANK_WATER_INDEX = TANK_WATER.refractive_index()
DEEP_SEA_WATER_INDEX = DEEP_SEA_WATER.refractive_index()
BOROSILICATE_INDEX = 1.4734
BK7_INDEX = 1.5187
PMMA_INDEX = 1.4936
POLYCARBONATE_INDEX = 1.5907

# Bubble Box machine-vision camera (paper §2.1): 1024 x 1024 px, 70° field of view in air (horizontal =
# vertical, square sensor): f = 512 / tan(35°) = 731.2 px. Principal point a few pixels off centre and a mild
# barrel distortion, as a real calibration of a C-mount 8 mm lens on a 2/3" sensor typically gives (typical).
BUBBLEBOX_SIZE = (1024, 1024)
BUBBLEBOX_LENS_PARAMS = (731.2, 731.6, 514.3, 509.1,      # fx, fy, cx, cy (px)
                         -0.052, 0.011, 2.0e-4, -1.5e-4)   # k1, k2, p1, p2 (OPENCV)

# Flat port (typical for a 1500 m-rated machine-vision housing): the entrance pupil 12 mm behind a 10 mm
# borosilicate window, its normal tilted 1.5° (a housing is never mounted perfectly square). In front of it
# the water gap to the corridor wall, the 6 mm transparent acrylic wall (paper §2.1) and the corridor water.
# Camera to corridor wall = 10 cm (paper §2.1): gap = 0.100 - 0.012 - 0.010 = 0.078 m.
FLATPORT_DISTANCE_M = 0.012
FLATPORT_GLASS_THICKNESS_M = 0.010
FLATPORT_TILT_DEG = 1.5
CORRIDOR_STANDOFF_M = 0.100     # projection centre -> outer face of the corridor wall, along the port normal
CORRIDOR_WALL_THICKNESS_M = 0.006
CORRIDOR_WIDTH_M = 0.20
# Middle of the corridor along the flat-port camera's axis: wall face + wall + half the corridor = 0.206 m.
CORRIDOR_MIDDLE_M = CORRIDOR_STANDOFF_M + CORRIDOR_WALL_THICKNESS_M + CORRIDOR_WIDTH_M / 2

# Dome port (paper §2.1: 10 cm diameter dome ports on titanium deep-sea housings). Typical 100 mm-OD
# borosilicate dome rated for the deep sea: inner radius 43 mm, 7 mm wall. "Slightly decentred": the
# entrance pupil sits 0.4 mm right, 0.3 mm up and 1.5 mm behind the dome centre (typical mounting and
# entrance-pupil uncertainty): the dome centre is at (+0.4, -0.3, +1.5) mm in the camera frame.
DOME_INNER_RADIUS_M = 0.043
DOME_THICKNESS_M = 0.007
DOME_CENTRE_M = (0.0004, -0.0003, 0.0015)

# GoPro Hero3-class camera at 1280 x 720 (paper §2.1, light-weight version): 600 px focal length with the
# strong barrel distortion of its wide lens (≈102° horizontal, ≈116° diagonal field of view in air, typical),
# in a flat polycarbonate housing port 2.5 mm thick, the entrance pupil 4 mm behind it, tilted 0.5°.
GOPRO_SIZE = (1280, 720)
GOPRO_LENS_PARAMS = (600.0, 600.0, 641.2, 358.7, -0.22, 0.05, 0.0, 0.0)
GOPRO_PORT_DISTANCE_M = 0.004
GOPRO_PORT_THICKNESS_M = 0.0025
GOPRO_TILT_DEG = 0.5


def _tilted_normal(tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit normal tilted `tilt_deg` away from +z towards the image direction `azimuth_deg` (0 = +x)."""
    t, a = np.radians(tilt_deg), np.radians(azimuth_deg)
    return np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])


def bubblebox_lens() -> LensModel:
    """The in-air lens of a Bubble Box camera: OPENCV, 1024 x 1024, ~70° field of view."""
    return LensModel("OPENCV", np.array(BUBBLEBOX_LENS_PARAMS), *BUBBLEBOX_SIZE)


def bubblebox_flatport_camera(outer_index: float = TANK_WATER_INDEX) -> Camera:
    """Bubble Box camera behind a flat port, looking through the corridor's acrylic wall.

    Light path: air | 10 mm borosilicate port | 78 mm water | 6 mm acrylic wall | water (the corridor).
    `outer_index` is the water's index (both water layers: the box is flooded).
    """

    gap = CORRIDOR_STANDOFF_M - FLATPORT_DISTANCE_M - FLATPORT_GLASS_THICKNESS_M
    return Camera(bubblebox_lens(), FlatPort(
        normal=_tilted_normal(FLATPORT_TILT_DEG, 30.0),
        distance=FLATPORT_DISTANCE_M,
        layers=[(FLATPORT_GLASS_THICKNESS_M, BOROSILICATE_INDEX), (gap, outer_index),
                (CORRIDOR_WALL_THICKNESS_M, PMMA_INDEX)],
        outer_index=outer_index))


def bubblebox_dome_camera(outer_index: float = TANK_WATER_INDEX) -> Camera:
    """Bubble Box deep-sea camera behind a 10 cm (outer diameter) borosilicate dome, slightly decentred.

    The corridor wall is not in this camera's light path (the deep-sea box views the corridor through the dome
    directly); use `bubblebox_flatport_camera` for the configuration with the acrylic wall.
    """

    return Camera(bubblebox_lens(), DomePort(
        centre=np.array(DOME_CENTRE_M), inner_radius=DOME_INNER_RADIUS_M, thickness=DOME_THICKNESS_M,
        glass_index=BOROSILICATE_INDEX, outer_index=outer_index))


def gopro_flat_camera(outer_index: float = TANK_WATER_INDEX) -> Camera:
    """GoPro Hero3-class camera (1280 x 720) in a flat polycarbonate housing: air | 2.5 mm PC | water."""

    lens = LensModel("OPENCV", np.array(GOPRO_LENS_PARAMS), *GOPRO_SIZE)
    return Camera(lens, FlatPort(
        normal=_tilted_normal(GOPRO_TILT_DEG, -60.0), distance=GOPRO_PORT_DISTANCE_M,
        layers=[(GOPRO_PORT_THICKNESS_M, POLYCARBONATE_INDEX)], outer_index=outer_index))


DEFAULT_CAMERAS = {
    "flatport": bubblebox_flatport_camera,
    "dome": bubblebox_dome_camera,
    "gopro": gopro_flat_camera,
}


def default_camera(name: str, outer_index: float = TANK_WATER_INDEX) -> Camera:
    """A built-in camera by name ("flatport", "dome", "gopro"); KeyError names the choices."""
    try:
        return DEFAULT_CAMERAS[name](outer_index)
    except KeyError:
        raise KeyError(f"unknown default camera {name!r}; use one of {', '.join(DEFAULT_CAMERAS)}") from None
