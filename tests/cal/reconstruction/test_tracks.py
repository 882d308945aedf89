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



def test_duplicate_tracks_inside_a_longer_bubble_are_dropped_touching_ones_kept():
    """Two bubbles cannot interpenetrate: a shorter track whose centre lies inside a longer track's bubble (centre
    distance 1.5 radii of two 3 mm bubbles, sum 6 mm) is that bubble again; one touching it (2 radii) is not."""
    x0 = np.array([0.0, 0.0, -0.05])
    long = _track(0, list(range(0, 40)), x0, radius=0.003)
    dup = _track(1, list(range(10, 14)), x0 + [0.0045, 0.0, 0.0], radius=0.003)
    touching = _track(2, list(range(10, 14)), x0 + [0.0, 0.0061, 0.0], radius=0.003)
    assert tracks._duplicate_tracks([long, dup, touching]) == {1}


def test_interleaved_tracks_sharing_only_weak_frames_are_joined():
    """One bubble, two tracks alternating frames, both holding frame 6 where one pairing is a merged-silhouette
    overlap: joined, keeping the sized observation; two bubbles side by side at every frame are not."""
    from bubblebox_cal.reconstruction import tracking
    x0 = np.array([0.0, 0.0, -0.05])
    a = _track(0, [0, 1, 2, 3, 4, 5, 6, 8, 9, 11, 12, 13, 14], x0)
    b = _track(1, [6, 7, 10], x0 + [0.0005, 0.0, 0.0])
    b.obs[0].overlap, b.obs[0].sized = True, False
    out = tracking.merge_interleaved([a, b])
    assert len(out) == 1 and out[0].frames == list(range(15)) and out[0].obs[6].sized
    c = _track(2, list(range(15)), x0 + [0.0005, 0.0, 0.0])
    for o in c.obs:
        o.overlap = True
    assert len(tracking.merge_interleaved([_track(0, list(range(15)), x0), c])) == 2


def test_fragments_sharing_a_weak_boundary_frame_are_joined():
    """A merged silhouette paired twice at frame 10 ends one fragment and starts the next: joined into one track
    holding each frame once; two fragments that both hold frame 10 with sized pairings are not."""
    from bubblebox_cal.reconstruction import tracking
    x0 = np.array([0.0, 0.0, -0.05])
    a = _track(0, list(range(0, 11)), x0)
    b = _track(1, list(range(10, 20)), x0 + [0.0, 0.0005, 0.0])
    a.obs[-1].overlap, a.obs[-1].sized = True, False
    b.obs[0].overlap, b.obs[0].sized = True, False
    prior = V[2] * 120.0
    out = tracking.merge_fragments([a, b], prior_rise_m_s=prior)
    assert len(out) == 1 and out[0].frames == list(range(20))
    c, d = _track(0, list(range(0, 11)), x0), _track(1, list(range(10, 20)), x0 + [0.0, 0.0005, 0.0])
    assert len(tracking.merge_fragments([c, d], prior_rise_m_s=prior)) == 2
