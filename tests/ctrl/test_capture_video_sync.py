"""Video flash-sync on videos written here with OpenCV's VideoWriter, with known sub-frame offsets.

The generator models a rolling shutter exactly: row y of frame i is exposed over
[i + readout * y / H, ... + exposure] (frames), and gets flash light in proportion to its overlap with the
flash's on-intervals. The detector's 50 % crossing lies half an exposure before the true onset, in both videos
alike, so the offset is unbiased; the flash frame index is floor(onset - exposure / 2).
"""
import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from bubblebox_ctrl.video_sync import VideoSyncError, find_flash, read_brightness, synchronize

CLI = [sys.executable, "-m", "bubblebox_ctrl", "sync-videos"]
CODE = [1, 1, 0, 1, 0, 0, 1, 1, 1]  # on/off per frame period


def make_video(path, onsets, *, n=90, fps=30.0, readout=1.0, exposure=0.2, code=CODE, amp=110.0,
               size=(160, 120), seed=0):
    rng = np.random.default_rng(seed)
    w, h = size
    yy, xx = np.mgrid[:h, :w]
    background = 60 + 25 * np.sin(xx / 9.0) * np.cos(yy / 13.0)
    on = [(t0 + j, t0 + j + 1) for t0 in onsets for j, bit in enumerate(code) if bit]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert vw.isOpened()
    row_start = readout * np.arange(h) / h
    for i in range(n):
        a = i + row_start
        b = a + exposure
        lit = np.zeros(h)
        for s, e in on:
            lit += np.clip(np.minimum(b, e) - np.maximum(a, s), 0, None)
        lit /= exposure
        img = background + amp * lit[:, None] + rng.normal(0, 2.0, (h, w))
        vw.write(cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR))
    vw.release()
    return path


def test_rolling_shutter_subframe_offset(tmp_path):
    left = make_video(tmp_path / "L.mp4", [30.4], seed=1)
    right = make_video(tmp_path / "R.mp4", [42.85], seed=2)
    res = synchronize(read_brightness(left), read_brightness(right))
    assert res.subframe_offset == pytest.approx(42.85 - 30.4, abs=0.05)
    assert res.frame_offset == math.floor(42.85 - 0.1) - math.floor(30.4 - 0.1) == 12
    assert res.pair_offset == 12 and res.edges_matched == 2 * 3  # three on-runs: 3 rising + 3 falling edges
    assert res.confidence > 0.8


def test_cli_json_negative_offset_and_extracted_pairs(tmp_path):
    left = make_video(tmp_path / "L.mp4", [50.7], readout=0.8, seed=3)
    right = make_video(tmp_path / "R.mp4", [20.15], readout=0.8, seed=4)
    out = tmp_path / "s"
    r = subprocess.run(CLI + [str(left), str(right), "--out", str(out), "--readout", "0.8", "--every", "7",
                              "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["subframe_offset"] == pytest.approx(20.15 - 50.7, abs=0.05)
    assert doc["frame_offset"] == math.floor(20.15 - 0.1) - math.floor(50.7 - 0.1) == -30
    assert doc["confidence"] > 0.8 and doc["pairs_written"] > 3
    from bubblebox_core.session import open_session
    s = open_session(out)
    assert s.manifest["source"] == "video-sync" and s.state == "complete"
    k = round(20.15 - 50.7)
    # independent truth: the pair's RIGHT image is the RIGHT video's frame i + k, decoded directly by OpenCV
    cap = cv2.VideoCapture(str(right))
    decoded = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        decoded.append(img)
    frames = s.synchronized_frames()
    assert frames and all(i % 7 == frames[0] % 7 for i in frames)
    for i in frames:
        rec = s.frame("cam1", i)
        assert rec.meta["video_frame"] == i + k
        assert np.array_equal(s.read_image("cam1", i), decoded[i + k])
    assert not any(50 <= i <= 60 for i in frames)  # the flash frames themselves are not calibration pairs


def test_no_flash_fails_clearly(tmp_path):
    left = make_video(tmp_path / "L.mp4", [], seed=5)
    right = make_video(tmp_path / "R.mp4", [40.5], seed=6)
    r = subprocess.run(CLI + [str(left), str(right), "--no-extract"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "L.mp4: no sync flash found" in r.stderr


def test_two_ambiguous_flashes_fail_clearly(tmp_path):
    left = make_video(tmp_path / "L.mp4", [15.3, 60.2], n=100, seed=7)
    with pytest.raises(VideoSyncError, match=r"two flashes of similar strength \(frames 1[45]-\d+, frames 60-"):
        find_flash(read_brightness(left))
    right = make_video(tmp_path / "R.mp4", [40.5], n=100, seed=8)
    r = subprocess.run(CLI + [str(left), str(right), "--no-extract", "--json"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1 and "two flashes" in r.stderr
    # choosing the search range resolves it
    r = subprocess.run(CLI + [str(left), str(right), "--no-extract", "--json", "--search-from", "40"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["subframe_offset"] == pytest.approx(40.5 - 60.2, abs=0.05)


def test_different_frame_rates_are_an_input_error(tmp_path):
    left = make_video(tmp_path / "L.mp4", [30.5], fps=30.0, seed=9)
    right = make_video(tmp_path / "R.mp4", [30.5], fps=25.0, seed=10)
    r = subprocess.run(CLI + [str(left), str(right), "--no-extract"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "same frame rate" in r.stderr


def test_firmware_barker_pattern_is_checked(tmp_path):
    """The firmware's default code (Barker-13, 2 video frames per bit via SYNC:HOLD) at a fractional onset."""
    code = [int(c) for c in "1111100110101" for _ in range(2)]
    left = make_video(tmp_path / "L.mp4", [20.6], n=80, code=code, seed=11)
    right = make_video(tmp_path / "R.mp4", [25.35], n=80, code=code, seed=12)
    bl, br = read_brightness(left), read_brightness(right)
    res = synchronize(bl, br, pattern="1111100110101")
    assert res.subframe_offset == pytest.approx(25.35 - 20.6, abs=0.05) and res.confidence > 0.8
    assert res.edges_matched == 8  # runs 11111, 11, 1, 1: four rising and four falling edges
    with pytest.raises(VideoSyncError, match="has 8 on/off edges, the pattern 1101 has 4"):
        synchronize(bl, br, pattern="1101")
