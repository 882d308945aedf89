"""Start the real firmware in simavr (firmware/sim/bbsim) and talk to it over its pty with pyserial.

Shared by the firmware tests and the trigger-box client tests:

    def test_x(bbsim):
        sim = bbsim()                     # real-time throttled, fresh EEPROM file in tmp_path
        assert sim.cmd("*IDN?").startswith("BUBBLEBOX")
        sim.ok("TRIG:STAR")               # setting commands are silent: ok()/cmd() ask SYST:ERR? with them
        sim.fast_forward(0.5)             # run 0.5 simulated seconds unthrottled (no serial traffic then)
        edges = sim.stop()                # SIGTERM, CSV flushed -> Edges

`Edges` holds the pin changes in simulated CPU cycles (16 MHz). The firmware is built on first use with
`make -C firmware all` (a no-op when up to date), under a file lock so parallel workers don't race.
"""
from __future__ import annotations

import fcntl
import os
import re
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import serial

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE_DIR = ROOT / "firmware"
ELF = FIRMWARE_DIR / "build" / "bubblebox.elf"
BBSIM = FIRMWARE_DIR / "sim" / "bbsim"
CPU_HZ = 16_000_000
CYCLES_PER_TICK = 8


def build_firmware() -> None:
    """`make -C firmware all` once per process, serialized across pytest-xdist workers."""
    if getattr(build_firmware, "done", False):
        return
    lock = FIRMWARE_DIR / "build" / ".make.lock"
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR), "all"], check=True)
    build_firmware.done = True


@dataclass
class Edges:
    """Output pin changes: cycle (int64, CPU cycles), pin ('PB1' trigger / 'PB2' LED), level (0/1)."""
    cycle: np.ndarray
    pin: np.ndarray
    level: np.ndarray

    @classmethod
    def read(cls, path: Path, partial: bool = False) -> "Edges":
        """Parse an edges CSV; `partial` tolerates a torn last line (file of a running simulator)."""
        text = Path(path).read_text()
        lines = text.splitlines()
        if partial and not text.endswith("\n"):
            lines = lines[:-1]
        assert lines and lines[0] == "cycle,pin,level", f"{path}: bad CSV header {lines[:1]}"
        rows = [ln.split(",") for ln in lines[1:] if ln]
        cyc = np.array([int(r[0]) for r in rows], dtype=np.int64)
        pin = np.array([r[1] for r in rows], dtype=object)
        lvl = np.array([int(r[2]) for r in rows], dtype=np.int64)
        return cls(cyc, pin, lvl)

    def pulses(self, pin: str) -> tuple[np.ndarray, np.ndarray]:
        """(rise cycles, fall cycles) of complete high pulses on `pin`; checks strict alternation."""
        m = self.pin == pin
        c, lv = self.cycle[m], self.level[m]
        assert np.all(lv[::2] == 1) and np.all(lv[1::2] == 0), f"{pin}: levels do not alternate 1,0,1,0"
        n = len(c) // 2
        return c[0:2 * n:2], c[1:2 * n:2]

    def level_at(self, pin: str, cycles: np.ndarray) -> np.ndarray:
        """Level of `pin` just after each cycle in `cycles` (0 before its first edge)."""
        m = self.pin == pin
        c, lv = self.cycle[m], self.level[m]
        idx = np.searchsorted(c, cycles, side="right") - 1
        return np.where(idx >= 0, lv[np.maximum(idx, 0)], 0)


class Sim:
    """One bbsim process with the firmware and a pyserial connection to its UART."""

    def __init__(self, tmp: Path, realtime: bool = True, eeprom: Path | None = None, connect: bool = True,
                 elf: Path = ELF, xonxoff: bool = False):
        build_firmware()
        self.tmp = Path(tmp)
        self.edges_path = self.tmp / f"edges-{os.getpid()}-{id(self)}.csv"
        self.eeprom = eeprom
        args = [str(BBSIM), str(elf), "--edges", str(self.edges_path)]
        if realtime:
            args.append("--realtime")
        if eeprom is not None:
            args += ["--eeprom", str(eeprom)]
        self.log_path = self.tmp / f"bbsim-{id(self)}.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=self._log, text=True)
        line = self.proc.stdout.readline().strip()
        assert line.startswith("PTY /dev/"), f"bbsim did not print its pty: {line!r} (log {self.log_path})"
        # clients get a private name for the pty: when this simulator dies its /dev/pts number is free for another
        # test's simulator (parallel workers), and a client reconnecting by the bare device path would reach
        # that other box; the name is removed before the process goes, so a reconnect finds nothing instead
        self.device = line.split(" ", 1)[1]
        # (a folder of its own, outside the test's tmp_path: tests read the port back in outputs)
        self._port_dir = tempfile.mkdtemp(prefix="bbsim-")
        self.port = os.path.join(self._port_dir, "tty")
        os.symlink(self.device, self.port)
        self.realtime = realtime
        self.xonxoff = xonxoff
        self.ser = None
        self.banner = None
        if connect:
            self.open()

    def open(self, timeout: float = 2.0) -> None:
        """Open the pty and reset the MCU, as opening an Arduino's port does (DTR); the power-on entry of the
        error queue is read into `banner`."""
        self.ser = serial.Serial(self.port, 115200, timeout=timeout, xonxoff=self.xonxoff)
        self.reset()

    def read_line(self) -> str:
        raw = self.ser.readline()
        assert raw.endswith(b"\n"), f"timeout waiting for a line (got {raw!r})"
        return raw.decode("ascii", "replace").rstrip("\r\n")

    def raw(self, line: str, events: list | None = None) -> str:
        """Send one line, return the next response line (event lines starting with '!' go to `events`)."""
        self.ser.write(line.encode() + b"\n")
        while True:
            r = self.read_line()
            if r.startswith("!"):
                if events is not None:
                    events.append(r)
                continue
            return r

    def cmd(self, line: str, events: list | None = None) -> str:
        """One command (setting or query) and its outcome: the query's response, "OK" for a setting, or
        'ERR <code>,"<message>"' when it queued an error. Asks `line;:SYST:ERR?` (the queue must be empty
        before); lines about the queue or the status registers themselves go out unchanged."""
        if re.search(r"SYST(EM)?:ERR|\*ESR|\*STB", line, re.I):
            return self.raw(line, events)
        r = self.raw(f"{line};:SYST:ERR?", events)
        m = re.match(r'^(.*?);?(-?\d+,"[^"]*")$', r)
        assert m, f"{line!r} -> {r!r}: no SYST:ERR? response"
        if not m[2].startswith("0,"):
            return "ERR " + m[2]
        return m[1] or "OK"

    def ok(self, line: str) -> None:
        r = self.cmd(line)
        assert r == "OK", f"{line!r} -> {r!r}"

    def query(self, line: str) -> str:
        r = self.cmd(line)
        assert not r.startswith("ERR"), f"{line!r} -> {r!r}"
        return r

    def sim_time(self) -> float:
        return float(self.query("SYST:TIME?"))

    def toggle_speed(self) -> None:
        self.proc.send_signal(signal.SIGUSR2)

    def fast_forward(self, seconds: float, timeout: float = 120.0) -> None:
        """Run `seconds` of simulated time at full speed (no serial traffic meanwhile), then back to real time.
        Progress is watched in the simulator's log-free way: through the firmware's own clock afterwards."""
        t0 = self.sim_time()
        self.toggle_speed()
        # at full speed the pty bridge may drop bytes: do not talk; wait on the wall clock instead
        deadline = time.monotonic() + timeout
        wall = seconds / 20.0
        while True:
            time.sleep(min(wall, 0.5))
            self.toggle_speed()          # back to real time to ask the firmware how far it got
            time.sleep(0.02)
            self.ser.reset_input_buffer()
            t = self.sim_time()
            if t - t0 >= seconds or time.monotonic() > deadline:
                break
            self.toggle_speed()
            wall = (seconds - (t - t0)) / 20.0
        assert t - t0 >= seconds, f"fast-forward reached only {t - t0:.3f} s of {seconds} s"

    def reset(self, timeout: float = 5.0) -> str:
        """Pulse the MCU reset (what DTR does on an Arduino); waits for the PON bit of *ESR? and returns the
        power-on entry of the error queue (-500,"Power on;reset=EXT cfg=...")."""
        self.ser.reset_input_buffer()
        self.proc.send_signal(signal.SIGUSR1)
        deadline = time.monotonic() + timeout
        old = self.ser.timeout
        self.ser.timeout = 0.2
        try:
            while True:
                assert time.monotonic() < deadline, "no power-on (PON) after the reset"
                self.ser.write(b"\n*ESR?\n")
                raw = self.ser.readline()
                if raw.endswith(b"\n") and raw.strip().isdigit() and int(raw) & 128:
                    break
            while self.ser.readline():       # late answers to earlier tries
                pass
        finally:
            self.ser.timeout = old
        self.banner = self.raw("SYST:ERR?")
        assert self.banner.startswith('-500,"Power on;'), self.banner
        return self.banner

    def _unlink_port(self) -> None:
        try:
            os.unlink(self.port)
            os.rmdir(self._port_dir)
        except FileNotFoundError:
            pass

    def stop(self) -> Edges:
        self._unlink_port()
        if self.ser is not None:
            self.ser.close()
            self.ser = None
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=20)
        self._log.close()
        assert self.proc.returncode == 0, f"bbsim exited with {self.proc.returncode}: {self.log_path.read_text()}"
        return Edges.read(self.edges_path)

    def edges_so_far(self) -> Edges:
        """Edges written so far by the running simulator (flushed every 50 ms wall time)."""
        time.sleep(0.12)
        return Edges.read(self.edges_path, partial=True)

    def kill(self) -> None:
        self._unlink_port()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if not self._log.closed:
            self._log.close()


@pytest.fixture
def bbsim(tmp_path):
    """Factory: bbsim(realtime=True, eeprom=None, connect=True) -> Sim; all are stopped at teardown."""
    sims: list[Sim] = []

    def start(**kw) -> Sim:
        s = Sim(tmp_path, **kw)
        sims.append(s)
        return s

    yield start
    for s in sims:
        s.kill()
