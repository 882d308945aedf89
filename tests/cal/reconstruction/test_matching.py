"""Refractive epipolar matching helpers (bubblebox_cal.reconstruction.matching) on polylines of known geometry."""
import numpy as np

from bubblebox_cal.reconstruction import matching


def test_polyline_distances_of_many_polylines_at_once():
    """Distances to many epipolar polylines at once (the frame's matching costs) against the geometry of a
    polyline with known distances: a straight segment and a right angle, NaN vertices splitting them."""
    straight = np.c_[np.linspace(0, 100, 11), np.zeros(11)]
    corner = np.r_[np.c_[np.zeros(6), np.linspace(50, 0, 6)], np.c_[np.linspace(10, 50, 5), np.zeros(5)]]
    split = straight.copy()
    split[5] = np.nan                                        # the segments touching vertex 5 are gone
    empty = np.full((11, 2), np.nan)
    q = np.array([[50.0, 3.0], [-4.0, 0.0], [110.0, 0.0], [5.0, 20.0], [50.0, -2.0]])
    D = matching.polyline_distances(np.stack([straight, corner, split, empty]), q)
    np.testing.assert_allclose(D[0], [3.0, 4.0, 10.0, 20.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(D[1], [np.hypot(0, 3.0), 4.0, 60.0, 5.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(D[2][[1, 2, 3]], [4.0, 10.0, 20.0], atol=1e-12)
    assert D[2][0] == np.hypot(10.0, 3.0)                   # nearest surviving vertex (40, 0) or (60, 0)
    assert np.all(np.isinf(D[3]))
    for p, row in zip(np.stack([straight, corner, split, empty]), D):
        np.testing.assert_allclose(row, matching.polyline_distance(p, q), atol=1e-12)
