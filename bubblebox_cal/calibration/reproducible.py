"""Calibrations that give the same numbers bit for bit on the same data.

OpenCV's calibration solvers (calibrateCamera, stereoCalibrate, fisheye.calibrate) sum their normal equations
in parallel, in an order that changes from run to run: the same detections gave focal lengths differing by
~1e-9 relative. That is far below any physical significance, but it makes a calibration impossible to
reproduce exactly (checksums, regression comparisons). Their cost is negligible next to detection, so they run
on one OpenCV thread.
"""
from __future__ import annotations

import contextlib


class opencv_single_thread(contextlib.ContextDecorator):
    """Context manager / decorator: OpenCV on one thread inside, the previous thread count restored after."""

    def __enter__(self):
        import cv2

        self._cv2 = cv2
        self._n = cv2.getNumThreads()
        cv2.setNumThreads(1)
        return self

    def __exit__(self, *exc):
        self._cv2.setNumThreads(self._n)
        return False


__all__ = ["opencv_single_thread"]
