"""Client of the trigger/LED box (firmware/PROTOCOL.md), opened from a pyserial URL.

    with TriggerBox("/dev/ttyUSB0") as box:          # or "socket://boxpc:7000", "rfc2217://boxpc:7000", a pty
        box.set_frequency(120)                        # returns the value the firmware applied
        box.set_led(width_s=2e-3, delay_s=-0.5e-3, on=True)
        box.set_burst(600); box.start()

The box speaks plain SCPI (silent settings, errors in the queue). Every line this client sends ends in `;*ESR?`,
so each one is confirmed: an error bit makes it read the queue and raise DeviceError naming the command, the PON
bit means the box reset (DTR on open, a brown-out, the watchdog) and lost its unsaved settings: the client says
so in `notes` and re-applies every setting asked for so far. Each setting is read back in the same line and
checked against the request (to the firmware's resolution). A lost port is reopened within reconnect_timeout,
then the settings are re-applied too. Units are SI (Hz, s, fraction).
"""
from __future__ import annotations

import re
import time

from bubblebox_core.errors import HardwareError, InputError
from bubblebox_ctrl.trigger import protocol as P
from bubblebox_ctrl.units import parse_quantity

SETTINGS = P.SETTINGS          # setting name -> protocol header (generated from firmware/protocol.toml)
_ERR_BITS = P.ESR["CME"] | P.ESR["EXE"] | P.ESR["DDE"] | P.ESR["QYE"]
_ENTRY = re.compile(r'^(-?\d+),"(.*)"$')
_WRITE_TIMEOUT = 2.0


class TriggerBoxError(HardwareError):
    """The box is missing, silent, not a Bubble Box trigger box, or did not apply a setting."""


class DeviceError(TriggerBoxError):
    """The firmware queued an error for a command: `code`, `message` (SYST:ERR?)."""

    def __init__(self, command: str, code: int, message: str):
        self.command, self.code, self.message = command, code, message
        super().__init__(f"{command!r} refused by the trigger box: {code} {message}")


class SettingsRefused(TriggerBoxError):
    """`apply` could not apply every setting: none of them stays changed (or `unrestored` says which do)."""

    def __init__(self, refused: dict, unrestored: dict):
        self.refused, self.unrestored = refused, unrestored   # header -> DeviceError / header -> value in effect
        parts = [f"{h} {e.code} {e.message}" for h, e in refused.items()]
        msg = "refused by the trigger box: " + "; ".join(parts)
        if unrestored:
            msg += "; could not restore " + ", ".join(f"{h} (now {v!r})" for h, v in unrestored.items())
        else:
            msg += "; nothing was changed"
        super().__init__(msg)


class _Trouble(TriggerBoxError):
    """A line without its confirmation; recovered inside the client (a TriggerBoxError should one escape)."""


class _Reset(_Trouble):
    def __str__(self):
        return f"the box reset during {self.args[0]!r}" if self.args else "the box reset"


class _Lost(_Trouble):
    pass


class _NoReply(_Trouble):
    def __str__(self):
        got = self.args[0] if self.args else b""
        return f"no complete reply (got {got!r})" if got else "no reply"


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


def open_port(url: str, timeout: float):
    """pyserial port for `url`, with a write timeout where the transport has one (not rfc2217://)."""
    import serial

    # pyserial's RFC 2217 client raises NotImplementedError("write_timeout is currently not supported")
    wt = None if url.lower().startswith("rfc2217://") else _WRITE_TIMEOUT
    try:
        try:
            return serial.serial_for_url(url, baudrate=P.BAUD, timeout=timeout, write_timeout=wt)
        except NotImplementedError:  # another transport without one
            return serial.serial_for_url(url, baudrate=P.BAUD, timeout=timeout)
    except (serial.SerialException, ValueError, OSError) as e:
        raise TriggerBoxError(f"cannot open the trigger box at {url}: {e}") from None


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
        self.notes: list[str] = []            # resets seen and what was done about them
        self.stale_errors: list[tuple[int, str]] = []   # queued in the box before this client
        self.power_on: str | None = None      # the latest -500 entry (reset cause, configuration source)
        self.wanted: dict[str, object] = {}   # header -> value asked for (re-applied after a reset/reconnect)
        self.resets = 0
        self.ser = open_port(url, timeout)
        for attempt in range(3):       # a reset while connecting (DTR, power): ask again
            try:
                self._sync(first=True)
                break
            except (_Reset, _NoReply) as e:
                if attempt == 2:
                    self.close()
                    raise TriggerBoxError(f"the trigger box at {url} did not answer while connecting "
                                          f"({e or 'no reply'})") from None
            except _Lost as e:
                self.close()
                raise TriggerBoxError(f"lost the trigger box at {url} while connecting: {e}") from None
            except TriggerBoxError:
                self.close()
                raise

    # -- wire
    def _write(self, data: bytes) -> None:
        import serial

        try:
            self.ser.write(data)
        except (serial.SerialException, OSError) as e:   # SerialTimeoutException included
            raise _Lost(str(e)) from None

    def _readline(self, timeout: float | None = None) -> str:
        """Next response line (event lines go to `events`); _NoReply on timeout, _Lost on a dead port."""
        import serial

        old = self.ser.timeout
        try:
            if timeout is not None:
                self.ser.timeout = timeout
            while True:
                raw = self.ser.readline()
                if not raw.endswith(b"\n"):
                    raise _NoReply(raw)
                # XON/XOFF bytes appear when a previous user left SYST:COMM:SER:PACE XON on
                line = raw.decode("ascii", "replace").replace("\x11", "").replace("\x13", "").strip("\r\n")
                if line.startswith(P.EVENT_PREFIX):
                    self.events.append(line)
                    continue
                return line
        except (serial.SerialException, OSError, TypeError, AttributeError) as e:
            raise _Lost(str(e) or type(e).__name__) from None
        finally:
            if timeout is not None and self.ser is not None:
                try:
                    self.ser.timeout = old
                except Exception:  # noqa: BLE001 - the port died meanwhile: reported by the caller
                    pass

    def _exchange(self, line: str, timeout: float | None = None) -> str:
        """Send `line;*ESR?`; the responses before the ESR value. _Reset on PON, DeviceError on an error bit."""
        self._write(line.encode("ascii") + b";*ESR?\n")
        r = self._readline(timeout)
        head, _, esr_text = r.rpartition(";")
        try:
            esr = int(esr_text)
        except ValueError:
            raise _NoReply(r.encode()) from None   # a torn or stray line: resynchronise
        if esr & P.ESR["PON"]:
            raise _Reset(line)
        if esr & _ERR_BITS:
            errs = self._drain()
            code, msg = errs[0] if errs else (0, "error bit without a queued error")
            raise DeviceError(line, code, msg)
        return head

    def _drain(self) -> list[tuple[int, str]]:
        """Read the error queue empty (SYST:ERR?)."""
        out = []
        for _ in range(P.ERROR_QUEUE + 2):
            self._write(b"SYST:ERR?\n")
            m = _ENTRY.match(self._readline())
            if not m:
                raise _NoReply(b"SYST:ERR?")
            if int(m[1]) == 0:
                break
            out.append((int(m[1]), m[2]))
        return out

    def _take_queue(self, first: bool) -> None:
        for code, msg in self._drain():
            if code == -500:
                self.power_on = msg
            elif first:
                self.stale_errors.append((code, msg))
            else:
                self.notes.append(f"after the reset the box reported {code} {msg}")

    def _sync(self, first: bool = False) -> None:
        """After open or reset: find our firmware (asking until a bootloader is done), clear PON, read the queue."""
        deadline = time.monotonic() + (self.boot_wait if first else 1.0)
        seen = None
        tries = 0
        while True:
            last = time.monotonic() >= deadline     # one more try with the full timeout after boot_wait
            self._write(b"\n*IDN?;*ESR?\n")         # the LF ends a partial line left in the firmware
            tries += 1
            try:
                while True:
                    r = self._readline(self.timeout if last else min(self.timeout, 0.5))
                    idn, _, esr = r.rpartition(";")
                    if idn.startswith(P.IDN_MANUFACTURER + ",") and esr.isdigit():
                        break
                    seen = r or seen
                break
            except _NoReply:
                if not last:
                    continue
                if seen is not None:
                    raise TriggerBoxError(f"{self.url} is not a Bubble Box trigger box: *IDN? answered "
                                          f"{seen!r} (expected {P.IDN_MANUFACTURER},{P.IDN_MODEL},...)") from None
                raise TriggerBoxError(f"no reply from the trigger box at {self.url} within {self.timeout:g} s: "
                                      "is it powered, the right port, 115200 baud?") from None
        if tries > 1:
            # the earlier tries of this loop (sent while the box was still booting) may be answered too, right
            # behind the reply just taken: read them off, or the next exchange would take one as its reply
            self._skip_replies(max(0.2, self.timeout / 2))
        parts = idn.split(",")
        if len(parts) < 4 or parts[1] != P.IDN_MODEL:
            raise TriggerBoxError(f"{self.url} is not a Bubble Box trigger box: *IDN? answered {idn!r} "
                                  f"(expected {P.IDN_MANUFACTURER},{P.IDN_MODEL},...)")
        self.idn = idn
        if self.check_protocol:
            prot = self._exchange("SYST:PROT?")
            want = f"{P.PROTOCOL_VERSION},{P.SPEC_HASH}"
            if prot != want:
                raise TriggerBoxError(f"{self.url}: firmware speaks protocol {prot!r}, this client {want!r}: "
                                      "flash the firmware built from the same firmware/protocol.toml")
        if not first and int(esr) & P.ESR["PON"]:
            self.resets += 1
        self._take_queue(first)

    def _skip_replies(self, quiet_s: float) -> None:
        """Read and drop response lines until none comes for `quiet_s`."""
        while True:
            try:
                self._readline(quiet_s)
            except _NoReply:
                return

    # -- recovery
    def _call(self, line: str, *, timeout: float | None = None, on_reset=None) -> str:
        """`_exchange` with recovery (see `_recover`); after a recovery `on_reset`, if given, decides: it returns
        True to send `line` again (the default)."""
        last = None
        for _ in range(4):
            try:
                return self._exchange(line, timeout)
            except _Trouble as e:
                last = e
                try:
                    self._recover(e, line)
                except _Trouble as again:    # trouble while recovering: the next round starts over
                    last = again
                    continue
            if on_reset is not None and not on_reset():
                return ""
        raise TriggerBoxError(f"{self.url}: no confirmed reply to {line!r} after 4 tries ({last})")

    def _recover(self, e: _Trouble, line: str) -> None:
        """A reset re-applies the wanted settings, a silent box is probed (reset or gone), a lost port reopened."""
        if isinstance(e, _Lost):
            self._reconnect(str(e))
        elif isinstance(e, _Reset) or self._probe():
            self._recover_reset(line)

    def _probe(self) -> bool:
        """The box did not answer: True if it reset meanwhile (PON), TriggerBoxError if it is gone."""
        try:
            self._write(b"\n*IDN?;*ESR?\n")
            deadline = time.monotonic() + 3 * self.timeout + 1.0
            while time.monotonic() < deadline:
                r = self._readline(self.timeout)
                idn, _, esr = r.rpartition(";")
                if idn.startswith(P.IDN_MANUFACTURER + ",") and esr.isdigit():
                    return bool(int(esr) & P.ESR["PON"])
        except _NoReply:
            pass
        except _Lost as e:
            self._reconnect(str(e))
            return True
        raise TriggerBoxError(f"no reply from the trigger box at {self.url} within {self.timeout:g} s: "
                              "was it unplugged or switched off?")

    def _recover_reset(self, line: str) -> None:
        self.resets += 1
        self.notes.append(f"the trigger box reset (power-on) around {line!r}: its unsaved settings were lost; "
                          f"re-applying {len(self.wanted)} setting(s)")
        self._take_queue(first=False)
        self._reapply()

    def _reconnect(self, why: str) -> None:
        """Reopen the port (unplugged and plugged back), wait for the box, re-apply the wanted settings."""
        self.close()
        deadline = time.monotonic() + self.reconnect_timeout
        last = why
        while time.monotonic() < deadline:
            try:
                self.ser = open_port(self.url, self.timeout)
                self._sync(first=False)
                self.notes.append(f"lost the port ({why}); reconnected, re-applying {len(self.wanted)} setting(s)")
                self._reapply()
                return
            except (TriggerBoxError, _Lost, _NoReply, _Reset) as e:
                last = str(e)
                self.close()
                time.sleep(0.2)
        raise TriggerBoxError(f"lost the trigger box at {self.url} ({why}) and it did not come back within "
                              f"{self.reconnect_timeout:g} s: {last}")

    def _reapply(self) -> None:
        for header, value in list(self.wanted.items()):
            self._set_once(header, value)

    def close(self) -> None:
        if self.ser is not None:
            try:
                self.ser.close()
            except Exception:  # noqa: BLE001 - the port is gone anyway
                pass
            self.ser = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    # -- generic
    def command(self, line: str, timeout: float | None = None) -> str:
        """Send a raw protocol line (e.g. 'TRIG:FREQ 120' or 'TRIG:FREQ?'); its responses ('' for none), or
        DeviceError for the first error it queued."""
        return self._call(line, timeout=timeout)

    def query(self, header: str):
        cmd = P.COMMANDS[header]
        return _decode(self._call(f"{header}?"), cmd.type)

    def _set_once(self, header: str, value):
        """One setting and its read-back in one line; no recovery (a reset raises _Reset)."""
        cmd = P.COMMANDS[header]
        applied = _decode(self._exchange(f"{header} {format_value(value, cmd.type)};:{header}?"), cmd.type)
        if cmd.type in ("frequency", "time", "fraction"):
            tol = (cmd.resolution or 0.0) * 0.51 + 1e-12
            if abs(applied - float(value)) > tol:
                raise TriggerBoxError(f"{header}: asked {value!r}, the box applied {applied!r}")
        elif applied != (bool(value) if cmd.type == "bool" else value):
            raise TriggerBoxError(f"{header}: asked {value!r}, the box applied {applied!r}")
        return applied

    def _set(self, header: str, value, remember: bool = True):
        last = None
        for _ in range(4):
            try:
                applied = self._set_once(header, value)
                break
            except _Trouble as e:
                last = e
                try:
                    self._recover(e, f"{header} {value!r}")
                except _Trouble as again:
                    last = again
        else:
            raise TriggerBoxError(f"{self.url}: {header} {value!r} not confirmed after 4 tries ({last})")
        if remember:
            self.wanted[header] = value
        return applied

    def header_of(self, name: str) -> str:
        header = SETTINGS.get(name, name)
        if header not in P.COMMANDS or P.COMMANDS[header].kind != "both":
            raise TriggerBoxError(f"unknown setting {name!r}; settings are {', '.join(SETTINGS)}")
        return header

    def set(self, name: str, value):
        """Set a setting by name (SETTINGS) or header; returns the applied value."""
        return self._set(self.header_of(name), value)

    def apply(self, values: dict) -> dict:
        """Several settings (name or header -> value), all or none: the order is found by retrying what the
        firmware refused as a combination (-221); if some stay refused, the others are put back as they were
        (SettingsRefused). Returns header -> applied value."""
        todo = {self.header_of(n): v for n, v in values.items()}
        before = {h: self.query(h) for h in todo}
        wanted_before = dict(self.wanted)
        applied: dict = {}
        refused: dict = {}
        while todo:
            n = len(todo)
            refused = {}
            for h, v in list(todo.items()):
                try:
                    applied[h] = self._set(h, v)
                    del todo[h]
                except DeviceError as e:
                    refused[h] = e
            if len(todo) == n:                     # a pass without progress: these stay refused
                break
        if not todo:
            return applied
        unrestored = self.restore({h: before[h] for h in applied})
        self.wanted = wanted_before
        for h, v in unrestored.items():
            self.wanted[h] = v
        raise SettingsRefused(refused, unrestored)

    def restore(self, values: dict) -> dict:
        """Put settings (header -> value) back, retrying refused combinations, without making them wanted;
        header -> value in effect for those it could not."""
        todo = dict(values)
        while todo:
            progress = False
            for h, v in list(todo.items()):
                try:
                    self._set(h, v, remember=False)
                    del todo[h]
                    progress = True
                except DeviceError:
                    pass
            if not progress:
                break
        return {h: self.query(h) for h in todo}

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
        """TRIG:STAR with the wanted settings; after a reset during it: stop, re-apply, start again."""
        def again():
            self._call("TRIG:STOP;*WAI", timeout=5.0)
            return True
        self._call("TRIG:STAR", on_reset=again)

    def stop(self) -> None:
        self._call("TRIG:STOP")

    def flash(self) -> None:
        self._call("SYNC:FLAS")

    def save(self) -> None:
        self._call("SYST:SAVE", timeout=max(self.timeout, 2.0))

    def reset_settings(self) -> None:
        """*RST: defaults (EEPROM untouched); forgets the wanted settings."""
        self.wanted.clear()
        self._call("*RST")

    def running(self) -> bool:
        return self._running_raw()

    def count(self) -> int:
        return int(float(self._call("TRIG:COUN?")))

    def last_frame(self) -> tuple[int, float]:
        """(frame count, timestamp s) of the latest trigger, read atomically: pair camera frames by this."""
        c, t = self._call("TRIG:LAST?").split(",")
        return int(float(c)), float(t)

    def time(self) -> float:
        return float(self._call("SYST:TIME?"))

    def wait_complete(self, timeout: float = 10.0) -> None:
        """Block until every setting is in effect and a requested stop or burst has completed (*OPC?)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._call("*OPC?", timeout=5.0).strip() == "1" and not self._running_raw():
                return
            time.sleep(0.05)
        raise TriggerBoxError(f"{self.url}: not complete after {timeout:g} s")

    def _running_raw(self) -> bool:
        return self._call("TRIG:STAT?").strip() in ("1", "ON")

    def errors(self) -> list[tuple[int, str]]:
        """Errors queued in the firmware: those found at connect (stale_errors, then forgotten) and any since."""
        out, self.stale_errors = self.stale_errors, []
        try:
            out += [(c, m) for c, m in self._drain() if c != -500]
        except _NoReply:
            raise TriggerBoxError(f"no reply from the trigger box at {self.url} to SYST:ERR?") from None
        except _Lost as e:
            raise TriggerBoxError(f"lost the trigger box at {self.url}: {e}") from None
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
