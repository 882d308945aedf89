"""Quick board finder for live feedback during a calibration capture: found or not, and coverage per region.

bubblebox_ctrl knows nothing about geometry; this only answers "is a board visible, and where in the image",
with OpenCV's fast checks. The real detection is bubblebox_cal's job. Target spec strings (same syntax as
bubblebox_cal.calibration.targets, parsed minimally here):

- ``checkerboard:9x6:0.025``  inner corners (columns x rows), square size in metres
- ``charuco:10x7:0.030:0.022:DICT_5X5_100``  squares, square and marker size in metres, ArUco dictionary
"""
from __future__ import annotations

import dataclasses

import numpy as np


class TargetSpecError(ValueError):
    pass


@dataclasses.dataclass(frozen=True)
class TargetSpec:
    kind: str
    nx: int
    ny: int
    square_m: float
    marker_m: float | None = None
    dictionary: str | None = None


def parse_target_spec(spec: str) -> TargetSpec:
    """Parse a `--target` string; raises TargetSpecError naming the field and the expected form."""
    parts = spec.strip().split(":")
    forms = "checkerboard:9x6:0.025 or charuco:10x7:0.030:0.022:DICT_5X5_100"
    kind = parts[0].lower()
    if kind not in ("checkerboard", "charuco"):
        raise TargetSpecError(f"--target {spec!r}: unknown board kind {parts[0]!r}; expected {forms}")
    want = 3 if kind == "checkerboard" else 5
    if len(parts) != want:
        raise TargetSpecError(f"--target {spec!r}: expected {want} ':'-separated fields, e.g. {forms}")
    try:
        nx, ny = (int(v) for v in parts[1].lower().split("x"))
        sq = float(parts[2])
        mk = float(parts[3]) if kind == "charuco" else None
    except ValueError:
        raise TargetSpecError(f"--target {spec!r}: size must be COLSxROWS and lengths in metres, e.g. {forms}") \
            from None
    if nx < 2 or ny < 2 or not (0 < sq < 10):
        raise TargetSpecError(f"--target {spec!r}: need at least 2x2 and a square size in metres (0..10)")
    dictionary = None
    if kind == "charuco":
        import cv2
        dictionary = parts[4]
        if not hasattr(cv2.aruco, dictionary):
            raise TargetSpecError(f"--target {spec!r}: unknown ArUco dictionary {dictionary!r} "
                                  "(e.g. DICT_4X4_50, DICT_5X5_100, DICT_6X6_250)")
        if not (0 < mk < sq):
            raise TargetSpecError(f"--target {spec!r}: marker size must be smaller than the square size")
    return TargetSpec(kind, nx, ny, sq, mk, dictionary)


class BoardFinder:
    """`find(gray) -> (found, points (N, 2) pixels)`; fast, approximate (no sub-pixel refinement)."""

    def __init__(self, spec: TargetSpec | str, *, min_markers: int = 4):
        import cv2

        self.spec = parse_target_spec(spec) if isinstance(spec, str) else spec
        self._cv2 = cv2
        self.min_markers = min_markers
        if self.spec.kind == "charuco":
            d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.spec.dictionary))
            self._detector = cv2.aruco.ArucoDetector(d, cv2.aruco.DetectorParameters())

    def find(self, image: np.ndarray) -> tuple[bool, np.ndarray]:
        cv2 = self._cv2
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if gray.dtype != np.uint8:
            gray = cv2.convertScaleAbs(gray, alpha=255.0 / max(1.0, float(gray.max())))
        if self.spec.kind == "checkerboard":
            ok, corners = cv2.findChessboardCorners(
                gray, (self.spec.nx, self.spec.ny),
                flags=cv2.CALIB_CB_FAST_CHECK | cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            return bool(ok), (corners.reshape(-1, 2).astype(np.float64) if ok else np.zeros((0, 2)))
        corners, ids, _ = self._detector.detectMarkers(gray)
        if ids is None or len(ids) < self.min_markers:
            return False, np.zeros((0, 2))
        return True, np.concatenate([c.reshape(-1, 2) for c in corners]).astype(np.float64)


class Coverage:
    """Running count, per cell of a `cells` x `cells` grid, of frames whose board touched that cell."""

    def __init__(self, width: int, height: int, cells: int = 3):
        self.width, self.height, self.cells = width, height, cells
        self.counts = np.zeros((cells, cells), np.int64)

    def add(self, points: np.ndarray) -> None:
        if len(points) == 0:
            return
        cx = np.clip((points[:, 0] * self.cells / self.width).astype(int), 0, self.cells - 1)
        cy = np.clip((points[:, 1] * self.cells / self.height).astype(int), 0, self.cells - 1)
        hit = np.zeros_like(self.counts, dtype=bool)
        hit[cy, cx] = True
        self.counts += hit

    def text(self) -> str:
        return "[" + " | ".join(" ".join(f"{v:d}" for v in row) for row in self.counts) + "]"

    def empty_cells(self) -> int:
        return int((self.counts == 0).sum())
