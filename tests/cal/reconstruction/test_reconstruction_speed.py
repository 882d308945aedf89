"""The faster detection keeps its behaviour: the same detections as the straightforward implementation
(full-image numpy threshold, np.median, one filled full-size mask per contour — kept here as the reference)
and the true silhouettes of drawn ellipses. No timing asserts: speed is measured in
benchmarks/bench_reconstruction.py."""
import math

import cv2
import numpy as np
import pytest

from bubblebox_cal.reconstruction import detection


def _reference_detect(img, *, min_area_px=12, dark_level=26.0):
    bg = float(np.median(img[::4, ::4]))
    thr = 0.5 * (bg + dark_level)
    mask = (img < thr).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in contours:
        if len(c) < 5:
            continue
        filled = np.zeros_like(mask)
        cv2.drawContours(filled, [c], -1, 1, thickness=cv2.FILLED)
        vv, uu = np.nonzero(filled)
        if vv.size < min_area_px:
            continue
        out.append((np.c_[uu, vv].astype(float), cv2.fitEllipse(c)))
    return bg, out


def _scene(seed, n=12, W=640, H=480, noise=6.0):
    rng = np.random.default_rng(seed)
    img = np.full((H, W), 220.0)
    ells = []
    for _ in range(n):
        e = ((float(rng.uniform(0, W)), float(rng.uniform(0, H))),
             (float(rng.uniform(3, 60)), float(rng.uniform(3, 60))), float(rng.uniform(0, 180)))
        ells.append(e)
    im = np.rint(img).astype(np.uint8)
    for e in ells:
        cv2.ellipse(im, e, 20, -1, cv2.LINE_AA)
        # a bright core: an inner contour the detector must ignore
        (cx, cy), (w, h), a = e
        cv2.ellipse(im, ((cx, cy), (w * 0.4, h * 0.4), a), 200, -1)
    im = np.clip(im + rng.normal(scale=noise, size=im.shape), 0, 255).astype(np.uint8)
    return im, ells


@pytest.mark.parametrize("seed", range(6))
def test_same_detections_as_the_reference_implementation(seed):
    img, _ = _scene(seed)
    bg, ref = _reference_detect(img)
    got = detection.detect(img)
    assert detection.background_level(img) == bg
    key = lambda p: (p[0][:, 1].min(), p[0][:, 0].min(), len(p[0]))  # noqa: E731
    ref = sorted(ref, key=key)
    got = sorted([(d.pixels, d.ellipse) for d in got], key=key)
    assert len(got) == len(ref) > 0
    for (pg, eg), (pr, er) in zip(got, ref):
        assert set(map(tuple, pg)) == set(map(tuple, pr))
        assert eg == er


def test_background_level_is_the_exact_median_of_8_bit_images():
    rng = np.random.default_rng(3)
    for shape in ((64, 64), (63, 65), (4, 4), (1, 9)):
        img = rng.integers(0, 256, size=shape, dtype=np.uint8)
        assert detection.background_level(img) == float(np.median(img[::4, ::4]))
    f = rng.normal(size=(40, 41))
    assert detection.background_level(f) == float(np.median(f[::4, ::4]))  # float images: numpy's median


def test_dark_mask_matches_the_strict_threshold():
    img = np.arange(256, dtype=np.uint8).reshape(16, 16)
    for thr in (0.0, 0.5, 1.0, 99.5, 100.0, 255.0, 255.5, 300.0, -3.0):
        assert np.array_equal(detection.dark_mask(img, thr), (img < thr).astype(np.uint8)), thr


def test_detections_are_the_drawn_ellipses():
    """Isolated drawn ellipses (dark rim, bright core): area, centroid and the fitted ellipse match the
    drawing (independent truth), the core's inner contour is not a detection."""
    img = np.full((400, 500), 220, np.uint8)
    truth = [((120.0, 100.0), (60.0, 40.0), 30.0), ((350.0, 250.0), (24.0, 24.0), 0.0),
             ((200.0, 300.0), (80.0, 30.0), 100.0)]
    for e in truth:
        cv2.ellipse(img, e, 20, -1, cv2.LINE_AA)
        cv2.ellipse(img, (e[0], (e[1][0] * 0.4, e[1][1] * 0.4), e[2]), 200, -1)
    dets = detection.detect(img)
    assert len(dets) == len(truth)
    for (c, (w, h), a) in truth:
        d = min(dets, key=lambda d: np.hypot(*(d.centre_px - c)))
        np.testing.assert_allclose(d.centre_px, c, atol=0.5)
        # the filled contour includes its own boundary pixels: about half a pixel more on every side
        assert d.area_px == pytest.approx(math.pi * (w / 2 + 0.5) * (h / 2 + 0.5), rel=0.03)
        (fc, (fw, fh), fa) = d.ellipse
        assert sorted((fw, fh)) == pytest.approx(sorted((w, h)), abs=2.0)
        assert not d.touches_edge


def _rig():
    from bubblebox_cal.simulation.rig_file import load_rig

    return load_rig("bubblebox-flatport").rig("water")


def test_cached_rig_rays_equal_the_rig_rays():
    from bubblebox_cal.geometry.ray_cache import CachedRig

    rig = _rig()
    cached = CachedRig(rig, tile=16)
    rng = np.random.default_rng(0)
    whole = np.c_[rng.integers(0, 1024, 300), rng.integers(0, 1024, 300)].astype(float)
    sub = rng.uniform(0, 1023, (50, 2))
    outside = np.array([[-1.0, 5.0], [1024.0, 3.0], [5.0, 2000.0], [np.nan, 3.0]])
    px = np.concatenate([whole, sub, outside])[rng.permutation(354)]
    for cam in ("cam0", "cam1"):
        o_ref, d_ref = rig.backproject(cam, px)
        for _ in range(2):   # cold (tiles filled now) and warm (served from the tables)
            o, d = cached.backproject(cam, px)
            np.testing.assert_allclose(o, o_ref, rtol=0, atol=1e-13)
            np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-13)
            assert np.array_equal(np.isnan(o), np.isnan(o_ref))
    # a single pixel asked alone matches what a whole tile computed
    o1, d1 = rig.backproject("cam0", whole[:1])
    np.testing.assert_allclose(cached.backproject("cam0", whole[:1])[1], d1, rtol=0, atol=1e-13)
    n = cached.tiles_computed
    cached.backproject("cam0", whole)
    assert cached.tiles_computed == n            # warm: nothing recomputed
    before, n = cached._cams["cam1"].filled[:2, :4].copy(), cached.tiles_computed
    cached.warm("cam1", 0, 0, 64, 32)   # 4 x 2 tiles of 16 px
    assert cached.tiles_computed == n + int((~before).sum())
    assert cached._cams["cam1"].filled[:2, :4].all()
    # everything else is the rig's
    assert cached.names == rig.names and cached.cameras is rig.cameras
    np.testing.assert_array_equal(cached.project("cam1", np.array([[0.0, 0.0, 0.0]])),
                                  rig.project("cam1", np.array([[0.0, 0.0, 0.0]])))


def test_pipeline_frame_is_the_same_with_the_cached_rig():
    from bubblebox_cal.geometry.ray_cache import CachedRig
    from bubblebox_cal.reconstruction import pipeline
    from bubblebox_cal.simulation.bubbles import bubble_state, random_bubbles, render

    rig = _rig()
    st = [bubble_state(b, 0.0) for b in random_bubbles(4, seed=2, frames=4)]
    images = {c: render(rig, c, st, noise=1.0, rng=np.random.default_rng(1)) for c in ("cam0", "cam1")}
    ref = pipeline.reconstruct_frame(rig, images)
    got = pipeline.reconstruct_frame(CachedRig(rig), images)
    assert len(ref["bubbles"]) == len(got["bubbles"]) >= 3
    for a, b in zip(ref["bubbles"], got["bubbles"]):
        assert a["monocular"] == b["monocular"]
        np.testing.assert_allclose(a["centre_m"], b["centre_m"], rtol=0, atol=1e-12)
        assert a["volume_m3"] == pytest.approx(b["volume_m3"], rel=1e-9)
    # and the simulator's truth: every stereo bubble is a true one (within 1 mm)
    C = np.array([s["centre_m"] for s in st])
    for b in got["bubbles"]:
        if not b["monocular"]:
            assert np.min(np.linalg.norm(C - b["centre_m"], axis=1)) < 1e-3


def test_cached_rig_memo_of_sub_pixel_positions():
    from bubblebox_cal.geometry.ray_cache import CachedRig

    rig = _rig()
    cached = CachedRig(rig)
    centres = np.array([[300.25, 400.5], [512.125, 509.75], [300.25, 400.5], [-5.5, 3.25]])
    o_ref, d_ref = rig.backproject("cam1", centres)
    o, d = cached.backproject("cam1", centres)
    assert cached.memo_misses == 3                      # the repeated centre once
    np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-13)
    assert np.array_equal(np.isnan(o), np.isnan(o_ref))  # outside the image: NaN, as the rig says
    o2, d2 = cached.backproject("cam1", centres[[1, 0]])  # asked again (triangulation after matching)
    assert cached.memo_misses == 3
    assert np.array_equal(d2, d[[1, 0]]) and np.array_equal(o2, o[[1, 0]])
    big = np.random.default_rng(0).uniform(0, 1000, (300, 2))   # large sub-pixel batches bypass the memo
    np.testing.assert_allclose(cached.backproject("cam1", big)[1], rig.backproject("cam1", big)[1], atol=1e-13)
    assert cached.memo_misses == 3


@pytest.mark.parametrize("rig_name", ["bubblebox-flatport", "bubblebox-deepsea"])
def test_bilinear_sub_pixel_rays_against_the_exact_camera_model(rig_name):
    """CachedRig(subpixel="bilinear"): a sub-pixel ray from the four cached whole-pixel rays. Against the exact
    refractive back-projection (flat port + wall; thick decentred dome) over the whole image: points along the
    ray up to 0.4 m within 0.5 um (measured ~0.07 um, i.e. < 1e-3 px at the corridor), the same NaN pattern
    near the invalid border, and exact whole-pixel rays unchanged."""
    from bubblebox_cal.geometry.ray_cache import CachedRig
    from bubblebox_cal.simulation.rig_file import load_rig

    rig = load_rig(rig_name).rig("water")
    cached = CachedRig(rig, subpixel="bilinear")
    rng = np.random.default_rng(3)
    for cam in rig.names[:2]:
        W, H = rig.cameras[cam].width, rig.cameras[cam].height
        px = np.c_[rng.uniform(-2, W + 1, 2000), rng.uniform(-2, H + 1, 2000)]
        o_ref, d_ref = rig.backproject(cam, px)
        o, d = cached.backproject(cam, px)
        assert np.array_equal(np.isnan(o[:, 0]), np.isnan(o_ref[:, 0]))
        ok = np.isfinite(o_ref[:, 0])
        assert ok.mean() > 0.9
        for s in (0.0, 0.1, 0.2, 0.4):
            err = np.linalg.norm((o + s * d)[ok] - (o_ref + s * d_ref)[ok], axis=1)
            assert err.max() < 5e-7, (cam, s, err.max())
        np.testing.assert_allclose(np.linalg.norm(d[ok], axis=1), 1.0, atol=1e-12)
    assert cached.bilinear_served > 3000
    whole = np.c_[rng.integers(0, 1024, 50), rng.integers(0, 1024, 50)].astype(float)
    np.testing.assert_allclose(cached.backproject("cam0", whole)[1], rig.backproject("cam0", whole)[1],
                               rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="subpixel"):
        CachedRig(rig, subpixel="nearest")


@pytest.mark.parametrize("subpixel", ["bilinear", "exact"])
def test_compiled_cached_rays_equal_the_numpy_look_up(subpixel):
    """The numba look-up of CachedRig.backproject and the whole-array numpy one (`_backproject_numpy`) give the
    same rays (to the ulp) on whole pixels, sub-pixels, the image border, outside the image and NaN input;
    the counters agree."""
    from bubblebox_cal.geometry.ray_cache import CachedRig
    from bubblebox_cal.simulation.rig_file import load_rig

    rig = load_rig("bubblebox-flatport").rig("water")
    a, b = CachedRig(rig, subpixel=subpixel), CachedRig(rig, subpixel=subpixel)
    rng = np.random.default_rng(5)
    # two corners of the image (a few tiles to fill: the test stays cheap)
    px = np.r_[np.c_[rng.uniform(-3, 40, 800), rng.uniform(990, 1027, 800)],
               np.c_[rng.uniform(990, 1027, 800), rng.uniform(-3, 40, 800)],
               np.c_[rng.integers(-2, 40, 300), rng.integers(990, 1026, 300)].astype(float),
               [[0, 1023], [1023, 0], [1023, 0.5], [0.5, 1023], [np.nan, 3], [5, np.inf], [1023.2, 4], [0, 0]]]
    for _ in range(2):   # tiles filled on the first call, read on the second
        o0, d0 = a._backproject_numpy("cam0", px)
        o1, d1 = b.backproject("cam0", px)
        assert np.array_equal(np.isnan(o0), np.isnan(o1)) and np.array_equal(np.isnan(d0), np.isnan(d1))
        ok = np.isfinite(d0[:, 0])
        assert ok.mean() > 0.9
        np.testing.assert_allclose(o1[ok], o0[ok], rtol=0, atol=1e-15)
        np.testing.assert_allclose(d1[ok], d0[ok], rtol=0, atol=1e-15)
    assert a.bilinear_served == b.bilinear_served and a.memo_misses == b.memo_misses
    assert a.tiles_computed == b.tiles_computed
