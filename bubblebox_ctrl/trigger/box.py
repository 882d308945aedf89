"""Client of the trigger/LED box (firmware/PROTOCOL.md), opened from a pyserial URL.

    with TriggerBox("/dev/ttyUSB0") as box:          # or "socket://boxpc:7000", "rfc2217://...", a pty
        box.set_frequency(120)                        # returns the value the firmware applied
        box.set_led(width_s=2e-3, delay_s=-0.5e-3, on=True)
        box.set_burst(600); box.start()

Every setting is read back after it is sent and checked against the request (to the firmware's resolution);
every command waits for its one reply line, skipping `!` event lines; a `!BOOT` banner in the stream (the box
reset: DTR on open, a brown-out, the watchdog) or a lost port is recovered by reconnecting and re-applying the
settings asked for so far. Units are SI (Hz, s, fraction).
"""
from __future__ import annotations

import re
import time

from bubblebox_core.errors import HardwareError, InputError
from bubblebox_ctrl.trigger import protocol as P
from bubblebox_ctrl.units import parse_quantity


class TriggerBoxError(HardwareError):
    """The box is missing, silent, not a Bubble Box trigger box, or did not apply a setting."""


class DeviceError(TriggerBoxError):
    """The firmware answered `ERR <code>,"<message>"`."""

    def __init__(self, command: str, code: int, message: str):
        self.command, self.code, self.message = command, code, message
        super().__init__(f"{command!r} refused by the trigger box: {code} {message}")


_ERR = re.compile(r'^ERR (-?\d+),"(.*)"$')

# setting name -> protocol header, for the CLI and for re-applying wanted settings
SETTINGS = {
    "frequency": "TRIG:FREQ", "trigger_width": "TRIG:WIDT", "burst": "TRIG:BURS", "led_delay": "LED:DEL",
    "led_width": "LED:WIDT", "led": "LED:STAT", "led_duty": "LED:DUTY", "sync_pattern": "SYNC:PATT",
    "sync_hold": "SYNC:HOLD", "events": "SYST:EVEN",
}


def parse_value(text: str, kind: str):
    """A CLI value ('120', '2ms', '100us', 'on') -> the SI value of a protocol type."""
    t = str(text).strip()
    if kind == "bool":
        if t.lower() in ("1", "on", "true", "yes"):
            return True
        if t.lower() in ("0", "off", "false", "no"):
            return False
        raise InputError(f"{text!r}: expected ON or OFF")
    if kind == "bits":
        if not t or set(t) - {"0", "1"}:
            raise InputError(f"{text!r}: expected a string of 0 and 1")
        return t
    v = parse_quantity(t)
    if kind == "count":
        if v != int(v) or v < 0:
            raise InputError(f"{text!r}: expected a whole number >= 0")
        return int(v)
    return v


def format_value(value, kind: str) -> str:
    if kind == "bool":
        return "ON" if value else "OFF"
    if kind == "bits":
        return str(value)
    if kind == "count":
        return str(int(value))
    return f"{float(value):.10g}"


def _decode(text: str, kind: str):
    if kind == "bool":
        return text.strip().upper() in ("1", "ON")
    if kind == "bits":
        return text.strip().strip('"')
    if kind == "count":
        return int(float(text))
    return float(text)


class TriggerBox:
    """The trigger/LED box at a pyserial URL (see module docstring)."""

    def __init__(self, url: str, *, timeout: float = 1.0, boot_wait: float = 3.0, reconnect_timeout: float = 10.0,
                 check_protocol: bool = True):
        self.url = url
        self.timeout = timeout
        self.boot_wait = boot_wait
        self.reconnect_timeout = reconnect_timeout
        self.check_protocol = check_protocol
        self.events: list[str] = []
        self.wanted: dict[str, object] = {}   # header -> value asked for (re-applied after a reset/reconnect)
        self.resets = 0
        self.ser = None
        self._open()

    # -- connection
    def _open(self) -> None:
        import serial

        try:
            self.ser = serial.serial_for_url(self.url, baudrate=P.BAUD, timeout=self.timeout, write_timeout=2.0)
        except (serial.SerialException, ValueError, OSError) as e:
            raise TriggerBoxError(f"cannot open the trigger box at {self.url}: {e}") from None
        self._sync(first=True)

    def _sync(self, first: bool = False) -> None:
        """After open or reset: skip the boot banner and any torn line, then prove it is our firmware."""
        deadline = time.monotonic() + (self.boot_wait if first else 0.3)
        while time.monotonic() < deadline:  # the banner may or may not come (boards without auto-reset)
            line = self._readline(allow_timeout=True)
            if line is None:
                break
            if "!BOOT " in line:
                break
        self.ser.write(b"\n")  # flush a partial line in the firmware's input
        idn = self._command("*IDN?", resync=False)
        parts = idn.split(",")
        if len(parts) < 4 or parts[0] != P.IDN_MANUFACTURER or parts[1] != P.IDN_MODEL:
            raise TriggerBoxError(f"{self.url} is not a Bubble Box trigger box: *IDN? answered {idn!r} "
                                  f"(expected {P.IDN_MANUFACTURER},{P.IDN_MODEL},...)")
        self.idn = idn
        if self.check_protocol:
            prot = self._command("SYST:PROT?", resync=False)
            want = f"{P.PROTOCOL_VERSION},{P.SPEC_HASH}"
            if prot != want:
                raise TriggerBoxError(f"{self.url}: firmware speaks protocol {prot!r}, this client {want!r}: "
                                      "flash the firmware built from the same firmware/protocol.toml")

    def _readline(self, allow_timeout: bool = False) -> str | None:
        import serial

        try:
            raw = self.ser.readline()
        except (serial.SerialException, OSError) as e:
            raise _Lost(str(e)) from None
        if not raw.endswith(b"\n"):
            if allow_timeout:
                return None
            raise TriggerBoxError(f"no reply from the trigger box at {self.url} within {self.timeout:g} s "
                                  f"(got {raw!r}): is it powered, the right port, 115200 baud?")
        return raw.decode("ascii", "replace").rstrip("\r\n")

    def _command(self, line: str, resync: bool = True) -> str:
        """Send one line, return its reply; recover from a reset (banner) or a lost port once."""
        import serial

        for attempt in (0, 1):
            try:
                self.ser.write(line.encode("ascii") + b"\n")
                while True:
                    r = self._readline()
                    if "!BOOT " in r:
                        # the box reset while we talked: our line may be lost; settings are back to EEPROM
                        self.resets += 1
                        if not resync:
                            raise TriggerBoxError(f"{self.url}: the box reset during {line!r}")
                        self._after_reset()
                        break
                    if r.startswith(P.EVENT_PREFIX):
                        self.events.append(r)
                        continue
                    m = _ERR.match(r)
                    if m:
                        raise DeviceError(line, int(m[1]), m[2])
                    return r
            except (_Lost, serial.SerialException, OSError) as e:
                if not resync or attempt:
                    raise TriggerBoxError(f"lost the trigger box at {self.url}: {e}") from None
                self._reconnect()
        raise TriggerBoxError(f"{self.url}: no reply to {line!r} after recovering from a reset")

    def _after_reset(self) -> None:
        # the line we sent may have reached the rebooted firmware: let its reply arrive, then drop it
        time.sleep(0.15)
        self.ser.reset_input_buffer()
        self.ser.write(b"\n")
        self._reapply()

    def _reconnect(self) -> None:
        """Reopen the port (unplugged and plugged back), wait for the box, re-apply the wanted settings."""
        import serial

        try:
            self.ser.close()
        except Exception:  # noqa: BLE001 - the port is gone anyway
            pass
        deadline = time.monotonic() + self.reconnect_timeout
        last = None
        while time.monotonic() < deadline:
            try:
                self.ser = serial.serial_for_url(self.url, baudrate=P.BAUD, timeout=self.timeout, write_timeout=2.0)
                self._sync(first=False)
                self._reapply()
                return
            except (serial.SerialException, OSError, TriggerBoxError) as e:
                last = e
                time.sleep(0.2)
        raise TriggerBoxError(f"the trigger box at {self.url} did not come back within "
                              f"{self.reconnect_timeout:g} s: {last}")

    def _reapply(self) -> None:
        for header, value in list(self.wanted.items()):
            self._set(header, value, remember=False)

    def close(self) -> None:
        if self.ser is not None:
            self.ser.close()
            self.ser = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    # -- generic
    def command(self, line: str) -> str:
        """Send a raw protocol line (e.g. 'TRIG:FREQ 120'); its reply, or DeviceError."""
        return self._command(line)

    def query(self, header: str):
        cmd = P.COMMANDS[header]
        return _decode(self._command(f"{header}?"), cmd.type)

    def _set(self, header: str, value, remember: bool = True):
        cmd = P.COMMANDS[header]
        r = self._command(f"{header} {format_value(value, cmd.type)}")
        if r != P.OK:
            raise TriggerBoxError(f"{header} {value!r}: unexpected reply {r!r}")
        applied = self.query(header)
        if cmd.type in ("frequency", "time", "fraction"):
            tol = (cmd.resolution or 0.0) * 0.51 + 1e-12
            if abs(applied - float(value)) > tol:
                raise TriggerBoxError(f"{header}: asked {value!r}, the box applied {applied!r}")
        elif applied != (bool(value) if cmd.type == "bool" else value):
            raise TriggerBoxError(f"{header}: asked {value!r}, the box applied {applied!r}")
        if remember:
            self.wanted[header] = value
        return applied

    def set(self, name: str, value):
        """Set a setting by name (SETTINGS) or header; returns the applied value."""
        header = SETTINGS.get(name, name)
        if header not in P.COMMANDS or P.COMMANDS[header].kind == "query":
            raise TriggerBoxError(f"unknown setting {name!r}; settings are {', '.join(SETTINGS)}")
        return self._set(header, value)

    # -- typed API
    def set_frequency(self, hz: float) -> float:
        return self._set("TRIG:FREQ", float(hz))

    def set_trigger_width(self, seconds: float) -> float:
        return self._set("TRIG:WIDT", float(seconds))

    def set_burst(self, frames: int) -> int:
        return self._set("TRIG:BURS", int(frames))

    def set_led(self, *, width_s: float | None = None, delay_s: float | None = None, on: bool | None = None,
                max_duty: float | None = None) -> dict:
        out = {}
        if max_duty is not None:
            out["led_duty"] = self._set("LED:DUTY", float(max_duty))
        if width_s is not None:
            out["led_width"] = self._set("LED:WIDT", float(width_s))
        if delay_s is not None:
            out["led_delay"] = self._set("LED:DEL", float(delay_s))
        if on is not None:
            out["led"] = self._set("LED:STAT", bool(on))
        return out

    def set_sync_pattern(self, bits: str, hold_frames: int | None = None) -> str:
        if hold_frames is not None:
            self._set("SYNC:HOLD", int(hold_frames))
        return self._set("SYNC:PATT", str(bits))

    def start(self) -> None:
        self._expect_ok("TRIG:STAR")

    def stop(self) -> None:
        self._expect_ok("TRIG:STOP")

    def flash(self) -> None:
        self._expect_ok("SYNC:FLAS")

    def save(self) -> None:
        self._expect_ok("SYST:SAVE")

    def reset_settings(self) -> None:
        """*RST: defaults (EEPROM untouched); forgets the wanted settings."""
        self._expect_ok("*RST")
        self.wanted.clear()

    def running(self) -> bool:
        return self._running_raw()

    def count(self) -> int:
        return int(float(self._command("TRIG:COUN?")))

    def last_frame(self) -> tuple[int, float]:
        """(frame count, timestamp s) of the latest trigger, read atomically: pair camera frames by this."""
        c, t = self._command("TRIG:LAST?").split(",")
        return int(float(c)), float(t)

    def time(self) -> float:
        return float(self._command("SYST:TIME?"))

    def wait_complete(self, timeout: float = 10.0) -> None:
        """Block until every setting is in effect and a requested stop or burst has completed (*OPC?)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._command("*OPC?").strip() == "1" and not self._running_raw():
                return
            time.sleep(0.05)
        raise TriggerBoxError(f"{self.url}: not complete after {timeout:g} s")

    def _running_raw(self) -> bool:
        return self._command("TRIG:STAT?").strip() in ("1", "ON")

    def errors(self) -> list[tuple[int, str]]:
        """Drain the firmware's error queue (SYST:ERR?)."""
        out = []
        for _ in range(P.ERROR_QUEUE + 1):
            r = self._command("SYST:ERR?")
            code, _, msg = r.partition(",")
            if int(code) == 0:
                break
            out.append((int(code), msg.strip('"')))
        return out

    def status(self) -> dict:
        """Every setting and state, as applied by the firmware (SI units)."""
        doc = {"url": self.url, "idn": self.idn}
        for name, header in SETTINGS.items():
            doc[name] = self.query(header)
        doc["running"] = self._running_raw()
        doc["count"] = self.count()
        doc["time_s"] = self.time()
        return doc

    def _expect_ok(self, line: str) -> None:
        r = self._command(line)
        if r != P.OK:
            raise TriggerBoxError(f"{line}: unexpected reply {r!r}")


class _Lost(Exception):
    pass
