"""Garbage on the serial line never hangs or resets the firmware; it is answered with errors and the firmware
obeys afterwards. Triggering runs throughout, and its edges prove nothing was disturbed."""
from __future__ import annotations

import re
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


def test_garbage_never_hangs_or_resets_and_is_reported_in_the_queue(bbsim):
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
    # random bytes, including NUL, CR/LF and bytes >= 0x80 (and '?': some are queries of garbage headers)
    for _ in range(6):
        w(rng.integers(0, 256, 400, dtype=np.uint8).tobytes())
        time.sleep(0.05)
    w(b"\n")
    reader.quiet()
    n0 = len(reader.lines)
    w(b"*CLS\n")
    # a 10 kB line: not executed, one -363 that names it
    w(b"TRIG:FREQ " + b"9" * 10240 + b"\n")
    w(b"SYST:LINE?;SYST:ERR?;SYST:ERR?\n")
    reader.wait_for("", n0)
    m = re.fullmatch(r'(\d+);(-363,".*");0,"No error"', reader.lines[n0])
    assert m and m[2] == f'-363,"Input buffer overrun;line {int(m[1]) - 1} too long"', reader.lines[n0]
    # half lines: completed later, and one abandoned then flushed by a bare LF
    w(b"TRIG:FR")
    time.sleep(0.2)
    w(b"EQ?\n")
    w(b"LED:WIDT 1")
    time.sleep(0.2)
    w(b"\n")
    w(b"SYST:ERR?\n")
    lines = reader.finish()
    sim.ser.timeout = 2.0
    assert lines[n0 + 1:] == ["120", '-222,"Data out of range;LED:WIDT 0.0001..0.005"']
    assert not int(sim.raw("*ESR?")) & 128, "the firmware reset"
    # still obeys, and kept triggering all along
    sim.ok("*CLS")
    assert sim.query("*IDN?").startswith("BUBBLEBOX,")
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
    assert sim.read_line().startswith("BUBBLEBOX,")
    sim.ser.timeout = 0.3
    assert sim.ser.readline() == b""
    sim.ser.timeout = 2.0
    n = int(sim.raw("SYST:LINE?"))
    assert sim.raw("SYST:ERR?") == f'-363,"Input buffer overrun;line {n - 2} too long"'
    assert sim.raw("SYST:ERR?") == '0,"No error"'
