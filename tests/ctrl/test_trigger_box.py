"""The TriggerBox client and the trigger-box CLI against the real firmware in simavr (bbsim, pty)."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from bubblebox_ctrl.trigger.box import DeviceError, TriggerBox, TriggerBoxError, parse_value

pytestmark = pytest.mark.xdist_group("bbsim-client")


def box_for(sim, **kw):
    kw.setdefault("boot_wait", 0.3)
    return TriggerBox(sim.port, **kw)


def test_typed_calls_read_back_what_the_firmware_applied(bbsim):
    sim = bbsim(connect=False)
    with box_for(sim) as box:
        assert box.idn.startswith("BUBBLEBOX,TRIGGER-LED,")
        assert box.set_frequency(90) == pytest.approx(90)
        assert box.set_trigger_width(200e-6) == pytest.approx(200e-6)
        # 100.3 us is rounded to the firmware's 0.5 us ticks and read back as applied
        assert box.set_led(width_s=100.3e-6)["led_width"] == pytest.approx(100.5e-6)
        out = box.set_led(delay_s=-0.5e-3, on=True, max_duty=0.2)
        assert out == {"led_duty": pytest.approx(0.2), "led_delay": pytest.approx(-0.5e-3), "led": True}
        assert box.set_sync_pattern("1011", hold_frames=2) == "1011"
        st = box.status()
        assert st["frequency"] == pytest.approx(90) and st["led"] is True and st["sync_hold"] == 2
        assert st["running"] is False


def test_out_of_range_is_refused_with_the_scpi_code(bbsim):
    sim = bbsim(connect=False)
    with box_for(sim) as box:
        with pytest.raises(DeviceError) as e:
            box.set_frequency(300)
        assert e.value.code == -222
        with pytest.raises(DeviceError) as e:
            box.set_led(width_s=6e-3)  # above the 5 ms hard limit
        assert e.value.code == -222
        assert box.query("TRIG:FREQ") == pytest.approx(120)  # unchanged
        assert box.errors() == []  # the client read its own errors from the queue (DeviceError above)


def test_burst_counts_exactly(bbsim):
    sim = bbsim(connect=False)
    with box_for(sim) as box:
        box.set_frequency(100)
        box.set_burst(25)
        box.start()
        box.wait_complete(timeout=10)
        assert box.count() == 25
        n, t = box.last_frame()
        assert n == 25 and t > 0


def test_reset_mid_session_is_tolerated_and_settings_restored(bbsim):
    sim = bbsim(connect=False)
    with box_for(sim) as box:
        box.set_frequency(60)
        sim.proc.send_signal(signal.SIGUSR1)  # MCU reset (DTR / brown-out): the box forgets unsaved settings
        time.sleep(0.3)
        assert box.query("TRIG:FREQ") == pytest.approx(60)  # banner seen, wanted settings re-applied
        assert box.resets == 1


def test_reconnect_after_the_port_drops(bbsim):
    sim = bbsim(connect=False)
    with box_for(sim, reconnect_timeout=5) as box:
        box.set_frequency(75)
        box.ser.close()  # the USB cable was pulled: the next call finds the port closed and reopens it
        sim.proc.send_signal(signal.SIGUSR1)  # ... and the board rebooted on power-up
        assert box.query("TRIG:FREQ") == pytest.approx(75)


def test_missing_silent_and_foreign_devices_give_clear_errors(tmp_path):
    with pytest.raises(TriggerBoxError, match="cannot open the trigger box at /dev/nonexistent"):
        TriggerBox("/dev/nonexistent-bubblebox", boot_wait=0)
    master, slave = os.openpty()  # a port with nothing behind it
    try:
        with pytest.raises(TriggerBoxError, match="no reply from the trigger box"):
            TriggerBox(os.ttyname(slave), timeout=0.3, boot_wait=0)
    finally:
        os.close(master)
        os.close(slave)
    # loop:// echoes what we send: a device that answers garbage
    with pytest.raises(TriggerBoxError, match="not a Bubble Box trigger box"):
        TriggerBox("loop://", timeout=0.3, boot_wait=0)


def test_parse_value_units():
    assert parse_value("2ms", "time") == pytest.approx(2e-3)
    assert parse_value("100us", "time") == pytest.approx(1e-4)
    assert parse_value("0.1kHz", "frequency") == pytest.approx(100)
    assert parse_value("on", "bool") is True
    with pytest.raises(ValueError):
        parse_value("2 parsecs", "time")


def _ctrl(*args, stdin=None):
    return subprocess.run([sys.executable, "-m", "bubblebox_ctrl", *args], capture_output=True, text=True,
                          input=stdin, timeout=60)


def test_cli_set_status_start_stop_console(bbsim):
    sim = bbsim(connect=False)
    port = ["--port", sim.port, "--boot-wait", "0.2"]
    r = _ctrl("set", *port, "FREQ=50", "LED_WIDTH=2ms", "LED_DELAY=-0.5ms", "--json")
    assert r.returncode == 0, r.stderr
    applied = json.loads(r.stdout)["applied"]
    assert applied["frequency"] == pytest.approx(50) and applied["led_width"] == pytest.approx(2e-3)
    r = _ctrl("set", *port, "FREQ=999")
    assert r.returncode == 1 and "-222" in r.stdout
    r = _ctrl("set", *port, "NOPE=1")
    assert r.returncode == 2 and "NAME=VALUE" in r.stderr
    r = _ctrl("start", *port, "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["ok"]
    r = _ctrl("status", *port, "--json")
    st = json.loads(r.stdout)
    assert st["running"] is True  # a new connection does not reset the simulated box (no DTR on a pty)
    assert _ctrl("stop", *port).returncode == 0
    r = _ctrl("console", *port, stdin="TRIG:FREQ?\nTRIG:FREQ 400\n*IDN?\n")
    lines = r.stdout.strip().splitlines()
    assert r.returncode == 0 and float(lines[0]) == pytest.approx(50)  # the FREQ=50 set above
    assert lines[1].startswith("ERR -222") and lines[2].startswith("BUBBLEBOX,TRIGGER-LED")
    r = _ctrl("status", "--port", "/dev/nonexistent-bubblebox", "--boot-wait", "0")
    assert r.returncode == 2 and "cannot open" in r.stderr


def test_status_reports_errors_queued_by_others_and_exits_1(bbsim):
    sim = bbsim()                                     # a plain pyserial user, as pyvisa would be
    sim.ser.write(b"BOGUS\nTRIG:FREQ 999\n")
    sim.ser.close()
    r = _ctrl("status", "--port", sim.port, "--boot-wait", "0.2", "--json")
    assert r.returncode == 1
    doc = json.loads(r.stdout)
    assert [e["code"] for e in doc["errors"]] == [-113, -222] and doc["errors"][0]["message"].endswith("BOGUS")
    r = _ctrl("status", "--port", sim.port, "--boot-wait", "0.2")
    assert r.returncode == 0 and "error" not in r.stdout      # read and cleared by the first status
