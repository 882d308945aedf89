"""Property-based: whatever sequence of commands the host sends, the LED limits hold on the real outputs.

Random command sequences (hypothesis) run against the firmware in simavr while it triggers; afterwards every LED
pulse in the recorded edges is checked against the hard limits: width <= 5 ms, at least the minimum edge gap
to the next pulse, and duty (width / time to the next LED pulse) <= the largest LED:DUTY accepted."""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bubblebox_ctrl.trigger import protocol as P
from firmware_sim import CPU_HZ, Sim

pytestmark = pytest.mark.firmware

commands = st.one_of(
    st.tuples(st.just("TRIG:FREQ"), st.floats(15, 260).map(lambda v: f"{v:.3f}")),
    st.tuples(st.just("TRIG:WIDT"), st.floats(20e-6, 40e-3).map(lambda v: f"{v * 1e6:.1f}us")),
    st.tuples(st.just("LED:WIDT"), st.floats(20e-6, 6e-3).map(lambda v: f"{v * 1e3:.4f}ms")),
    st.tuples(st.just("LED:DEL"), st.floats(-12e-3, 12e-3).map(lambda v: f"{v:.6f}")),
    st.tuples(st.just("LED:DUTY"), st.floats(0.0005, 0.6).map(lambda v: f"{v:.4f}")),
    st.tuples(st.just("LED:STAT"), st.sampled_from(["ON", "OFF"])),
    st.tuples(st.just("SYNC:FLAS"), st.just("")),
    st.tuples(st.sampled_from(["TRIG:STOP", "TRIG:STAR"]), st.just("")),
)
steps = st.lists(st.tuples(commands, st.floats(0, 0.05)), min_size=5, max_size=25)


@settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck))
@given(seq=steps)
def test_led_limits_hold_under_random_command_sequences(seq):
    with tempfile.TemporaryDirectory() as tmp:
        sim = Sim(Path(tmp))
        try:
            sim.ok("LED:STAT ON")
            sim.ok("TRIG:STAR")
            duty_max = float(sim.query("LED:DUTY?"))
            for (head, arg), wait in seq:
                line = f"{head} {arg}".strip()
                r = sim.cmd(line)
                assert r == "OK" or r.startswith("ERR -"), (line, r)
                if r == "OK" and head == "LED:DUTY":
                    duty_max = max(duty_max, float(sim.query("LED:DUTY?")))
                time.sleep(wait)
            sim.ok("TRIG:STOP")
            assert sim.query("*OPC?") == "1"
            assert not sim.query("SYST:ERR?").startswith("-310")      # no edge was ever armed late
        finally:
            edges = sim.stop()
    on, off = edges.pulses("PB2")
    if len(on) < 2:
        return
    width = off - on
    assert np.all(width <= round(P.LED_WIDTH_ABS_MAX * CPU_HZ))
    nxt = np.diff(on)
    assert np.all(on[1:] - off[:-1] >= round(P.MIN_EDGE_GAP * CPU_HZ))
    assert np.all(width[:-1] <= duty_max * nxt + 1)
