"""Garbage on the serial line never hangs or resets the firmware; it is answered with errors and the firmware
obeys afterwards. Triggering runs throughout, and its edges prove nothing was disturbed."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytestmark = pytest.mark.firmware


class Reader(threading.Thread):
    """Collects every line the firmware sends while we write garbage."""

    def __init__(self, ser):
        super().__init__(daemon=True)
        self.ser, self.lines, self.stop_flag, self.buf = ser, [], False, b""

    def run(self):
        while not self.stop_flag:
            chunk = self.ser.read(4096)
            if chunk:
                self.buf += chunk
                *done, self.buf = self.buf.split(b"\n")
                self.lines += [d.decode("ascii", "replace") for d in done]

    def quiet(self, quiet=0.4):
        """Wait until the firmware has sent nothing for `quiet` seconds (it consumed all input)."""
        n = -1
        while n != len(self.lines):
            n = len(self.lines)
            time.sleep(quiet)

    def wait_for(self, prefix, start=0, timeout=10.0):
        t_end = time.monotonic() + timeout
        while not any(ln.startswith(prefix) for ln in self.lines[start:]):
            assert time.monotonic() < t_end, f"no {prefix!r} line"
            time.sleep(0.05)

    def finish(self, quiet=0.4):
        self.quiet(quiet)
        self.stop_flag = True
        self.join()
        return self.lines


def test_garbage_never_hangs_or_resets_and_is_answered_with_errors(bbsim):
    sim = bbsim()
    sim.ok("LED:STAT ON")
    sim.ok("TRIG:STAR")
    count0 = int(sim.query("TRIG:COUN?"))
    t0 = sim.sim_time()
    sim.ser.timeout = 0.05
    reader = Reader(sim.ser)
    reader.start()
    rng = np.random.default_rng(5)
    w = sim.ser.write
    # random bytes, including NUL, CR/LF and bytes >= 0x80
    for _ in range(6):
        w(rng.integers(0, 256, 400, dtype=np.uint8).tobytes())
        time.sleep(0.05)
    w(b"\n")
    # a 10 kB line
    reader.quiet()
    n0 = len(reader.lines)
    w(b"TRIG:FREQ " + b"9" * 10240 + b"\n")
    reader.wait_for("ERR -363,", n0)
    assert len(reader.lines) == n0 + 1                             # exactly one reply for it
    # half lines: completed later, and one abandoned then flushed by a bare LF
    w(b"TRIG:FR")
    time.sleep(0.2)
    w(b"EQ?\n")
    w(b"LED:WIDT 1")
    time.sleep(0.2)
    w(b"\n")
    # a flood: 14 kB of commands back to back, far more than the firmware can answer at 115200 baud
    n_before_flood = len(reader.lines)
    w(b"*IDN?\nBOGUS\nTRIG:FREQ?\n" * 600)
    lines = reader.finish()
    sim.ser.timeout = 2.0
    assert not any("!BOOT" in ln for ln in lines), "the firmware reset"
    errs = [ln for ln in lines if ln.startswith("ERR ")]
    assert len(errs) > 10
    assert any(ln.startswith("ERR -363,") for ln in lines)         # the 10 kB line
    assert "120" in lines                                          # the half line, completed
    # the flood outruns the replies (no flow control on a real UART either): input is lost and reported
    flood = lines[n_before_flood:]
    assert len(flood) >= 50
    assert all(ln.startswith(("BUBBLEBOX,", "120", "ERR -")) for ln in flood), set(flood)
    # still obeys, and kept triggering all along
    sim.ser.write(b"\n")
    time.sleep(0.1)
    sim.ser.reset_input_buffer()
    assert sim.query("*IDN?").startswith("BUBBLEBOX,")
    sim.ok("*CLS")
    assert sim.query("SYST:ERR?") == '0,"No error"'
    sim.ok("LED:WIDT 1.5ms")
    assert sim.query("LED:WIDT?") == "0.0015"
    t1 = sim.sim_time()
    count1 = int(sim.query("TRIG:COUN?"))
    assert t1 > t0 and count1 - count0 >= int((t1 - t0) * 120) - 2
    sim.ok("TRIG:STOP")
    assert sim.query("*OPC?") == "1"
    edges = sim.stop()
    r, f = edges.pulses("PB1")
    d = np.diff(r)
    assert np.all(np.isin(d, [133336, 133328])), np.unique(d)      # not one frame disturbed
    assert np.all(f - r == 8000)
    lr, lf = edges.pulses("PB2")
    assert set(np.unique(lf - lr)) <= {16000, 24000}              # LED:WIDT 1 ms, then 1.5 ms


def test_overlong_line_gets_exactly_one_error(bbsim):
    sim = bbsim()
    sim.ser.write(b"X" * 10240 + b"\n*IDN?\n")
    assert sim.read_line().startswith("ERR -363,")
    assert sim.read_line().startswith("BUBBLEBOX,")
    sim.ser.timeout = 0.3
    assert sim.ser.readline() == b""
