"""ROI from a motion heat map (paper §3.1): simulator bubbles rising past static dark structure (a marker dot and
a dark bar drawn on the back-light) — the ROI must hold every bubble and none of the static structure."""
import cv2
import numpy as np
import pytest

from bubblebox_cal.reconstruction import detection, roi
from bubblebox_cal.simulation import bubbles as simulator
from bubblebox_cal.simulation.rig_file import load_rig
from psf_truth import truth_line

pytestmark = pytest.mark.xdist_group("roi")  # one worker renders the shared sequence once
MARGIN = 16
MARKER = (150, 150, 20)             # static dark dot: centre x, y, radius (px)
BAR = (850, 100, 880, 400)          # static dark bar x0, y0, x1, y1


@pytest.fixture(scope="module")
def seq():
    """12 frames at 60 Hz of 6 bubbles (flat-port cam0, 1.5 DN noise) + static structure; the truth is the
    union of the bubbles' silhouette boxes, detected on the same frames rendered WITHOUT the structure."""
    rig = load_rig("bubblebox-flatport").rig("water")
    bs = simulator.random_bubbles(6, seed=2, frames=12)
    rng = np.random.default_rng(0)
    frames, boxes = [], []
    for f in range(12):
        im = simulator.render(rig, "cam0", [simulator.bubble_state(b, f / 60) for b in bs], noise=1.5, rng=rng)
        for d in detection.detect(im):
            x, y, w, h = cv2.boundingRect(d.contour.astype(np.int32))
            boxes.append((x, y, x + w, y + h))
        cv2.circle(im, MARKER[:2], MARKER[2], 30, -1)
        cv2.rectangle(im, BAR[:2], BAR[2:], 40, -1)
        frames.append(im)
    b = np.array(boxes)
    return frames, (*b[:, :2].min(0), *b[:, 2:].max(0))


def _contains(r, box):
    x, y, w, h = r
    return x <= box[0] and y <= box[1] and x + w >= box[2] and y + h >= box[3]


def _disjoint(r, box):
    x, y, w, h = r
    return x + w <= box[0] or box[2] <= x or y + h <= box[1] or box[3] <= y


@pytest.mark.parametrize("method", ["background", "flow"])
def test_roi_holds_the_bubbles_and_not_the_static_structure(seq, method):
    frames, truth = seq
    heat = roi.motion_heat_map(frames, method=method)
    assert heat.shape == frames[0].shape and heat.min() >= 0 and heat.max() <= 1
    r = roi.roi_from_heat_map(heat, margin_px=MARGIN)
    assert r is not None
    assert _contains(r, truth), (r, truth)
    mx, my, mr = MARKER
    assert _disjoint(r, (mx - mr, my - mr, mx + mr, my + mr)), r
    assert _disjoint(r, BAR), r
    # tight: each side within the margin + 12 px of the bubbles' union box
    x, y, w, h = r
    slack = np.array([truth[0] - x, truth[1] - y, x + w - truth[2], y + h - truth[3]])
    assert np.all(slack <= MARGIN + 12), (r, truth, slack)


def test_background_model_ignores_global_light_flicker(seq):
    frames, truth = seq
    flick = [np.clip(f.astype(int) + (8 if k % 2 else -8), 0, 255).astype(np.uint8) for k, f in enumerate(frames)]
    r = roi.roi_from_heat_map(roi.motion_heat_map(flick, method="background"), margin_px=MARGIN)
    assert _contains(r, truth) and r[2] * r[3] < 0.5 * 1024 * 1024, r
    # 12-bit data in uint16 (x 16), every 2nd frame: same ROI within a few px
    deep = [f.astype(np.uint16) * 16 for f in frames]
    r2 = roi.roi_from_heat_map(roi.motion_heat_map(deep, method="background", stride=2), margin_px=MARGIN)
    assert r2 is not None and np.abs(np.subtract(r2, r)).max() <= 24, (r, r2)


def test_isolated_noise_does_not_grow_the_roi():
    """A heat map with a real moving region plus 300 isolated hot pixels and a 2x2 speck: the ROI is the region's
    box grown by the margin, exactly."""
    rng = np.random.default_rng(1)
    heat = np.zeros((600, 800))
    heat[200:380, 300:420] = rng.uniform(0.1, 0.6, size=(180, 120))
    heat[rng.integers(0, 600, 300), rng.integers(0, 800, 300)] = 1.0
    heat[20:22, 20:22] = 1.0
    assert roi.roi_from_heat_map(heat, margin_px=10) == (290, 190, 140, 200)
    # clipped to the image
    heat2 = np.zeros((600, 800))
    heat2[0:100, 750:800] = 0.5
    assert roi.roi_from_heat_map(heat2, margin_px=10) == (740, 0, 60, 110)


def test_nothing_moving_gives_no_roi(tmp_path):
    rng = np.random.default_rng(2)
    still = np.full((256, 256), 200, np.uint8)
    cv2.circle(still, (128, 128), 30, 20, -1)
    frames = [np.clip(still + rng.normal(0, 1.5, still.shape), 0, 255).astype(np.uint8) for _ in range(8)]
    for m in ("background", "flow"):
        assert roi.roi_from_heat_map(roi.motion_heat_map(frames, method=m)) is None, m
    p = roi.save_heat_map_png(roi.motion_heat_map(frames), None, tmp_path / "still.png", background=frames[0])
    assert cv2.imread(str(p)).shape == (256, 256, 3)


def test_mean_flow_predicts_a_known_shift():
    """A textured blob shifted by (+2, -3) px between frames (np.roll): the first motion prediction recovers it."""
    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (256, 256)), (0, 0), 2.0)
    img = np.full((256, 256), 220.0)
    yy, xx = np.mgrid[:256, :256]
    inside = (xx - 128) ** 2 + (yy - 128) ** 2 < 50 ** 2
    img[inside] = 0.5 * tex[inside]
    a = img.astype(np.uint8)
    b = np.roll(a, (-3, 2), axis=(0, 1))
    v, n = roi.mean_flow(a, b, (40, 40, 180, 180))
    assert n > 1000
    assert np.allclose(v, [2.0, -3.0], atol=0.3), v
    v0, n0 = roi.mean_flow(a, a)
    assert n0 == 0 and np.all(np.isnan(v0))


def test_heat_map_png_is_written_atomically_and_shows_the_roi(seq, tmp_path):
    frames, _ = seq
    heat = roi.motion_heat_map(frames[:6])
    r = roi.roi_from_heat_map(heat)
    p = roi.save_heat_map_png(heat, r, tmp_path / "sub" / "heat.png", background=frames[0], label="cam0")
    img = cv2.imread(str(p))
    assert img.shape == (1024, 1024, 3)
    x, y, w, h = r
    assert np.all(img[y + h // 2, x] == 255) and np.all(img[y + h // 2, x + w - 1] == 255)  # white frame
    assert not np.all(img[y + h // 2, x + w // 2] == 255)
    assert [q.name for q in p.parent.iterdir()] == ["heat.png"]  # no temp file left


def test_roi_border_touch():
    r = (100, 100, 200, 200)
    assert roi.touches_roi_border((100, 150, 10, 10), r)          # on the left edge
    assert roi.touches_roi_border((150, 285, 10, 15), r)          # reaches the bottom edge
    assert not roi.touches_roi_border((150, 150, 20, 20), r)
    assert roi.touches_roi_border((50, 150, 20, 20), r)           # outside


def test_bad_input():
    with pytest.raises(ValueError, match="method"):
        roi.motion_heat_map([np.zeros((8, 8), np.uint8)] * 3, method="magic")
    with pytest.raises(ValueError, match="no frames"):
        roi.motion_heat_map([])
    with pytest.raises(ValueError, match="16x8 in a sequence of 8x8"):
        roi.motion_heat_map([np.zeros((8, 8), np.uint8), np.zeros((8, 16), np.uint8), np.zeros((8, 8), np.uint8)])


# ---------------------------------------------------------------- the pipeline's interface: Preprocessor

def roi_only(img, r):
    x, y, w, h = r
    out = np.full_like(img, int(np.median(img)))
    out[y:y + h, x:x + w] = img[y:y + h, x:x + w]
    return out


def test_preprocessor_roi_and_hybrid_deblur(seq, tmp_path):
    """cam0 sharp, cam1 the same frames with vertical motion blur (9 px): deblur='auto' leaves cam0 alone and
    deconvolves cam1; outside the ROI is back-light (the static marker is gone); areas come back."""
    import json

    from bubblebox_cal.reconstruction.preprocess import Preprocessor

    frames, truth = seq
    k = truth_line(9.0, np.pi / 2)
    blurred = [cv2.filter2D(f, -1, k, borderType=cv2.BORDER_REPLICATE) for f in frames]
    pre = Preprocessor.fit({"cam0": frames, "cam1": blurred}, roi="auto", deblur="auto")
    j = json.loads(json.dumps(pre.to_json()))
    assert not j["cameras"]["cam0"]["deblurred"] and j["cameras"]["cam0"]["psf"]["kind"] == "none"
    assert j["cameras"]["cam1"]["deblurred"] and j["cameras"]["cam1"]["psf"]["kind"] == "motion"
    assert abs(j["cameras"]["cam1"]["psf"]["length_px"] - 9) <= 1.5
    assert abs(j["cameras"]["cam1"]["psf"]["angle_deg"] - 90) <= 5
    for cam in ("cam0", "cam1"):
        r = tuple(j["cameras"][cam]["roi_xywh"])
        assert _contains(r, truth) and _disjoint(r, BAR), (cam, r)

    f = 7
    out0, r0 = pre.apply("cam0", frames[f])
    assert out0.dtype == np.uint8 and out0.shape == frames[f].shape
    x, y, w, h = r0
    assert np.array_equal(out0[y:y + h, x:x + w], frames[f][y:y + h, x:x + w])     # not deconvolved
    outside = np.ones(out0.shape, bool)
    outside[y:y + h, x:x + w] = False
    assert np.ptp(out0[outside]) == 0                                              # back-light only
    mx, my, _ = MARKER
    assert out0[my, mx] == out0[0, 0] and frames[f][my, mx] < 60                   # static marker removed

    def areas(img):
        return sorted(d.area_px for d in detection.detect(img) if not d.touches_edge)
    a_sharp = np.array(areas(out0))             # the bubbles only (structure masked out)
    out1, r1 = pre.apply("cam1", blurred[f])
    assert r1 == pre.roi("cam1")
    a_blur, a_deb = areas(roi_only(blurred[f], r1)), np.array(areas(out1))
    assert len(a_deb) == len(a_sharp)
    assert len(a_blur) != len(a_sharp) or np.abs(np.array(a_blur) / a_sharp - 1).mean() > \
        2 * np.abs(a_deb / a_sharp - 1).mean(), (a_sharp, a_blur, a_deb)

    # the document carries the fit: a Preprocessor rebuilt from it gives the same frames (+-1 DN: rounding)
    again = Preprocessor.from_json(j)
    o0, q0 = again.apply("cam0", frames[f])
    o1, q1 = again.apply("cam1", blurred[f])
    assert q0 == r0 and q1 == r1 and np.array_equal(o0, out0)
    assert np.abs(o1.astype(int) - out1.astype(int)).max() <= 1
    with pytest.raises(ValueError, match="bubblebox-preprocessing"):
        Preprocessor.from_json({"cameras": {}})

    names = sorted(p.name for p in pre.save_pngs(tmp_path))
    assert names == ["psf_cam0.png", "psf_cam1.png", "roi_heat.png", "roi_heat_cam0.png", "roi_heat_cam1.png"]
    assert cv2.imread(str(tmp_path / "roi_heat.png")).shape == (512, 1024, 3)
    assert cv2.imread(str(tmp_path / "roi_heat_cam1.png")).shape == (1024, 1024, 3)
    # a detection the ROI cut is identifiable
    assert pre.touches_roi_border("cam0", (x, y + 50, 20, 20))
    assert not pre.touches_roi_border("cam0", (x + 40, y + 50, 20, 20))


def test_preprocessor_given_and_no_roi(seq):
    from bubblebox_cal.reconstruction.preprocess import Preprocessor

    frames, _ = seq
    pre = Preprocessor.fit({"cam0": frames[:2]}, roi=None)
    out, r = pre.apply("cam0", frames[3])
    assert r == (0, 0, 1024, 1024) and np.array_equal(out, frames[3])
    pre = Preprocessor.fit({"cam0": frames[:2]}, roi={"cam0": (300, 200, 400, 700)})
    out, r = pre.apply("cam0", frames[3])
    assert r == (300, 200, 400, 700) and np.array_equal(out[200:900, 300:700], frames[3][200:900, 300:700])
    with pytest.raises(ValueError, match="not inside its 1024x1024 image"):
        Preprocessor.fit({"cam0": frames[:2]}, roi={"cam0": (900, 0, 200, 10)})
    with pytest.raises(ValueError, match="at least 3"):
        Preprocessor.fit({"cam0": frames[:2]}, roi="auto")
    with pytest.raises(ValueError, match="fitted on 1024x1024"):
        pre.apply("cam0", frames[0][:512])
    with pytest.raises(KeyError, match="cam1"):
        pre.apply("cam1", frames[0])
    still = [frames[0]] * 4
    pre = Preprocessor.fit({"cam0": still}, roi="auto")
    assert pre.roi("cam0") == (0, 0, 1024, 1024)
    assert "no motion" in pre.to_json()["cameras"]["cam0"]["notes"][0]
    empty = [np.full((1024, 1024), 230, np.uint8)] * 3
    pre = Preprocessor.fit({"cam0": empty}, roi=None, deblur="auto")
    assert not pre.deblurs("cam0") and "no deblurring" in pre.to_json()["cameras"]["cam0"]["notes"][0]
    from bubblebox_cal.reconstruction.deblur import DeblurError
    with pytest.raises(DeblurError, match="camera cam0: deblur=True"):
        Preprocessor.fit({"cam0": empty}, roi=None, deblur=True)


def test_preprocessing_imports_only_numpy_scipy_opencv():
    """The box installs the reconstruction package alone: no calibration code, no virtual tank, no plotting."""
    import subprocess
    import sys
    code = ("import sys; before = set(sys.modules); import bubblebox_cal.reconstruction.preprocess as p; "
            "p.Preprocessor; new = {m.split('.')[0] for m in set(sys.modules) - before}; "
            "bad = sorted(m for m in set(sys.modules) - before if m.startswith(('bubblebox_cal.calibration', "
            "'bubblebox_cal.simulation', 'bubblebox_cal.calibration.intrinsics', 'matplotlib', 'skimage'))); "
            "third = sorted(new & {'matplotlib', 'skimage', 'PIL', 'mrcal', 'torch', 'sklearn'}); "
            "print(bad, third); sys.exit(1 if bad or third or not {'numpy', 'scipy', 'cv2'} <= new else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
