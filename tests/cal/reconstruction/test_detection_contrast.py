"""Detection independent of the bubbles' contrast (issue 20): the silhouette is the region inside the outer edge
whatever its core, pale bubbles (turbid water) and dark discs are cut at their own half-contrast edge, an uneven
back-light is modelled from the frames, touching bubbles are split. Truth: the drawn ellipses (cv2.ellipse,
anti-aliased), independent of the detector."""
import math

import cv2
import numpy as np
import pytest

from bubblebox_cal.reconstruction import detection

BG = 220


def _draw(shape, ells, rim, core, bg=BG, noise=1.0, seed=0, light=None):
    """Ellipses ((cx, cy), (w, h), angle) with a `rim`-level body and a `core`-level centre (40 %), on `bg`
    (times the `light` field when given), anti-aliased by drawing at 4x and averaging."""
    H, W = shape
    big = np.full((4 * H, 4 * W), float(bg), np.float32)
    for (cx, cy), (w, h), a in ells:
        c4 = (4 * cx + 1.5, 4 * cy + 1.5)
        cv2.ellipse(big, (c4, (4 * w, 4 * h), a), float(rim), -1)
        cv2.ellipse(big, (c4, (1.6 * w, 1.6 * h), a), float(core), -1)
    img = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA)
    if light is not None:
        img = img * light
    rng = np.random.default_rng(seed)
    return np.clip(np.rint(img + rng.normal(scale=noise, size=img.shape)), 0, 255).astype(np.uint8)


ELLS = [((100.0, 90.0), (50.0, 36.0), 20.0), ((300.0, 200.0), (24.0, 22.0), 0.0),
        ((180.0, 300.0), (70.0, 40.0), 100.0), ((420.0, 80.0), (14.0, 12.0), 45.0)]


def _check(dets, ells, rel=0.04):
    assert len(dets) == len(ells)
    for c, (w, h), a in ells:
        d = min(dets, key=lambda d: np.hypot(*(d.centre_px - c)))
        np.testing.assert_allclose(d.centre_px, c, atol=0.3)
        assert d.area_px == pytest.approx(math.pi * w * h / 4, rel=rel, abs=4.0)


@pytest.mark.parametrize("name,rim,core", [("bright-core ring", 25, 200), ("dark disc", 30, 60),
                                           ("pale", 152, 185), ("very pale", 175, 200)])
def test_silhouette_is_the_outer_edge_whatever_the_contrast(name, rim, core):
    img = _draw((400, 500), ELLS, rim, core)
    dets = detection.detect(img)
    _check(dets, ELLS)
    # the contrast figure the validity check reports: 1 - darkest / back-light
    assert np.median([d.contrast for d in dets]) == pytest.approx(1 - rim / BG, abs=0.03)


def test_the_fixed_threshold_misses_pale_bubbles():
    """The failure the adaptive detector fixes: halfway to the dark-rim level (123) is below a pale rim."""
    img = _draw((400, 500), ELLS, 152, 185)
    assert detection.detect(img, adaptive=False) == []
    assert len(detection.detect(img)) == len(ELLS)


def test_uneven_back_light_with_the_background_model():
    H, W = 400, 500
    v, u = np.mgrid[0:H, 0:W]
    light = (1.0 - 0.35 * u / W).astype(np.float32)           # 35 % darker on the right
    rng = np.random.default_rng(1)
    frames = []
    for k in range(9):                                          # the bubbles move, the light does not
        e = [((float(rng.uniform(40, 460)), float(rng.uniform(40, 360))), (30.0, 26.0), 0.0) for _ in range(4)]
        frames.append(_draw((H, W), e, 150, 185, light=light, seed=k))
    model, spread = detection.background_model(frames)
    assert spread == pytest.approx(0.35 / 0.83, rel=0.15) and model is not None
    np.testing.assert_allclose(model[::20, 20:-20:20], BG * light[::20, 20:-20:20], rtol=0.02)
    # pale bubbles on the darker side (the image median lies 15 % above the light there)
    ells = [((440.0, 120.0), (30.0, 24.0), 0.0), ((400.0, 300.0), (40.0, 30.0), 30.0), ((80.0, 200.0), (30.0, 30.0), 0)]
    img = _draw((H, W), ells, 150, 185, light=light, seed=20)
    _check(detection.detect(img, background=model), ells, rel=0.06)


def test_touching_bubbles_are_split_into_their_bodies():
    ells = [((150.0, 150.0), (40.0, 40.0), 0.0), ((186.0, 156.0), (36.0, 36.0), 0.0)]   # overlapping by 2 px
    img = _draw((300, 300), ells, 30, 200)
    dets = detection.detect(img)
    assert len(dets) == 1                                       # one silhouette, two bodies
    parts = detection.split_touching(dets[0])
    assert len(parts) == 2 and all(p.split for p in parts)
    for (c, (w, h), _), p in zip(ells, sorted(parts, key=lambda p: p.centre_px[0])):
        np.testing.assert_allclose(p.centre_px, c, atol=2.0)
        assert p.area_px == pytest.approx(math.pi * w * h / 4, rel=0.12)
    # a single ellipse, however elongated, stays whole
    one = detection.detect(_draw((300, 300), [((150.0, 150.0), (80.0, 40.0), 30.0)], 30, 200))
    assert len(detection.split_touching(one[0])) == 1
