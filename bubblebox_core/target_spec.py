"""Calibration-target spec strings, parsed once for both sides (live capture feedback and calibration).

- `checkerboard:9x6:0.025` — inner corners, columns x rows (OpenCV patternSize), square size in metres.
- `charuco:10x7:0.030:0.022:DICT_5X5_100` — squares x squares, square and marker size in metres, ArUco
  dictionary name (checked against OpenCV by whoever builds the detector).
"""
from __future__ import annotations

import dataclasses
import math
import re

from bubblebox_core.errors import InputError

KINDS = ("checkerboard", "charuco")
# OpenCV's predefined ArUco dictionaries (cv2.aruco.DICT_*, OpenCV 4.x)
ARUCO_DICTIONARIES = tuple(f"DICT_{b}X{b}_{n}" for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)) + (
    "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10",
    "DICT_APRILTAG_36h11", "DICT_ARUCO_MIP_36h12", "DICT_APRILTAG_16H5", "DICT_APRILTAG_25H9",
    "DICT_APRILTAG_36H10", "DICT_APRILTAG_36H11", "DICT_ARUCO_MIP_36H12")
FORMS = ("'checkerboard:COLSxROWS:SQUARE_M' (inner corners, e.g. checkerboard:9x6:0.025) or "
         "'charuco:SQXxSQY:SQUARE_M:MARKER_M:DICT' (e.g. charuco:10x7:0.030:0.022:DICT_5X5_100)")


class TargetSpecError(InputError):
    """A board spec that cannot be understood; the message gives the expected form."""


@dataclasses.dataclass(frozen=True)
class TargetSpec:
    """A parsed spec. `squares_x`, `squares_y` count squares (a checkerboard's inner corners + 1); metres."""
    kind: str
    squares_x: int
    squares_y: int
    square_size: float
    marker_size: float | None = None
    dictionary: str | None = None

    def __post_init__(self):
        check_target(self.kind, self.squares_x, self.squares_y, self.square_size, self.marker_size,
                     self.dictionary)

    @property
    def spec(self) -> str:
        """The canonical spec string."""
        if self.kind == "checkerboard":
            return f"checkerboard:{self.inner_x}x{self.inner_y}:{self.square_size:g}"
        return (f"charuco:{self.squares_x}x{self.squares_y}:{self.square_size:g}:{self.marker_size:g}:"
                f"{self.dictionary}")

    @property
    def inner_x(self) -> int:
        return self.squares_x - 1

    @property
    def inner_y(self) -> int:
        return self.squares_y - 1


def check_target(kind: str, squares_x: int, squares_y: int, square_size: float, marker_size=None,
                 dictionary=None, *, source: str = "board") -> None:
    """Raise TargetSpecError unless the fields describe a usable board."""
    if kind not in KINDS:
        raise TargetSpecError(f"{source}: unknown board kind {kind!r}; use one of {KINDS}")
    if squares_x < 3 or squares_y < 3:
        raise TargetSpecError(f"{source}: board needs at least 3 x 3 squares, got {squares_x} x {squares_y}")
    if squares_x > 500 or squares_y > 500:  # a mistyped number must not allocate millions of corners
        raise TargetSpecError(f"{source}: board of {squares_x} x {squares_y} squares: at most 500 x 500")
    if not (math.isfinite(square_size) and 0 < square_size < 10):
        raise TargetSpecError(f"{source}: square size must be in metres (0 < s < 10), got {square_size}")
    if kind == "charuco":
        if marker_size is None or not (math.isfinite(marker_size) and 0 < marker_size < square_size):
            raise TargetSpecError(f"{source}: ChArUco marker size must be smaller than the square size "
                                  f"{square_size} m and > 0, got {marker_size}")
        if dictionary not in ARUCO_DICTIONARIES:
            raise TargetSpecError(f"{source}: unknown ArUco dictionary {dictionary!r}; use an OpenCV name "
                                  "such as DICT_4X4_50, DICT_5X5_100, DICT_6X6_250")


def parse_target_spec(spec: str) -> TargetSpec:
    """Parse a spec string (module docstring); raises TargetSpecError naming the field and the expected form."""
    text = str(spec).strip()
    src = f"board spec {text!r}"
    parts = text.split(":")
    kind = parts[0].lower()
    if kind not in KINDS:
        raise TargetSpecError(f"{src}: unknown board kind {parts[0]!r}; expected {FORMS}")
    want = 3 if kind == "checkerboard" else 5
    if len(parts) != want:
        raise TargetSpecError(f"{src}: expected {want} ':'-separated fields, e.g. {FORMS}")
    m = re.fullmatch(r"(\d+)x(\d+)", parts[1].lower())
    try:
        if not m:
            raise ValueError
        nx, ny = int(m[1]), int(m[2])
        sq = float(parts[2])
        mk = float(parts[3]) if kind == "charuco" else None
    except ValueError:
        raise TargetSpecError(f"{src}: size must be COLSxROWS and lengths in metres; expected {FORMS}") from None
    if kind == "checkerboard":
        sx, sy, dictionary = nx + 1, ny + 1, None
    else:
        sx, sy, dictionary = nx, ny, parts[4]
    check_target(kind, sx, sy, sq, mk, dictionary, source=src)
    return TargetSpec(kind, sx, sy, sq, mk, dictionary)


def spec_fields(t: TargetSpec) -> tuple:
    """(kind, squares_x, squares_y, square_size, marker_size, dictionary) of a spec, to build a subclass."""
    return t.kind, t.squares_x, t.squares_y, t.square_size, t.marker_size, t.dictionary


__all__ = ["TargetSpec", "TargetSpecError", "parse_target_spec", "check_target", "spec_fields", "KINDS",
           "ARUCO_DICTIONARIES"]
