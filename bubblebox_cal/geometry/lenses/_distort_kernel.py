"""Compiled (numba) rational + tangential (OpenCV) distortion and its 2x2 Jacobian, point by point.

The same expressions, in the same order, as the numpy path of `models._distort` (results agree to the ulp;
tests/cal/geometry/test_lens_models.py); one pass instead of ~35 small array operations per call, which made
`_distort` the camera model's largest cost in the reconstruction profile (issue 19: every projection and every
step of the exact undistortion). `cache=True`: compiled once per machine into __pycache__. Imported lazily.
"""
from __future__ import annotations

import numba


@numba.njit(cache=True, error_model="numpy")
def distort(xy, k1, k2, p1, p2, k3, k4, k5, k6, want_jacobian, out, J):
    """xy (N,2) normalized -> out (N,2) distorted normalized and, with `want_jacobian`, J (N,2,2)
    d out / d xy, written in place."""
    for i in range(xy.shape[0]):
        x = xy[i, 0]
        y = xy[i, 1]
        r2 = x * x + y * y
        a = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        b = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        rad = a / b
        out[i, 0] = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        out[i, 1] = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        if want_jacobian:
            da = k1 + r2 * (2 * k2 + 3 * k3 * r2)
            db = k4 + r2 * (2 * k5 + 3 * k6 * r2)
            drad = (da * b - a * db) / (b * b)
            J[i, 0, 0] = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
            j01 = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
            J[i, 0, 1] = j01
            J[i, 1, 0] = j01
            J[i, 1, 1] = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
