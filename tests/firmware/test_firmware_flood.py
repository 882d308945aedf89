"""Floods against the firmware in simavr: one response per query, in order, or a queued -363 naming the line.

Every query of a flood is `SYST:LINE?` (its response is the number the firmware gave the line) or
`*IDN?;SYST:LINE?` (four times more output than input, so the box cannot keep up without flow control). Line
numbers count every non-empty line, lost ones included, so the truth is independent of the firmware: the k-th line
of the flood is line n0 + k. Without flow control a flood loses lines from the first overrun until the input pauses,
and one -363 names them ("lines A-B lost"); with XON/XOFF (SYST:COMM:SER:PACE XON + pyserial xonxoff) nothing is
lost."""
from __future__ import annotations

import atexit
import re
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bubblebox_ctrl.trigger import protocol as P
from firmware_sim import Sim

pytestmark = pytest.mark.firmware

ENTRY = re.compile(r'^-?\d+,".*"$')
LOST = re.compile(r'^-363,"Input buffer overrun;lines? (\d+)(?:-(\d+))? lost"$')


class Reader(threading.Thread):
    def __init__(self, ser):
        super().__init__(daemon=True)
        self.ser, self.lines, self.stop_flag, self.buf = ser, [], False, b""

    def run(self):
        while not self.stop_flag:
            chunk = self.ser.read(65536)
            if chunk:
                self.buf += chunk
                *done, self.buf = self.buf.split(b"\n")
                self.lines += [d.decode("ascii", "replace") for d in done]

    def wait_lines(self, n, timeout):
        deadline = time.monotonic() + timeout
        while len(self.lines) < n and time.monotonic() < deadline:
            time.sleep(0.05)

    def stop(self):
        self.stop_flag = True
        self.join()


def settle(sim, reader, timeout=120.0) -> int:
    """Ask SYST:LINE?;SYST:VERS? with pauses until answered (the box discards input until a pause); its line number."""
    deadline = time.monotonic() + timeout
    n = len(reader.lines)
    while time.monotonic() < deadline:
        sim.ser.write(b"SYST:LINE?;SYST:VERS?\n")
        t = time.monotonic() + 0.5
        while time.monotonic() < t:
            new = [ln for ln in reader.lines[n:] if ln.endswith(";1999.0")]
            if new:
                time.sleep(0.3)
                return int(new[-1].split(";")[0])
            time.sleep(0.02)
        n = len(reader.lines)
    raise AssertionError("the box never answered after the flood")


def drain_errors(sim, reader) -> list[str]:
    """SYST:ERR? until 0,"No error" (late responses to settling queries are skipped)."""
    out, seen = [], len(reader.lines)
    while True:
        sim.ser.write(b"SYST:ERR?\n")
        deadline = time.monotonic() + 5
        while True:
            hit = next((i for i in range(seen, len(reader.lines)) if ENTRY.match(reader.lines[i])), None)
            if hit is not None:
                break
            assert time.monotonic() < deadline, "no SYST:ERR? response"
            time.sleep(0.02)
        seen = hit + 1
        e = reader.lines[hit]
        if e.startswith("0,"):
            return out
        out.append(e)


def lost_ranges(errors) -> list[tuple[int, int]]:
    out = []
    for e in errors:
        m = LOST.match(e)
        if m:
            out.append((int(m[1]), int(m[2] or m[1])))
    return out


def run_flood(sim, lines: list[bytes], pace: bool):
    """Send `lines` at once; (n0, responses, errors, line number of the settling query)."""
    sim.ser.timeout = 0.05
    reader = Reader(sim.ser)
    reader.start()
    try:
        sim.ser.write(b"*CLS;:SYST:COMM:SER:PACE " + (b"XON" if pace else b"NONE") + b";:SYST:LINE?\n")
        reader.wait_lines(1, 5)
        n0 = int(reader.lines[0])
        sim.ser.write(b"".join(ln + b"\n" for ln in lines))
        last = settle(sim, reader)
        responses = [ln for ln in reader.lines[1:] if ln and not ln.endswith(";1999.0")]
        errors = drain_errors(sim, reader)
    finally:
        reader.stop()
        sim.ser.timeout = 2.0
    return n0, responses, errors, last


def check(n0, lines, responses, errors, last):
    """Every query answered once and in order, or its line named by a -363; nothing else went wrong."""
    ranges = lost_ranges(errors)
    assert len(ranges) == len([e for e in errors if e.startswith("-363")]) and len(ranges) == len(errors), errors
    lost = set()
    for a, b in ranges:
        lost.update(range(a, b + 1))
    answered = []
    for r in responses:
        answered.append(int(r.rsplit(";", 1)[-1]))
        if ";" in r:
            assert r.split(";")[0].startswith(f"{P.IDN_MANUFACTURER},")
    assert answered == sorted(set(answered)), "answered twice or out of order"
    queries = {n0 + 1 + i for i, ln in enumerate(lines) if ln.endswith(b"?")}
    assert set(answered) <= queries
    assert queries - set(answered) <= lost, sorted(queries - set(answered) - lost)[:10]
    assert not (set(answered) & lost), "a line both answered and reported lost"
    assert lost <= set(range(n0 + 1, last)), "a lost line outside the flood and its settling queries"
    return lost, answered


def flood_lines(n: int, seed: int = 1) -> list[bytes]:
    rng = np.random.default_rng(seed)
    return [b"*IDN?;SYST:LINE?" if rng.random() < 1 / 3 else b"SYST:LINE?" for _ in range(n)]


@pytest.mark.parametrize("n", [50, 900, 10000])
def test_flood_without_flow_control_loses_only_named_lines(bbsim, n):
    sim = bbsim()
    lines = [b"*IDN?;SYST:LINE?"] * n                        # twice as many bytes out as in
    n0, responses, errors, last = run_flood(sim, lines, pace=False)
    lost, answered = check(n0, lines, responses, errors, last)
    # one overrun, one error naming all its lines: the box discards until the input pauses, which a continuous
    # flood does not (a host stalled > 2 ms by a loaded machine makes a pause, and a second range)
    assert lost and errors
    a, b = lost_ranges(errors)[0]
    assert answered[:a - n0 - 1] == list(range(n0 + 1, a))  # all before the line the overrun hit, in order
    if len(errors) == 1:
        assert answered == list(range(n0 + 1, a)) and b == last - 1   # none after: to the end of the flood
    assert not int(sim.raw("*ESR?")) & 128
    assert sim.query("*IDN?").startswith("BUBBLEBOX,")      # and the box obeys right away


@pytest.mark.parametrize("n", [50, 900, 10000])
def test_flood_with_xon_xoff_loses_nothing(tmp_path, n):
    sim = Sim(tmp_path, xonxoff=True)
    try:
        lines = flood_lines(n)
        n0, responses, errors, last = run_flood(sim, lines, pace=True)
        lost, answered = check(n0, lines, responses, errors, last)
        assert not lost and errors == []
        assert len(responses) == sum(ln.endswith(b"?") for ln in lines)
        assert last > n0 + n                                # every line arrived and was numbered
    finally:
        sim.kill()


def test_burst_that_fits_the_receive_ring_is_never_lost(bbsim):
    """Complete lines up to the ring's size are all executed, however fast they come and however slow the
    responses go out."""
    sim = bbsim()
    lines = [b"*IDN?;SYST:LINE?"] * (P.RX_BUFFER // 17)     # 15 lines, 255 bytes, 540 bytes of responses
    n0, responses, errors, last = run_flood(sim, lines, pace=False)
    assert errors == [] and len(responses) == len(lines)
    assert [int(r.rsplit(";", 1)[1]) for r in responses] == list(range(n0 + 1, n0 + 1 + len(lines)))


_sim_holder: dict = {}

step = st.tuples(st.lists(st.sampled_from([b"SYST:LINE?", b"*IDN?;SYST:LINE?", b"TRIG:FREQ 60", b"TRIG:FREQ 999",
                                           b"LED:WIDT?"]), min_size=1, max_size=60),
                 st.sampled_from([0.0, 0.0, 0.001, 0.05]))


@settings(max_examples=12, deadline=None, suppress_health_check=list(HealthCheck))
@given(bursts=st.lists(step, min_size=1, max_size=8), pace=st.booleans())
def test_random_interleavings_of_queries_and_settings(bursts, pace):
    """Bursts of queries and settings, valid and refused, with random pauses, paced or not: the same rules,
    and every refused setting that was not lost has its own -222."""
    if "sim" not in _sim_holder:
        _sim_holder["sim"] = Sim(Path(tempfile.mkdtemp()), xonxoff=True)
        atexit.register(_sim_holder["sim"].kill)
    sim = _sim_holder["sim"]
    sim.ser.timeout = 0.05
    reader = Reader(sim.ser)
    reader.start()
    try:
        sim.ser.write(b"*CLS;:SYST:COMM:SER:PACE " + (b"XON" if pace else b"NONE") + b";:SYST:LINE?\n")
        reader.wait_lines(1, 5)
        n0 = int(reader.lines[0])
        lines = []
        for burst, pause in bursts:
            burst = [b for b in burst if b != b"TRIG:FREQ 999" or lines.count(b"TRIG:FREQ 999") < 5]
            lines += burst
            sim.ser.write(b"".join(ln + b"\n" for ln in burst))
            time.sleep(pause)
        last = settle(sim, reader)
        responses = [ln for ln in reader.lines[1:] if ln and not ln.endswith(";1999.0")]
        errors = drain_errors(sim, reader)
    finally:
        reader.stop()
        sim.ser.timeout = 2.0
    lost_errors = [e for e in errors if e.startswith("-363")]
    other = [e for e in errors if not e.startswith("-363")]
    ranges = lost_ranges(lost_errors)
    lost = {n for a, b in ranges for n in range(a, b + 1)}
    answered = [int(r.rsplit(";", 1)[-1]) if r.rsplit(";", 1)[-1].isdigit() else None for r in responses]
    # LED:WIDT? answers a value, not a line number: match the responses to the query lines in order
    queries = [n0 + 1 + i for i, ln in enumerate(lines) if ln.endswith(b"?") and n0 + 1 + i not in lost]
    assert lost <= set(range(n0 + 1, last))
    assert len(answered) == len(queries), (len(answered), len(queries))
    for got, want, ln in zip(answered, queries, [x for i, x in enumerate(lines) if n0 + 1 + i in queries]):
        if ln != b"LED:WIDT?":
            assert got == want
    refused = [n0 + 1 + i for i, ln in enumerate(lines) if ln == b"TRIG:FREQ 999" and n0 + 1 + i not in lost]
    refusal = '-222,"Data out of range;TRIG:FREQ 1..250"'
    if errors and errors[-1] == '-350,"Queue overflow"':
        # more errors than the queue holds (refusals and lost-line reports together): SCPI keeps the first
        # ERROR_QUEUE - 1 and puts -350 last; those kept are still in order, one per refused line
        assert len(errors) == P.ERROR_QUEUE
        assert other[:-1] == [refusal] * (len(other) - 1) and len(other) - 1 <= len(refused)
    else:
        assert other == [refusal] * len(refused)
    if pace:
        assert not lost
