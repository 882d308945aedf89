"""Aravis fake GigE Vision cameras (arv-fake-gv-camera-0.8) on loopback addresses, for tests and benchmarks.

`ensure_loopback_addresses()` adds 127.0.0.2/32 and 127.0.0.3/32 to `lo` (idempotent; needs root). A fake
camera only starts on an address an interface has. `FakeCamera(serial, address)` starts one process and waits
until it answers GigE Vision discovery (GVCP on UDP 3956).
"""
from __future__ import annotations

import os
import signal
import socket
import struct
import subprocess
import time

ADDRESSES = {"A": "127.0.0.2", "B": "127.0.0.3"}
GVCP_PORT = 3956


def ensure_loopback_addresses(addrs=tuple(ADDRESSES.values())) -> None:
    have = subprocess.run(["ip", "-o", "-4", "addr", "show", "dev", "lo"], capture_output=True, text=True,
                          check=True).stdout
    for a in addrs:
        if f"inet {a}/32" in have:
            continue
        r = subprocess.run(["ip", "addr", "add", f"{a}/32", "dev", "lo"], capture_output=True, text=True)
        if r.returncode != 0 and "File exists" not in r.stderr:
            raise RuntimeError(f"could not add {a}/32 to lo (needs root): {r.stderr.strip()}")


def gvcp_discover(address: str, timeout: float = 0.2) -> bool:
    """Send a GigE Vision DISCOVERY_CMD to address:3956; True if a DISCOVERY_ACK comes back."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout)
        s.sendto(struct.pack(">BBHHH", 0x42, 0x01, 0x0002, 0, 1), (address, GVCP_PORT))
        try:
            data, _ = s.recvfrom(1024)
        except OSError:
            return False
    return len(data) >= 8 and struct.unpack(">HHHH", data[:8])[1] == 0x0003


class FakeCamera:
    """One arv-fake-gv-camera-0.8 process; `lost_per_thousand` = its --gvsp-lost-ratio."""

    def __init__(self, serial: str, address: str, lost_per_thousand: int | None = None, timeout_s: float = 10):
        self.serial, self.address = serial, address
        cmd = ["arv-fake-gv-camera-0.8", "-i", address, "-s", serial]
        if lost_per_thousand:
            cmd += ["-r", str(lost_per_thousand)]
        if gvcp_discover(address):
            raise RuntimeError(f"a camera already answers on {address}; stop it first")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     start_new_session=True)
        deadline = time.monotonic() + timeout_s
        while not gvcp_discover(address):
            if self.proc.poll() is not None:
                raise RuntimeError(f"{' '.join(cmd)} exited: {self.proc.stderr.read().decode()}")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"{' '.join(cmd)} did not answer GVCP discovery within {timeout_s} s")
            time.sleep(0.05)

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.kill()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
