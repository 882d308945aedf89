"""Preprocessing in front of the pipeline's own per-frame reconstruction: both cameras of the flat-port rig,
bubbles rising with 9 px vertical motion blur (cv2.filter2D with an OpenCV-drawn kernel). The Preprocessor
(auto ROI + auto deblur, fitted on frames 0-2) must bring the stereo volumes of frame 3 back to the truth."""
import cv2
import numpy as np
import pytest

from bubblebox_cal.reconstruction import pipeline
from bubblebox_cal.reconstruction.preprocess import Preprocessor
from bubblebox_cal.simulation import bubbles as simulator
from bubblebox_cal.simulation.rig_file import load_rig
from psf_truth import truth_line

pytestmark = pytest.mark.xdist_group("deblur")


def _volume_errors(obs, states, tol_m=0.0015):
    """|V / V_true - 1| of the stereo observations matched to a true bubble (centre within tol_m)."""
    C = np.array([s["centre_m"] for s in states])
    out = {}
    for o in obs:
        if o["monocular"]:
            continue
        d = np.linalg.norm(C - o["centre_m"], axis=1)
        k = int(d.argmin())
        if d[k] < tol_m:
            out[k] = abs(o["volume_m3"] / states[k]["volume_m3"] - 1)
    return out


def test_preprocessor_restores_stereo_volumes_under_motion_blur():
    rig = load_rig("bubblebox-flatport").rig("water")
    bs = simulator.random_bubbles(6, seed=4, frames=4)
    rng = np.random.default_rng(7)
    k = truth_line(9.0, np.pi / 2)
    cams = ("cam0", "cam1")
    sharp = {c: [] for c in cams}
    blurred = {c: [] for c in cams}
    states = [[simulator.bubble_state(b, f / 60) for b in bs] for f in range(4)]
    for f in range(4):
        for c in cams:
            im = simulator.render(rig, c, states[f])
            sharp[c].append(im)
            b = cv2.filter2D(im.astype(float), -1, k, borderType=cv2.BORDER_REPLICATE) + rng.normal(0, 1.5, im.shape)
            blurred[c].append(np.clip(np.rint(b), 0, 255).astype(np.uint8))
    pre = Preprocessor.fit({c: blurred[c][:3] for c in cams}, roi="auto", deblur="auto")
    j = pre.to_json()["cameras"]
    assert all(j[c]["deblurred"] and j[c]["psf"]["kind"] == "motion" for c in cams), j
    e_sharp = _volume_errors(pipeline.reconstruct_frame(rig, {c: sharp[c][3] for c in cams})["bubbles"], states[3])
    e_blur = _volume_errors(pipeline.reconstruct_frame(rig, {c: blurred[c][3] for c in cams})["bubbles"], states[3])
    e_pre = _volume_errors(pipeline.reconstruct_frame(rig, {c: pre.apply(c, blurred[c][3])[0] for c in cams})
                           ["bubbles"], states[3])
    print("sharp", e_sharp, "\nblurred", e_blur, "\npreprocessed", e_pre)
    assert len(e_pre) >= len(e_sharp) - 1 and len(e_pre) >= len(e_blur)
    med = lambda e: float(np.median(list(e.values()))) if e else 1.0
    assert med(e_pre) < 0.5 * med(e_blur), (e_blur, e_pre)
    assert med(e_pre) < med(e_sharp) + 0.03, (e_sharp, e_pre)
