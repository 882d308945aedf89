"""Trigger-box firmware in simavr: command round trip over the pty, and simulated seconds per wall second.

    .venv/bin/python benchmarks/bench_firmware.py [--n 300]

Round trip: pyserial write of one command line to the response line read back, with bbsim throttled to real
time (the real UART timing at 115200 baud is part of it: ~10 bytes out + ~5-30 bytes back = 1.3-3.5 ms), and
one confirmed setting of the TriggerBox client (`HEADER value;:HEADER?;*ESR?`: set, read back, status).
Speed: simulated seconds per wall second of the unthrottled simulator, idle and while triggering at 120 Hz
with the LED strobe on (the compare interrupts run 480 times per simulated second)."""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from firmware_sim import Sim  # noqa: E402


def round_trip(fn, n: int) -> np.ndarray:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return np.array(out) * 1e3


def report(name: str, ms: np.ndarray) -> None:
    print(f"round trip {name:34} median {np.median(ms):.2f} ms  p95 {np.percentile(ms, 95):.2f} ms  "
          f"max {ms.max():.2f} ms  (n={len(ms)})")


def speed(sim: Sim, wall: float = 3.0) -> float:
    t0, w0 = sim.sim_time(), time.perf_counter()
    sim.toggle_speed()
    time.sleep(wall)
    sim.toggle_speed()
    time.sleep(0.02)
    sim.ser.reset_input_buffer()
    t1, w1 = sim.sim_time(), time.perf_counter()
    return (t1 - t0) / (w1 - w0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=300, help="round trips per command")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        sim = Sim(Path(tmp))
        for line in ("*IDN?", "TRIG:FREQ?", "LED:WIDT 1ms;:LED:WIDT?;*ESR?"):
            report(repr(line), round_trip(lambda: sim.raw(line), args.n))
        from bubblebox_ctrl.trigger.box import TriggerBox

        sim.ser.close()
        with TriggerBox(sim.port, boot_wait=0.3) as box:
            report("TriggerBox.set('led_width', 1e-3)", round_trip(lambda: box.set("led_width", 1e-3), args.n))
        sim.ser.open()
        idle = speed(sim)
        sim.ok("LED:STAT ON")
        sim.ok("TRIG:STAR")
        busy = speed(sim)
        print(f"simulated s per wall s: idle {idle:.1f}, triggering 120 Hz + LED {busy:.1f}")
        sim.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
