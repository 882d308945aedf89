"""Synchronized capture from two real fake GigE cameras: pairing, wrap, packet loss, crashes, CLI."""
# Software-triggered runs use 12 Hz: the Aravis fake polls for software triggers about 25 times a second, so at
# 25 Hz a busy machine makes it miss triggers (a real loss the capture rightly reports, but not what these test).
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bubblebox_core.session import open_session

pytestmark = [pytest.mark.xdist_group("fakecam"), pytest.mark.cameras]

CLI = [sys.executable, "-m", "bubblebox_ctrl"]


def _capture(out, *extra, frames=20, roi="0,0,160,120"):
    cmd = CLI + ["capture", "--cameras", "A,127.0.0.3", "--frames", str(frames), "--out", str(out),
                 "--exposure", "10ms", "--gain", "0", "--roi", roi, "--json", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def _pattern_id(img):
    """Frame id encoded by the fake's image (pixel (x, y) = (x + y + id) % 255 at gain 0, 10 ms), mod 255."""
    h, w = img.shape
    y, x = np.mgrid[:h, :w]
    fid = int(img[0, 0])
    assert np.array_equal(img, ((x + y + fid) % 255).astype(np.uint8)), "image is not the fake's ramp"
    return fid


def test_software_trigger_pairs_across_the_frame_id_wrap(fake_cameras, tmp_path):
    r = _capture(tmp_path / "s", "--trigger", "software", "--rate", "12", frames=150)
    assert r.returncode == 0, r.stderr + r.stdout
    rep = json.loads(r.stdout)
    assert rep["ok"] and rep["complete_sets"] == 150 and rep["incomplete_sets"] == []
    s = open_session(tmp_path / "s")
    assert s.state == "complete" and s.synchronized_frames() == list(range(150))
    for cam in ("cam0", "cam1"):
        recs = s.frames(cam)
        raw = [r.meta["frame_id"] for r in recs]
        assert max(raw) > 65500 and min(raw) < 200, "the capture must cross the 16-bit GVSP id wrap"
        # independent truth: the id the fake painted into each image advances by one per trigger (mod 255)
        painted = [_pattern_id(s.read_image(cam, r.frame)) for r in recs]
        assert all((painted[k] - painted[0]) % 255 == k % 255 for k in range(150))
        assert all(r.meta["trigger_count"] == r.frame for r in recs)
        assert recs[0].meta["exposure_s"] == pytest.approx(0.010)
    # set k of both cameras was exposed before set k+1 of either (the fakes share the host clock): a pairing
    # shifted by one frame would break this ordering
    ts = np.array([[s.frame(c, k).meta["timestamp_s"] for c in ("cam0", "cam1")] for k in range(150)])
    assert np.all(ts.max(axis=1)[:-1] < ts.min(axis=1)[1:])
    assert s.manifest["meta"]["applied"]["cam1"]["roi"] == [0, 0, 160, 120]


@pytest.mark.gvsp_lost({"B": 10})
def test_packet_loss_is_reported_and_counted(fake_cameras, tmp_path):
    r = _capture(tmp_path / "s", "--trigger", "software", "--rate", "12", frames=40, roi="0,0,256,128")
    rep = json.loads(r.stdout)
    clean, lossy = rep["cameras"]["cam0"], rep["cameras"]["cam1"]
    assert clean["packets"]["n_missing_packets"] == 0 and clean["failed_frames"] == []
    assert lossy["packets"]["n_missing_packets"] > 0 and lossy["packets"]["n_resend_requests"] > 0
    # the fake drops 1 % of packets: ~27 packets/frame -> P(frame fails) ~ 24 %; binomial bounds over 40
    failed = [f["frame"] for f in lossy["failed_frames"]]
    assert 1 <= len(failed) <= 25
    lost = clean["packets"]["n_received_packets"] - lossy["packets"]["n_received_packets"]
    assert 1 <= lost <= 40  # expected ~11 of ~1080
    # every trigger is accounted for: written, failed (with its frame number) or missing; failed never written
    s = open_session(tmp_path / "s")
    written = {x.frame for x in s.frames("cam1")}
    assert written.isdisjoint(failed)
    assert written | set(failed) | set(lossy["missing_frames"]) == set(range(40))
    assert sorted(set(range(40)) - written) == rep["incomplete_sets"]
    assert r.returncode == 1 and rep["ok"] is False  # incomplete sets are a failed check, not silence


def test_camera_killed_mid_capture_leaves_a_readable_session(fake_cameras, tmp_path):
    out = tmp_path / "s"
    p = subprocess.Popen(CLI + ["capture", "--cameras", "A,B", "--trigger", "software", "--rate", "12",
                                "--frames", "1000", "--out", str(out), "--roi", "0,0,160,120", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_lines(out / "cam1" / "frames.jsonl", 10, p)
    fake_cameras["B"].kill()
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 1, stderr
    rep = json.loads(stdout)
    assert "Aravis-Fake-B" in rep["error"] and "stopped" in rep["error"]
    s = open_session(out)
    assert s.state == "aborted" and "Aravis-Fake-B" in s.manifest["error"]
    n = len(s.frames("cam1"))
    assert n >= 10 and s.synchronized_frames()[:n] == list(range(n))
    for cam in s.cameras:
        for rec in s.frames(cam):
            assert s.read_image(cam, rec.frame).shape == (120, 160)


def test_capture_process_killed_keeps_every_reported_frame(fake_cameras, tmp_path):
    out = tmp_path / "s"
    p = subprocess.Popen(CLI + ["capture", "--cameras", "A,B", "--trigger", "software", "--rate", "12",
                                "--frames", "1000", "--out", str(out), "--exposure", "10ms", "--gain", "0",
                                "--roi", "0,0,160,120"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_lines(out / "cam0" / "frames.jsonl", 15, p)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(10)
    s = open_session(out)
    assert s.state == "recording"  # the manifest says it never finished
    for cam in s.cameras:
        recs = s.frames(cam)
        assert len(recs) >= 10 and s.manifest["frames_written"][cam] <= len(recs)
        for rec in recs:
            _pattern_id(s.read_image(cam, rec.frame))  # complete, uncorrupted images


def test_free_run_pairs_by_timestamp(fake_cameras, tmp_path):
    """Free-running fakes (shared host clock): sets are paired by timestamp, never by arrival order.

    A loaded machine can make a fake camera skip a frame; that must show up as a missing frame with its
    number, explained by a timestamp step of 2 periods over a frame-id step of 1, never as a shifted pairing.
    """
    r = _capture(tmp_path / "s", "--trigger", "free-run", "--rate", "10", frames=15)
    rep = json.loads(r.stdout)
    assert r.returncode == (0 if rep["complete_sets"] == 15 else 1), r.stderr
    s = open_session(tmp_path / "s")
    sets = s.synchronized_frames()
    assert len(sets) >= 10 and sets == sorted(set(range(15)) - set(rep["incomplete_sets"])), rep
    ts = np.array([[s.frame(c, k).meta["timestamp_s"] for c in ("cam0", "cam1")] for k in sets])
    assert np.all(np.abs(ts[:, 0] - ts[:, 1]) < 0.05), ts      # same set = same instant (shared clock)
    # set k lies k periods after set 0 (within half a period: the fakes' timestamps jitter on a busy machine)
    assert np.all(np.abs((ts - ts[0, 0]) / 0.1 - (np.array(sets) - sets[0])[:, None]) < 0.5), ts
    for cam, c in rep["cameras"].items():
        for k in c["missing_frames"]:
            assert c["stream"]["n_missing_frames"] > 0 or any(
                g["after_frame"] < k < g["after_frame"] + g["index_step"] for g in c["id_gaps"]), (cam, c)


def test_board_feedback_is_printed_per_frame(fake_cameras, tmp_path):
    r = _capture(tmp_path / "s", "--trigger", "software", "--rate", "12", "--target", "checkerboard:9x6:0.025",
                 frames=6)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("frame ")]
    assert len(lines) >= 3  # feedback may skip sets when it falls behind, never blocks the capture
    assert all("cam0: no board" in ln and "coverage" in ln for ln in lines)  # the fake's ramp has no board
    assert json.loads(r.stdout)["board"]["found"] == {"cam0": 0, "cam1": 0}


def test_cli_errors_exit_2(fake_cameras, tmp_path):
    r = subprocess.run(CLI + ["capture", "--cameras", "A,NOPE", "--frames", "2", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "'NOPE' not found" in r.stderr
    r = subprocess.run(CLI + ["capture", "--cameras", "A,B", "--trigger", "loop://", "--frames", "2",
                              "--out", str(tmp_path / "y")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "trigger" in r.stderr.lower(), r.stderr
    r = subprocess.run(CLI + ["capture", "--cameras", "A,B", "--trigger", "softwar", "--frames", "2",
                              "--out", str(tmp_path / "w")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "use 'software', 'free-run'" in r.stderr
    r = subprocess.run(CLI + ["capture", "--cameras", "A,B", "--exposure", "fast", "--frames", "2",
                              "--out", str(tmp_path / "z")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--exposure 'fast'" in r.stderr
    r = subprocess.run(CLI + ["cameras", "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    assert {c["serial"] for c in json.loads(r.stdout)["cameras"]} >= {"A", "B"}


def _wait_lines(path, n, proc, timeout=60):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"capture exited early: {proc.returncode} {proc.stderr.read() if proc.stderr else ''}")
        if path.exists() and path.read_text().count("\n") >= n:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {n} lines")
