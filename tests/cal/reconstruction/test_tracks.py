"""Track post-processing (bubblebox_cal.reconstruction.tracks) on tracks built by hand with known motion."""
import numpy as np

from bubblebox_cal.reconstruction import tracks
from bubblebox_cal.reconstruction.observation import Observation
from bubblebox_cal.reconstruction.tracking import Track

V = np.array([0.001, -0.0005, 0.003])   # m per frame


def _track(tid, frames, x0, radius=0.002, unpositioned=()):
    tr = Track(tid)
    for f in frames:
        c = x0 + V * f
        tr.frames.append(f)
        tr.times.append(f / 120.0)
        tr.obs.append(Observation(centre_m=c, semi_axes_m=np.full(3, radius), volume_m3=1e-9,
                                  volume_noprior_m3=1e-9, positioned=f not in unpositioned))
    return tr


def test_track_position_interpolates_and_extrapolates_straight_motion():
    """Inside the track (also across observations without a 3D position) and up to 2 frames beyond its ends the
    position is the straight path; further out there is none."""
    x0 = np.array([0.01, 0.02, -0.05])
    tr = _track(0, list(range(10, 30)), x0, unpositioned={15, 16, 29})
    for f in (10, 12.5, 15, 16, 28, 29, 30, 8, 9):
        np.testing.assert_allclose(tracks._track_position(tr, f), x0 + V * f, atol=1e-12)
    assert tracks._track_position(tr, 7) is None and tracks._track_position(tr, 32) is None
    P = tracks._Positions([tr]).many(0, np.array([5, 8, 20, 31, 40]), 3)
    assert np.isnan(P[[0, 4], 0]).all()
    np.testing.assert_allclose(P[1:4], x0 + V * np.array([[8], [20], [31]]), atol=1e-12)


def test_merged_tracks_flags_the_shorter_track_inside_a_longer_one():
    """A track whose centre lies within its own radius of a longer track at most frames is a merged blob; a
    track alongside at 3 radii, and the longer track itself, are not."""
    x0 = np.array([0.0, 0.0, -0.05])
    long = _track(0, list(range(0, 40)), x0, radius=0.003)
    inside = _track(1, list(range(5, 25)), x0 + [0.001, 0.0, 0.0], radius=0.003)
    beside = _track(2, list(range(5, 25)), x0 + [0.009, 0.0, 0.0], radius=0.003)
    later = _track(3, list(range(60, 80)), x0 + [0.001, 0.0, 0.0], radius=0.003)   # same place, other time
    assert tracks._merged_tracks([long, inside, beside, later]) == {1}

