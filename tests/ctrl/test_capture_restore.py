"""`capture` puts back what it changed: each camera's trigger settings and the trigger box's train settings, after
a normal end, an error and Ctrl-C. Truth: arv-tool-0.8 reads the cameras, a fresh client reads the box."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from bubblebox_ctrl.cameras.fake import ADDRESSES
from bubblebox_ctrl.trigger.box import TriggerBox
from rfc2217_server import Rfc2217Server

pytestmark = [pytest.mark.xdist_group("fakecam"), pytest.mark.cameras]

CLI = [sys.executable, "-m", "bubblebox_ctrl"]
FEATURES = ("TriggerSelector", "TriggerMode", "TriggerSource", "TriggerActivation")


def arv(serial: str, *assign: str) -> dict:
    """Read (or set, with 'Feature=value') camera features through arv-tool, independent of our code."""
    r = subprocess.run(["arv-tool-0.8", "-a", ADDRESSES[serial], "control", *(assign or FEATURES)],
                       capture_output=True, text=True, timeout=20, check=True)
    return dict(line.split(" = ", 1) for line in r.stdout.splitlines() if " = " in line)


def capture(out, *extra, frames=10):
    return [*CLI, "capture", "--cameras", "A,B", "--frames", str(frames), "--out", str(out), "--exposure", "10ms",
            "--roi", "0,0,160,120", "--json", *extra]


def test_software_capture_restores_camera_triggers(fake_cameras, tmp_path):
    arv("B", "TriggerSource=Line0", "TriggerMode=Off")
    before = {s: arv(s) for s in ("A", "B")}
    r = subprocess.run(capture(tmp_path / "s", "--trigger", "software", "--rate", "12"), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["restore_problems"] == []
    assert json.loads((tmp_path / "s" / "session.json").read_text())  # the capture itself happened
    after = {s: arv(s) for s in ("A", "B")}
    assert after == before and after["A"]["TriggerMode"] == "Off"   # not left in TriggerMode On / Software


def test_ctrl_c_restores_camera_triggers(fake_cameras, tmp_path):
    before = {s: arv(s) for s in ("A", "B")}
    p = subprocess.Popen(capture(tmp_path / "s", "--trigger", "software", "--rate", "12", frames=2000),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while arv("A")["TriggerMode"] != "On":        # the capture has configured the cameras
        assert time.monotonic() < deadline and p.poll() is None
        time.sleep(0.2)
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert "Traceback" not in err
    assert {s: arv(s) for s in ("A", "B")} == before


def test_hardware_capture_error_restores_cameras_and_the_box_through_rfc2217(fake_cameras, bbsim, tmp_path):
    """The fake cameras have no Line0 wired to the box: no frame comes, the capture fails (exit 1) after
    --frame-timeout, and still puts everything back."""
    sim = bbsim(connect=False)
    with TriggerBox(sim.port, boot_wait=0.3) as box:
        box.apply({"TRIG:FREQ": 90, "TRIG:BURS": 7})
    before = {s: arv(s) for s in ("A", "B")}
    with Rfc2217Server(sim.port) as srv:
        r = subprocess.run(capture(tmp_path / "s", "--trigger", srv.url, "--rate", "30", "--frame-timeout", "3"),
                           capture_output=True, text=True, timeout=120)
    assert "Traceback" not in r.stderr
    rep = json.loads(r.stdout)
    assert r.returncode == 1 and "delivered no frame within 3 s" in rep["error"], rep["error"]
    assert "frame -1" not in rep["error"]
    assert rep["restore_problems"] == []
    assert {s: arv(s) for s in ("A", "B")} == before
    with TriggerBox(sim.port, boot_wait=0.3) as box:
        assert box.query("TRIG:FREQ") == 90 and box.query("TRIG:BURS") == 7 and not box.running()
        assert box.count() > 0                                  # the capture did run the box's train


@pytest.mark.parametrize("event", ["kill", "reset"])
def test_box_killed_or_reset_during_a_hardware_capture(fake_cameras, bbsim, tmp_path, event):
    """The box dies or resets while the capture waits for frames: exit 1, the report says what happened to the
    box, the cameras are put back; after a reset the box is idle with its old train settings."""
    sim = bbsim(connect=False)
    with TriggerBox(sim.port, boot_wait=0.3) as box:
        box.apply({"TRIG:FREQ": 90, "TRIG:BURS": 7})
    before = {s: arv(s) for s in ("A", "B")}
    p = subprocess.Popen(capture(tmp_path / "s", "--trigger", sim.port, "--rate", "30", "--frame-timeout", "6"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while len(sim.edges_so_far().cycle) == 0:          # the capture has started the box's train
        assert time.monotonic() < deadline and p.poll() is None
    time.sleep(1.0)
    if event == "kill":
        sim.kill()
    else:
        sim.proc.send_signal(signal.SIGUSR1)
    out, err = p.communicate(timeout=120)
    assert "Traceback" not in err
    rep = json.loads(out)
    assert p.returncode == 1 and rep["error"]
    assert {s: arv(s) for s in ("A", "B")} == before
    problems = " ".join(rep["restore_problems"])
    if event == "kill":
        assert "trigger box: could not stop it" in problems and "lost the trigger box" in problems
        assert "trigger box" in err
    else:
        assert "reset (power-on)" in problems
        with TriggerBox(sim.port, boot_wait=0.3) as box:
            assert box.query("TRIG:FREQ") == 90 and box.query("TRIG:BURS") == 7 and not box.running()
