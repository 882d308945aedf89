"""Kills and resets of the box at random moments while bubblebox-ctrl talks to it (firmware in simavr).

A kill (the box is gone) must end in exit 2 with a message and no traceback. A reset (DTR, brown-out) during a
set sequence must be detected and the whole set re-applied: afterwards the box holds every value asked for,
unless the reset came after the client's last line, which the box itself shows: its PON bit is still set (every
client line reads and clears it)."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import serial

from bubblebox_ctrl.trigger import protocol as P
from bubblebox_ctrl.trigger.box import TriggerBox

pytestmark = pytest.mark.firmware

CLI = [sys.executable, "-m", "bubblebox_ctrl"]
WANT = {"FREQ": ("60", 60.0), "LED_WIDTH": ("2ms", 0.002), "DUTY": ("0.3", 0.3), "BURST": ("25", 25),
        "PATTERN": ("1011", "1011"), "HOLD": ("2", 2), "LED_DELAY": ("-0.5ms", -0.0005), "WIDTH": ("1ms", 0.001)}
DELAYS = np.random.default_rng(17).uniform(0.15, 0.6, 10)    # the CLI runs ~0.5 s, most of it start-up


def _port(sim):
    return ["--port", sim.port, "--boot-wait", "0.3", "--timeout", "0.5", "--reconnect-timeout", "1"]


def _read_box(sim) -> tuple[dict, bool]:
    """The box's settings (names as in WANT) and whether PON is still set, read with plain pyserial."""
    ser = serial.Serial(sim.port, P.BAUD, timeout=2)
    try:
        time.sleep(0.1)
        ser.reset_input_buffer()
        ser.write(b"\n*ESR?\n")
        pon = bool(int(ser.readline()) & P.ESR["PON"])
        out = {}
        for name in WANT:
            header = P.SETTINGS[P.ALIASES[name]]
            ser.write(f"{header}?\n".encode())
            text = ser.readline().decode().strip()
            out[name] = text if P.COMMANDS[header].type == "bits" else float(text)
        return out, pon
    finally:
        ser.close()


@pytest.mark.parametrize("command", ["set", "start", "status"])
@pytest.mark.parametrize("delay", DELAYS[:5])
def test_kill_at_a_random_moment_is_a_clean_exit_2(bbsim, delay, command):
    sim = bbsim(connect=False)
    extra = [f"{k}={v}" for k, (v, _) in WANT.items()] if command == "set" else []
    p = subprocess.Popen(CLI + [command, *_port(sim), *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(delay)
    sim.kill()
    out, err = p.communicate(timeout=60)
    assert "Traceback" not in err
    if p.returncode == 0:                     # finished before the kill
        return
    assert p.returncode == 2, (p.returncode, err)
    assert "trigger box" in err and sim.port in err


@pytest.mark.parametrize("delay", DELAYS)
def test_reset_during_a_set_sequence_is_detected_and_the_whole_set_reapplied(bbsim, delay):
    sim = bbsim(connect=False)
    p = subprocess.Popen(CLI + ["set", *_port(sim), "--json", *(f"{k}={v}" for k, (v, _) in WANT.items())],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(delay)
    running = p.poll() is None
    sim.proc.send_signal(signal.SIGUSR1)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    doc = json.loads(out)
    state, pon = _read_box(sim)
    if pon:                                   # the reset came after the client's last line: nothing to see
        assert state["FREQ"] == 120.0
        return
    assert running
    assert state == {k: v for k, (_, v) in WANT.items()}
    assert doc["applied"] == {P.ALIASES[k]: v for k, v in state.items()}     # as the client reported it
    if doc["resets"]:
        assert "reset" in err and "re-applying" in err


def test_reset_between_set_and_read_back_in_the_python_client(bbsim):
    """The client sees PON on its next line, says so, and re-applies what it was asked before."""
    sim = bbsim(connect=False)
    with TriggerBox(sim.port, boot_wait=0.3) as box:
        box.apply({"frequency": 50, "led_duty": 0.3})
        sim.proc.send_signal(signal.SIGUSR1)
        time.sleep(0.2)
        assert box.set("led_width", 3e-3) == pytest.approx(3e-3)
        assert box.resets == 1 and any("reset" in n for n in box.notes)
        assert box.query("TRIG:FREQ") == 50 and box.query("LED:DUTY") == 0.3
        assert box.power_on and box.power_on.startswith("Power on;reset=")


def test_set_with_several_values_is_all_or_none(bbsim):
    sim = bbsim(connect=False)
    port = _port(sim)
    r = subprocess.run(CLI + ["set", *port, "FREQ=60", "DUTY=0.9", "--json"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1
    doc = json.loads(r.stdout)
    assert doc["applied"] == {} and doc["refused"]["led_duty"]["code"] == -222 and doc["unrestored"] == {}
    r = subprocess.run(CLI + ["set", *port, "FREQ=60", "DUTY=0.9"], capture_output=True, text=True, timeout=60)
    assert "led_duty" in r.stdout and "nothing was changed" in r.stdout
    state, _ = _read_box(sim)
    assert state["FREQ"] == 120 and state["DUTY"] == 0.25
    # an order the firmware refuses (-221) is found by retrying: 150 Hz needs the wider duty first
    r = subprocess.run(CLI + ["set", *port, "LED_WIDTH=2ms", "FREQ=150", "DUTY=0.31", "--json"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    state, _ = _read_box(sim)
    assert state["FREQ"] == 150 and state["DUTY"] == 0.31 and state["LED_WIDTH"] == 0.002


@pytest.mark.parametrize("delay", np.linspace(0.12, 0.36, 9))
def test_reset_during_start_is_said_and_the_box_runs(bbsim, delay):
    sim = bbsim(connect=False)
    port = _port(sim)
    assert subprocess.run(CLI + ["set", *port, "FREQ=50"], capture_output=True, timeout=60).returncode == 0
    p = subprocess.Popen(CLI + ["start", *port, "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    time.sleep(delay)
    sim.proc.send_signal(signal.SIGUSR1)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0 and "Traceback" not in err, err
    doc = json.loads(out)
    ser = serial.Serial(sim.port, P.BAUD, timeout=2)
    try:
        time.sleep(0.1)
        ser.reset_input_buffer()
        ser.write(b"\n*ESR?;:TRIG:STAT?;FREQ?\n")
        esr, running, freq = ser.readline().decode().strip().split(";")
    finally:
        ser.close()
    if int(esr) & P.ESR["PON"]:                # the reset came after the client's last line: idle again
        assert running == "0"
        return
    assert running == "1"                      # started, also when the reset came in between
    if doc["resets"]:                          # said, and the unsaved FREQ=50 of an earlier run is gone
        assert "reset" in err and float(freq) == 120
    else:
        assert float(freq) in (50, 120)        # 120: the reset came before this client connected


def test_reset_just_before_start_restarts_with_the_wanted_settings(bbsim):
    """PON in the response to TRIG:STAR: the train runs on defaults; the client stops it, re-applies and
    starts again, and says so."""
    sim = bbsim(connect=False)
    with TriggerBox(sim.port, boot_wait=0.3) as box:
        box.apply({"frequency": 50, "burst": 0})
        sim.proc.send_signal(signal.SIGUSR1)
        time.sleep(0.2)
        box.start()
        assert box.resets == 1 and any("reset" in n and "TRIG:STAR" in n for n in box.notes)
        assert box.running() and box.query("TRIG:FREQ") == 50
        t0, n0 = box.time(), box.count()
        time.sleep(1.0)
        rate = (box.count() - n0) / (box.time() - t0)
        assert rate == pytest.approx(50, abs=2)                  # the box really runs at the wanted rate
        box.stop()


def test_resets_at_random_moments_during_apply(bbsim):
    """Resets at random moments of a client's setting sequences: afterwards (its next line sees any late PON)
    the box holds every value asked for, and each reset the client saw is in its notes."""
    import threading

    sim = bbsim(connect=False)
    rng = np.random.default_rng(3)
    with TriggerBox(sim.port, boot_wait=0.3, timeout=0.5) as box:
        for _ in range(12):
            want = {"TRIG:FREQ": float(rng.choice([30, 60, 90])), "TRIG:BURS": int(rng.integers(1, 100)),
                    "LED:WIDT": float(rng.choice([1e-3, 2e-3])), "SYNC:HOLD": int(rng.integers(1, 5))}
            t = threading.Timer(rng.uniform(0, 0.06), lambda: sim.proc.send_signal(signal.SIGUSR1))
            t.start()
            box.apply(want)
            t.join()
            for h, v in want.items():
                assert box.query(h) == pytest.approx(v), h
        assert box.resets == 12 and len([n for n in box.notes if "reset" in n]) == 12   # every one seen
