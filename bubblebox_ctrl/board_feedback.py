"""Quick board finder for live feedback during a calibration capture: found or not, and coverage per region.

bubblebox_ctrl knows nothing about geometry; this only answers "is a board visible, and where in the image",
with OpenCV's fast checks. The real detection is bubblebox_cal's job. Target specs: `bubblebox_core.target_spec`.
"""
from __future__ import annotations

import numpy as np

from bubblebox_core.target_spec import TargetSpec, parse_target_spec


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
                gray, (self.spec.inner_x, self.spec.inner_y),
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


__all__ = ["BoardFinder", "Coverage"]
