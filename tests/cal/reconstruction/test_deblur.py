"""Blind PSF estimation and deconvolution (paper §3.2, §4.1) on simulator images blurred by KNOWN kernels.

Truth kernels are drawn with OpenCV (cv2.circle / cv2.line on an 8x canvas, area-downsampled), independently of
bubblebox_cal.reconstruction.deblur's own kernel generators; blur is cv2.filter2D; noise is 1.5 DN read noise."""
import cv2
import numpy as np
import pytest

from bubblebox_cal.reconstruction import deblur, detection
from bubblebox_cal.simulation import bubbles as simulator
from bubblebox_cal.simulation.rig_file import load_rig
from psf_truth import truth_disc, truth_line

pytestmark = pytest.mark.xdist_group("deblur")  # one worker renders the shared images once
NOISE_DN = 1.5  # read noise (DN); the estimate tests also run at 1.0 and 2.0


@pytest.fixture(scope="module")
def sharp():
    """Two sharp frames (t = 0 and 0.1 s: different bubble positions) of 8 bubbles, flat-port cam0, cropped to
    rows 250-1000, columns 300-800 (all bubbles inside)."""
    rig = load_rig("bubblebox-flatport").rig("water")
    bs = simulator.random_bubbles(8, seed=2)
    return [simulator.render(rig, "cam0", [simulator.bubble_state(b, t) for b in bs])[250:1000, 300:800]
            .astype(float) for t in (0.0, 0.1)]  # cropped to the bubbles (CPU budget)


def blur(img, k, seed=0, noise=NOISE_DN):
    rng = np.random.default_rng(seed)
    out = cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REPLICATE) + rng.normal(0, noise, img.shape)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def area_errors(img, ref):
    """Per bubble of `ref` (sharp): |area - sharp area| / sharp area of the fixed-threshold detector's silhouette
    (1.0 when the bubble is lost)."""
    def dets(im):
        # one fixed silhouette level for the sharp, blurred and deconvolved images (the pipeline detects
        # deconvolved frames with it: their ringing breaks the adaptive detector's darkest-level estimate)
        ds = [d for d in detection.detect(im, adaptive=False) if not d.touches_edge]
        return np.array([d.centre_px for d in ds]).reshape(-1, 2), np.array([d.area_px for d in ds])
    C0, A0 = dets(ref.astype(np.uint8))
    C, A = dets(img)
    assert len(C0) >= 6
    e = []
    for c, a in zip(C0, A0):
        k = int(np.argmin(np.linalg.norm(C - c, axis=1))) if len(C) else None
        e.append(abs(A[k] - a) / a if k is not None and np.linalg.norm(C[k] - c) < 4 else 1.0)
    return np.array(e)


@pytest.mark.parametrize("r_true, noise", [(3.0, 1.0), (5.0, 2.0)])
def test_defocus_radius_recovered_blind(sharp, r_true, noise):
    fit = deblur.fit_psf(blur(sharp[0], truth_disc(r_true), noise=noise), size=15)
    assert fit.kind == "defocus", fit.summary()
    assert abs(fit.radius_px - r_true) <= 0.75, fit.summary()
    assert fit.kernel.shape == (15, 15) and abs(fit.kernel.sum() - 1) < 1e-12


def test_gaussian_defocus_recognised_blind(sharp):
    """cv2.GaussianBlur sigma 2 px: the Gaussian family wins over the disc, sigma within 0.6 px."""
    img = cv2.GaussianBlur(sharp[0], (0, 0), 2.0) + np.random.default_rng(5).normal(0, NOISE_DN, sharp[0].shape)
    fit = deblur.fit_psf(np.clip(np.rint(img), 0, 255).astype(np.uint8), size=15)
    assert fit.kind == "gaussian", fit.summary()
    assert abs(fit.sigma_px - 2.0) <= 0.6, fit.summary()


@pytest.mark.parametrize("length, angle_deg, noise", [(9.0, 90.0, 1.5), (7.0, 30.0, 2.0)])
def test_motion_length_and_angle_recovered_blind(sharp, length, angle_deg, noise):
    fit = deblur.fit_psf(blur(sharp[0], truth_line(length, np.radians(angle_deg)), noise=noise), size=15)
    assert fit.kind == "motion", fit.summary()
    assert abs(fit.length_px - length) <= 1.5, fit.summary()
    da = (np.degrees(fit.angle_rad) - angle_deg + 90) % 180 - 90
    assert abs(da) <= 5.0, fit.summary()


def test_sharp_image_gives_no_psf(sharp):
    noisy = blur(sharp[0], truth_disc(0.0), noise=NOISE_DN)
    fit = deblur.fit_psf(noisy, size=15)
    assert fit.kind == "none", fit.summary()


@pytest.mark.parametrize("kernel", ["disc4", "motion9"])
def test_hybrid_deconvolution_restores_silhouette_areas(sharp, kernel):
    """Fit once on frame 0 (blind), deconvolve frame 1 (other bubble positions): the detector's silhouette
    areas come back to the sharp ones (mean error down > 2x, worst bubble too)."""
    k = truth_disc(4.0) if kernel == "disc4" else truth_line(9.0, np.pi / 2)
    d = deblur.Deblurrer.fit([blur(sharp[0], k, seed=1)])
    b1 = blur(sharp[1], k, seed=2)
    e_blur = area_errors(b1, sharp[1])
    e_wiener = area_errors(d.apply(b1), sharp[1])
    e_rl = area_errors(deblur.Deblurrer(d.psf_fit, method="richardson-lucy").apply(b1), sharp[1])
    assert e_wiener.mean() < 0.5 * e_blur.mean(), (e_blur, e_wiener)
    assert e_wiener.max() < 0.08 and e_wiener.max() < 0.5 * e_blur.max(), (e_blur, e_wiener)
    assert e_rl.mean() < e_blur.mean(), (e_blur, e_rl)
    assert d.apply(b1).dtype == np.uint8
    if kernel == "disc4":  # 12-bit data in uint16: same restoration in its own grey scale
        deep = d.apply(b1.astype(np.uint16) * 16)
        assert deep.dtype == np.uint16
        u8 = d.apply(b1)
        live = (u8 > 0) & (u8 < 255)     # 8 bits clip the ringing overshoot, 16 bits do not
        assert live.mean() > 0.99 and np.abs(deep.astype(float) / 16 - u8)[live].max() <= 1.0


def _edge_width_10_90(profile, n_plateau=8):
    """10-90 % rise distance (px) of a dark-to-bright profile: levels from the plateaus at both ends,
    crossings nearest the edge (ringing beyond them does not count)."""
    p = np.asarray(profile, float)
    p = (p - np.median(p[:n_plateau])) / (np.median(p[-n_plateau:]) - np.median(p[:n_plateau]))
    e = int(np.argmin(np.abs(p[n_plateau:-n_plateau] - 0.5))) + n_plateau
    i = e
    while p[i] > 0.1:
        i -= 1
    x10 = i + (0.1 - p[i]) / (p[i + 1] - p[i])
    j = e
    while p[j] < 0.9:
        j += 1
    x90 = j - 1 + (0.9 - p[j - 1]) / (p[j] - p[j - 1])
    return float(x90 - x10)


def test_deconvolution_sharpens_edges_of_a_flat_disc():
    """A flat dark disc (radius 40 px, 30 DN on 230 DN), defocus R = 4 px: the 10-90 % edge width along a
    radius shrinks from the blurred value to close to the sharp one (Wiener and Richardson-Lucy)."""
    ss = 8
    c = np.full((256 * ss, 256 * ss), 230, np.uint8)
    cv2.circle(c, (128 * ss, 128 * ss), 40 * ss, 30, -1)
    sharp = cv2.resize(c.astype(float), (256, 256), interpolation=cv2.INTER_AREA)
    b = blur(sharp, truth_disc(4.0), seed=3)
    psf = deblur.estimate_psf(b, size=15, kind="defocus")
    prof = lambda im: np.asarray(im, float)[126:131, 150:190].mean(0)  # across the right edge at x = 168
    w_sharp, w_blur = _edge_width_10_90(prof(sharp)), _edge_width_10_90(prof(b))
    w_wiener = _edge_width_10_90(prof(deblur.deconvolve(b, psf, method="wiener")))
    w_rl = _edge_width_10_90(prof(deblur.deconvolve(b, psf, method="richardson-lucy")))
    assert w_blur > 4.0 and w_sharp < 1.5
    assert w_wiener < 0.5 * w_blur and w_rl < 0.6 * w_blur, (w_sharp, w_blur, w_wiener, w_rl)


def test_static_marker_outside_the_mask_does_not_vote(sharp):
    """Bubbles motion-blurred, a static marker sharp: with the mask on the bubbles the motion PSF is found."""
    img = blur(sharp[0], truth_line(9.0, np.pi / 2)).copy()
    for y in range(50, 750, 90):   # 8 sharp static markers, larger than the bubbles
        cv2.circle(img, (40, y), 17, 30, -1)
    mask = np.zeros(img.shape, np.uint8)
    mask[:, 90:] = 1
    unmasked = deblur.fit_psf(img)
    assert unmasked.kind != "motion" or abs(unmasked.length_px - 9) > 1.5, unmasked.summary()  # markers voted
    fit = deblur.fit_psf(img, mask=mask)
    assert fit.kind == "motion" and abs(fit.length_px - 9) <= 1.5, fit.summary()


def test_bad_input_is_refused_clearly():
    with pytest.raises(deblur.DeblurError, match="no isolated bubble"):
        deblur.fit_psf(np.full((128, 128), 200, np.uint8))
    with pytest.raises(ValueError, match="odd"):
        deblur.disc_psf(2.0, size=16)
    with pytest.raises(ValueError, match="richardson-lucy"):
        deblur.deconvolve(np.zeros((8, 8)), deblur.disc_psf(1.0, 3), method="magic")
