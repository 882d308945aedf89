"""Output timing of the real firmware in simavr, asserted in simulated CPU cycles (16 MHz, 8 cycles per tick).

Independent truth: frame k must start ceil(k * 2e6 / f) Timer1 ticks after frame 0 (the exact rational
schedule of f Hz on a 2 MHz timer), pulse widths and delays are the commanded SI values times 16e6."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim import CPU_HZ

pytestmark = pytest.mark.firmware


def cycles(seconds: float) -> int:
    return round(seconds * CPU_HZ)


def test_120hz_period_pattern_and_average_over_1200_frames(bbsim):
    sim = bbsim()
    sim.ok("LED:STAT ON")
    sim.ok("TRIG:STAR")
    sim.fast_forward(10.3)
    # stop the train and wait for the last frame to finish: otherwise the capture can end inside the last
    # LED pulse (1 ms, longer than the 0.5 ms trigger) and count one LED pulse fewer than triggers
    sim.ok("TRIG:STOP")
    assert sim.query("*OPC?") == "1"
    edges = sim.stop()
    r, f = edges.pulses("PB1")
    assert len(r) >= 1201
    d = np.diff(r)
    # 16667, 16667, 16666 ticks repeating (x 8 cycles), +-1 cycle
    want = np.resize(np.array([16667, 16667, 16666]) * 8, len(d))
    assert np.max(np.abs(d - want)) <= 1, np.unique(d)
    k = np.arange(len(r))
    ideal = np.array([8 * math.ceil(int(i) * 2_000_000 / 120) for i in k])
    assert np.max(np.abs((r - r[0]) - ideal)) <= 1
    n = (len(r) - 1) // 3 * 3                       # whole accumulator cycles
    freq = n * CPU_HZ / (r[n] - r[0])
    assert f"{freq:.3f}" == "120.000" and abs(freq - 120) < 1e-4 * 120 / n * 10
    assert np.all(f - r == cycles(500e-6))          # default trigger width, exact
    lr, lf = edges.pulses("PB2")
    assert len(lr) == len(r)
    assert np.all(lr == r) and np.all(lf - lr == cycles(1e-3))


@pytest.mark.parametrize("freq,trig_w,delay,width", [(50, 100e-6, 1.25e-3, 0.5e-3), (200, 2e-3, -0.75e-3, 1e-3),
                                                     (7.5, 30e-3, 0.0, 5e-3)])
def test_trigger_width_led_delay_and_width_exact(bbsim, freq, trig_w, delay, width):
    sim = bbsim()
    sim.ok(f"TRIG:FREQ {freq}")
    sim.ok(f"TRIG:WIDT {trig_w}")
    sim.ok(f"LED:DEL {delay}")
    sim.ok(f"LED:WIDT {width}")
    sim.ok("LED:STAT ON")
    sim.ok("TRIG:STAR")
    sim.fast_forward(max(1.0, 12 / freq))
    sim.ok("TRIG:STOP")
    assert sim.query("*OPC?") == "1"                    # stop completed: last frame whole
    edges = sim.stop()
    r, f = edges.pulses("PB1")
    lr, lf = edges.pulses("PB2")
    assert len(r) >= 8 and len(lr) == len(r)
    assert np.all(f - r == cycles(trig_w))
    assert np.all(lr - r == cycles(delay))
    assert np.all(lf - lr == cycles(width))
    period = np.diff(r)
    assert np.all(np.abs(period - CPU_HZ / freq) <= 8)
    # LED never outside its configured window: sample the LED level densely, independently of edge pairing
    rng = np.random.default_rng(0)
    t = np.sort(rng.integers(r[0] - cycles(0.02), f[-1] + cycles(0.02), 200_000))
    lit = edges.level_at("PB2", t) == 1
    k = np.searchsorted(r + cycles(delay), t, side="right") - 1
    inside = (k >= 0) & (t - (r[np.maximum(k, 0)] + cycles(delay)) < cycles(width))
    assert lit.sum() > 0 and np.all(inside[lit])


def test_burst_count_exact_and_done_event(bbsim):
    sim = bbsim()
    sim.ok("LED:STAT ON")
    sim.ok("TRIG:BURS 37")
    sim.ok("TRIG:STAR")
    sim.fast_forward(0.6)
    assert sim.query("TRIG:STAT?") == "0"
    assert sim.query("TRIG:COUN?") == "37"
    # again in real time with events: the !DONE line comes by itself
    sim.ok("TRIG:BURS 5")
    sim.ok("SYST:EVEN ON")
    sim.ok("TRIG:STAR")
    line = sim.read_line()
    assert line == "!DONE 5"
    edges = sim.stop()
    r, f = edges.pulses("PB1")
    lr, lf = edges.pulses("PB2")
    assert len(r) == 42 and len(lr) == 42


def test_sync_flash_pattern_exact(bbsim):
    sim = bbsim()
    sim.ok("SYNC:PATT 1101001")
    sim.ok("SYNC:HOLD 3")
    sim.ok("SYST:EVEN ON")
    sim.ok("TRIG:STAR")
    assert sim.query("SYNC:STAT?") == "0"
    events: list[str] = []
    assert sim.cmd("SYNC:FLAS", events) == "OK"
    assert sim.cmd("SYNC:FLAS", events).startswith("ERR -200,")     # already playing
    while len(events) < 2:
        events.append(sim.read_line())
    start, end = events
    assert start.startswith("!FLASH ") and end.startswith("!FLASHEND ")
    first, last = int(start.split()[1]), int(end.split()[1])
    assert last - first + 1 == 21
    sim.ok("TRIG:STOP")
    assert sim.query("*OPC?") == "1"                    # stop completed: last frame whole
    edges = sim.stop()
    r, _ = edges.pulses("PB1")
    lr, lf = edges.pulses("PB2")
    frame_of_led = np.searchsorted(r, lr)               # LED:DEL 0: LED rises with its trigger
    assert np.all(r[frame_of_led] == lr)
    lit = np.zeros(len(r), bool)
    lit[frame_of_led] = True
    expect = np.zeros(len(r), bool)
    bits = np.repeat([c == "1" for c in "1101001"], 3)
    expect[first - 1:first - 1 + len(bits)] = bits       # frame counter is 1-based
    assert np.array_equal(lit, expect)
    assert np.all(lf - lr == cycles(1e-3))


def test_settings_change_only_at_frame_boundaries(bbsim):
    sim = bbsim()
    sim.ok("TRIG:FREQ 100")
    sim.ok("TRIG:WIDT 1ms")
    sim.ok("TRIG:STAR")
    sim.fast_forward(0.2)
    sim.ok("TRIG:WIDT 3ms")
    sim.ok("TRIG:FREQ 50")
    assert sim.query("*OPC?") == "1"
    sim.fast_forward(0.5)
    edges = sim.stop()
    r, f = edges.pulses("PB1")
    w = f - r
    assert set(np.unique(w)) <= {cycles(1e-3), cycles(3e-3)}
    new = w == cycles(3e-3)
    first_new = int(np.argmax(new))
    assert first_new > 10 and np.all(new[first_new:]) and not np.any(new[:first_new])
    p = np.diff(r)
    assert set(np.unique(p)) <= {cycles(0.01), cycles(0.02)}
    slow = p == cycles(0.02)
    first_slow = int(np.argmax(slow))
    assert np.all(slow[first_slow:]) and not np.any(slow[:first_slow])
    assert first_slow >= first_new - 1                  # frequency was sent after the width


def test_boot_state_is_dark_and_idle(bbsim):
    sim = bbsim()
    assert sim.query("LED:STAT?") == "0" and sim.query("TRIG:STAT?") == "0"
    sim.fast_forward(1.0)
    assert len(sim.edges_so_far().cycle) == 0
    sim.ok("LED:STAT ON")
    sim.ok("TRIG:STAR")
    sim.fast_forward(0.1)
    banner = sim.reset()                                 # DTR pulse while running
    assert banner.startswith('-500,"Power on;')
    assert sim.query("TRIG:STAT?") == "0" and sim.query("LED:STAT?") == "0"
    n = len(sim.edges_so_far().cycle)
    sim.fast_forward(0.5)
    edges = sim.stop()
    assert len(edges.cycle) == n and n > 0               # nothing after the reset
    for pin in ("PB1", "PB2"):
        assert edges.level[edges.pin == pin][-1] == 0     # both outputs low
