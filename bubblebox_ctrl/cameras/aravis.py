"""GigE Vision cameras through Aravis (PyGObject): discovery, opening, configuration with read-back, streaming.

Aravis is imported lazily (`_aravis()`), so the rest of bubblebox_ctrl works on a machine without it.
Units: exposure in seconds at this interface (Aravis/GenICam use microseconds), rates in Hz, timestamps in
nanoseconds as the camera reports them (`timestamp_ns`, camera clock) and host nanoseconds (`system_timestamp_ns`).

Identifiers: a camera is opened by its serial number, its Aravis device id (e.g. ``Aravis-Fake-A``), its IP
address or its physical (MAC) id; `resolve()` matches all of them against the discovered device list.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time

import numpy as np

from bubblebox_core.errors import HardwareError

GVSP_ID_MODULUS = 65535  # 16-bit GVSP block ids run 1..65535; 0 is reserved and skipped on wrap


class CameraError(HardwareError):
    """A camera could not be found, opened, configured or read; the message names the camera and the fix."""


class CameraNotFound(CameraError):
    pass


class FeatureUnsupported(CameraError):
    pass


class CameraLost(CameraError):
    """The camera stopped answering (control channel lost, or no frames within the timeout)."""


def _aravis():
    try:
        import gi
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as e:
        raise CameraError(f"Aravis 0.8 is not available from Python ({e}); install the Debian packages "
                          "gir1.2-aravis-0.8 and libgirepository1.0-dev and the 'cameras' extra (PyGObject)") \
            from None
    return Aravis


def _gerror_text(e) -> str:
    return getattr(e, "message", None) or str(e)


@dataclasses.dataclass(frozen=True)
class DeviceInfo:
    """One discovered device (Aravis device list)."""
    device_id: str
    serial: str
    address: str
    model: str
    vendor: str
    physical_id: str
    protocol: str

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def discover() -> list[DeviceInfo]:
    """All cameras Aravis finds (GigE Vision discovery on every interface, plus USB3 Vision)."""
    Aravis = _aravis()
    Aravis.update_device_list()
    out = []
    for i in range(Aravis.get_n_devices()):
        out.append(DeviceInfo(
            device_id=Aravis.get_device_id(i) or "", serial=Aravis.get_device_serial_nbr(i) or "",
            address=Aravis.get_device_address(i) or "", model=Aravis.get_device_model(i) or "",
            vendor=Aravis.get_device_vendor(i) or "", physical_id=Aravis.get_device_physical_id(i) or "",
            protocol=Aravis.get_device_protocol(i) or ""))
    return out


def resolve(ident: str, devices: list[DeviceInfo] | None = None) -> DeviceInfo:
    """The discovered device whose device id, serial number, IP address or physical id equals `ident`."""
    devices = discover() if devices is None else devices
    hits = [d for d in devices if ident in (d.device_id, d.serial, d.address, d.physical_id)]
    # physical ids can be shared (fake cameras all report 00:00:00:00:00:00): prefer the unique fields
    strict = [d for d in hits if ident in (d.device_id, d.serial, d.address)]
    hits = strict or hits
    if len(hits) == 1:
        return hits[0]
    known = ", ".join(f"{d.device_id} (serial {d.serial}, {d.address})" for d in devices) or "none"
    if not hits:
        raise CameraNotFound(f"camera {ident!r} not found; cameras found: {known}. Check the cable/power and "
                             "that the host has an address in the camera's subnet (`bubblebox-ctrl cameras`)")
    raise CameraNotFound(f"camera {ident!r} is ambiguous ({len(hits)} devices match); use the device id or "
                         f"the IP address instead. Cameras found: {known}")


@dataclasses.dataclass
class CameraSettings:
    """What to ask the camera for. None leaves the camera's current value.

    exposure_s: seconds; gain: the camera's Gain (dB) or GainRaw units; roi: (x, y, width, height) pixels;
    trigger: "Line0" (hardware line, any line name), "Software", or None for free-running at `frame_rate_hz`.
    """
    exposure_s: float | None = None
    gain: float | None = None
    pixel_format: str | None = None
    roi: tuple[int, int, int, int] | None = None
    trigger: str | None = "Software"
    frame_rate_hz: float | None = None
    auto_packet_size: bool = True


@dataclasses.dataclass
class Frame:
    """One received buffer. `frame_id` is the raw GVSP block id (16-bit, wraps); `image` is None if failed."""
    frame_id: int
    status: str
    timestamp_ns: int
    system_timestamp_ns: int
    width: int
    height: int
    pixel_format: str
    image: np.ndarray | None

    @property
    def ok(self) -> bool:
        return self.status == "SUCCESS" and self.image is not None


class FrameIdUnwrapper:
    """Unwraps 16-bit GVSP block ids (1..65535, 0 skipped) into a monotonically increasing count.

    64-bit (extended) ids above 65535 pass through unchanged. A backwards step is treated as a wrap only when
    the forward distance modulo 65535 is shorter than `max_jump`; otherwise it raises (the camera restarted).
    """

    def __init__(self, max_jump: int = 32768):
        self.max_jump = max_jump
        self._last_raw: int | None = None
        self._last: int | None = None
        self.extended = False

    def __call__(self, raw: int) -> int:
        raw = int(raw)
        if raw > 65535:
            self.extended = True
        if self._last is None:
            self._last_raw, self._last = raw, raw
            return raw
        if self.extended:
            step = raw - self._last_raw
        else:
            step = ((raw - 1) - (self._last_raw - 1)) % GVSP_ID_MODULUS
            if step > self.max_jump:  # an out-of-order (older) frame: negative step
                step -= GVSP_ID_MODULUS
        value = self._last + step
        if step > 0:
            self._last_raw, self._last = raw, value
        return value


_PIXEL_DTYPES = {"Mono8": (np.uint8, 1), "Mono16": (np.uint16, 1), "RGB8": (np.uint8, 3), "BGR8": (np.uint8, 3),
                 "BayerRG8": (np.uint8, 1), "BayerGR8": (np.uint8, 1), "BayerGB8": (np.uint8, 1),
                 "BayerBG8": (np.uint8, 1), "Mono10": (np.uint16, 1), "Mono12": (np.uint16, 1),
                 "BayerRG16": (np.uint16, 1), "BayerGR16": (np.uint16, 1), "BayerGB16": (np.uint16, 1),
                 "BayerBG16": (np.uint16, 1)}


def buffers_for_rate(rate_hz: float, payload_bytes: int, *, seconds: float = 1.0, minimum: int = 8,
                     max_bytes: int = 1 << 30) -> int:
    """Stream buffer count that holds `seconds` of frames at `rate_hz` (>= minimum, <= max_bytes of memory)."""
    n = max(minimum, int(math.ceil(rate_hz * seconds)))
    return int(max(minimum, min(n, max_bytes // max(1, payload_bytes))))


class GigECamera:
    """An opened Aravis camera. Use `open_camera(ident)`; `configure()` returns what the camera applied."""

    def __init__(self, info: DeviceInfo):
        Aravis = _aravis()
        self._Aravis = Aravis
        self.info = info
        self.ident = info.device_id
        try:
            self._cam = Aravis.Camera.new(info.device_id)
        except Exception as e:  # noqa: BLE001 - GLib.GError
            raise CameraNotFound(f"camera {info.device_id} ({info.address}) could not be opened: "
                                 f"{_gerror_text(e)}; is another program controlling it?") from None
        self._stream = None
        self._lock = threading.Lock()
        self.control_lost = threading.Event()
        self._payload = 0
        self.lost = False
        self.n_buffers = 0
        self.applied: dict = {}
        try:
            self._cam.get_device().connect("control-lost", lambda *_: self.control_lost.set())
        except Exception:  # noqa: BLE001 - not every device type has the signal
            pass

    # -- description
    @property
    def label(self) -> str:
        return f"{self.info.device_id} ({self.info.address or self.info.serial})"

    def has(self, feature: str) -> bool:
        try:
            return bool(self._cam.is_feature_available(feature))
        except Exception:  # noqa: BLE001
            return False

    def _call(self, what: str, fn, *a):
        try:
            with self._lock:
                return fn(*a)
        except Exception as e:  # noqa: BLE001 - GLib.GError from Aravis
            text = _gerror_text(e)
            if self.control_lost.is_set() or "timeout" in text.lower():
                self.lost = True
                raise CameraLost(f"camera {self.label}: {what} failed: {text}; the camera stopped answering "
                                 "(power, cable, or the camera process died)") from None
            raise CameraError(f"camera {self.label}: {what} failed: {text}") from None

    # -- configuration
    def configure(self, s: CameraSettings) -> dict:
        """Apply `s` and return the values read back from the camera (what it actually applied)."""
        c = self._cam
        A = self._Aravis
        self._call("set AcquisitionMode", c.set_acquisition_mode, A.AcquisitionMode.CONTINUOUS)
        if s.pixel_format is not None:
            avail = list(self._call("list pixel formats", c.dup_available_pixel_formats_as_strings) or [])
            if s.pixel_format not in avail:
                raise FeatureUnsupported(f"camera {self.label} has no pixel format {s.pixel_format!r}; "
                                         f"it offers {avail}")
            if s.pixel_format not in _PIXEL_DTYPES:
                raise FeatureUnsupported(f"pixel format {s.pixel_format!r} cannot be stored losslessly here; "
                                         f"choose one of {sorted(set(avail) & set(_PIXEL_DTYPES))}")
            self._call("set PixelFormat", c.set_pixel_format_from_string, s.pixel_format)
        if s.roi is not None:
            x, y, w, h = (int(v) for v in s.roi)
            wb, hb = self._call("read Width bounds", c.get_width_bounds), \
                self._call("read Height bounds", c.get_height_bounds)
            if not (wb[0] <= w <= wb[1] and hb[0] <= h <= hb[1]):
                raise FeatureUnsupported(f"camera {self.label}: ROI {w}x{h} outside the camera's range "
                                         f"width {wb[0]}..{wb[1]}, height {hb[0]}..{hb[1]}")
            self._call("set region", c.set_region, x, y, w, h)
        if s.exposure_s is not None:
            if not self._call("check exposure", c.is_exposure_time_available):
                raise FeatureUnsupported(f"camera {self.label} has no exposure time control")
            lo, hi = self._call("read exposure bounds", c.get_exposure_time_bounds)
            us = s.exposure_s * 1e6
            if not (lo <= us <= hi):
                raise FeatureUnsupported(f"camera {self.label}: exposure {s.exposure_s:g} s outside its range "
                                         f"{lo * 1e-6:g}..{hi * 1e-6:g} s")
            self._call("set exposure", c.set_exposure_time, us)
        if s.gain is not None:
            if not self._call("check gain", c.is_gain_available):
                raise FeatureUnsupported(f"camera {self.label} has no gain control")
            lo, hi = self._call("read gain bounds", c.get_gain_bounds)
            if not (lo <= s.gain <= hi):
                raise FeatureUnsupported(f"camera {self.label}: gain {s.gain:g} outside its range {lo:g}..{hi:g}")
            self._call("set gain", c.set_gain, float(s.gain))
        if s.trigger is None:
            self._call("clear triggers", c.clear_triggers)
            if s.frame_rate_hz is not None:
                if not self._call("check frame rate", c.is_frame_rate_available):
                    raise FeatureUnsupported(f"camera {self.label} cannot free-run at a set frame rate")
                self._call("set frame rate", c.set_frame_rate, float(s.frame_rate_hz))
        else:
            sources = list(self._call("list trigger sources", c.dup_available_trigger_sources) or [])
            if s.trigger not in sources:
                raise FeatureUnsupported(f"camera {self.label} has no trigger source {s.trigger!r}; "
                                         f"it offers {sources}")
            if s.trigger == "Software" and not self._call("check software trigger",
                                                          c.is_software_trigger_supported):
                raise FeatureUnsupported(f"camera {self.label} does not support software triggering")
            self._call(f"set trigger {s.trigger}", c.set_trigger, s.trigger)
        if s.auto_packet_size and self._call("check GigE", c.is_gv_device):
            try:  # largest packet the path carries (jumbo frames where the NIC allows): fewer packets to lose
                self._call("negotiate packet size", c.gv_auto_packet_size)
            except CameraError:
                pass
        self.applied = self.read_settings()
        return self.applied

    def read_settings(self) -> dict:
        """The camera's current settings, read back (SI units: exposure_s in seconds)."""
        c = self._cam
        reg = self._call("read region", c.get_region)
        out = {
            "device_id": self.info.device_id, "serial": self.info.serial, "address": self.info.address,
            "model": self.info.model, "vendor": self.info.vendor,
            "pixel_format": self._call("read PixelFormat", c.get_pixel_format_as_string),
            "roi": [int(reg.x), int(reg.y), int(reg.width), int(reg.height)],
            "width": int(reg.width), "height": int(reg.height),
        }
        if self._call("check exposure", c.is_exposure_time_available):
            out["exposure_s"] = self._call("read exposure", c.get_exposure_time) * 1e-6
        if self._call("check gain", c.is_gain_available):
            out["gain"] = float(self._call("read gain", c.get_gain))
            out["gain_feature"] = "Gain" if self.has("Gain") else "GainRaw"
        mode = self._string_or_none("TriggerMode")
        out["trigger_mode"] = mode
        out["trigger_source"] = self._string_or_none("TriggerSource") if mode == "On" else None
        if self._call("check frame rate", c.is_frame_rate_available):
            out["frame_rate_hz"] = float(self._call("read frame rate", c.get_frame_rate))
        if self._call("check GigE", c.is_gv_device):
            out["packet_size_bytes"] = int(self._call("read packet size", c.gv_get_packet_size))
        t = self.temperature_c()
        if t is not None:
            out["temperature_c"] = t
        return out

    _TRIGGER_FEATURES = ("TriggerSelector", "TriggerMode", "TriggerSource", "TriggerActivation")

    def trigger_state(self) -> dict:
        """The trigger features and the frame rate, to put back later with restore_trigger()."""
        c = self._cam
        state = {f: self._call(f"read {f}", c.get_string, f) for f in self._TRIGGER_FEATURES if self.has(f)}
        if self._call("check frame rate", c.is_frame_rate_available):
            state["frame_rate_hz"] = float(self._call("read frame rate", c.get_frame_rate))
        return state

    def restore_trigger(self, state: dict) -> list[str]:
        """Put trigger_state() back: the rate first (Aravis may switch the trigger off to set it), the mode last
        (source and edge in place when it turns on); read back, the features that differ, as sentences."""
        c = self._cam
        if "frame_rate_hz" in state:
            self._call("restore frame rate", c.set_frame_rate, state["frame_rate_hz"])
        for f in ("TriggerSelector", "TriggerSource", "TriggerActivation", "TriggerMode"):
            if f in state and self._call(f"read {f}", c.get_string, f) != state[f]:
                self._call(f"restore {f}", c.set_string, f, state[f])
        now = self.trigger_state()
        return [f"camera {self.label}: {k} is {now.get(k)!r}, was {v!r} (not restored)"
                for k, v in state.items() if k != "frame_rate_hz" and now.get(k) != v]

    def _string_or_none(self, feature):
        if not self.has(feature):
            return None
        return self._call(f"read {feature}", self._cam.get_string, feature)

    def temperature_c(self) -> float | None:
        for feat in ("DeviceTemperature", "SensorTemperature"):
            if self.has(feat):
                try:
                    return float(self._call(f"read {feat}", self._cam.get_float, feat))
                except CameraError:
                    return None
        return None

    # -- streaming
    def start(self, rate_hz: float, *, buffer_seconds: float = 1.0, packet_resend: bool = True) -> None:
        """Create the stream with a buffer pool holding `buffer_seconds` of frames and start acquisition."""
        A = self._Aravis
        self.stop()
        self._stream = None  # finalize an old stream first: it resets the camera's stream destination
        try:
            self._stream = self._cam.create_stream(None, None)
        except Exception as e:  # noqa: BLE001
            raise CameraError(f"camera {self.label}: could not open the stream: {_gerror_text(e)}") from None
        if self._stream is None:
            raise CameraError(f"camera {self.label}: could not open the stream channel")
        if isinstance(self._stream, getattr(A, "GvStream", ())):
            self._stream.set_property("packet-resend",
                                      A.GvStreamPacketResend.ALWAYS if packet_resend else A.GvStreamPacketResend.NEVER)
            try:
                self._stream.set_property("socket-buffer", A.GvStreamSocketBuffer.AUTO)
            except Exception:  # noqa: BLE001
                pass
        self._payload = int(self._call("read payload", self._cam.get_payload))
        self.n_buffers = buffers_for_rate(rate_hz, self._payload, seconds=buffer_seconds)
        for _ in range(self.n_buffers):
            self._stream.push_buffer(A.Buffer.new_allocate(self._payload))
        self._call("start acquisition", self._cam.start_acquisition)
        self._acquiring = True

    def stop(self) -> None:
        if self._stream is None or not getattr(self, "_acquiring", False) or self.lost:
            return
        self._acquiring = False
        try:
            with self._lock:
                self._cam.stop_acquisition()
        except Exception:  # noqa: BLE001 - a dead camera cannot be stopped; the stream is dropped anyway
            pass

    def software_trigger(self) -> None:
        self._call("software trigger", self._cam.software_trigger)

    def pop(self, timeout_s: float) -> Frame | None:
        """The next buffer from the stream (or None after `timeout_s`); the buffer is re-queued at once."""
        buf = self._stream.timeout_pop_buffer(max(1, int(timeout_s * 1e6)))
        if buf is None:
            return None
        try:
            status = buf.get_status().value_nick.upper().replace("-", "_")
        except AttributeError:
            status = str(buf.get_status())
        w = h = 0
        pf = ""
        image = None
        if status == "SUCCESS":  # a failed buffer has no valid image part (Aravis asserts on its size)
            w, h = int(buf.get_image_width()), int(buf.get_image_height())
            pf = self._pixel_format_name(int(buf.get_image_pixel_format()))
            image = _to_array(buf.get_data(), w, h, pf)
        frame = Frame(frame_id=int(buf.get_frame_id()), status=status, timestamp_ns=int(buf.get_timestamp()),
                      system_timestamp_ns=int(buf.get_system_timestamp()), width=w, height=h,
                      pixel_format=pf, image=image)
        self._stream.push_buffer(buf)
        return frame

    def _pixel_format_name(self, code: int) -> str:
        cache = getattr(self, "_pf_cache", None)
        if cache is None:
            cache = self._pf_cache = {}
        if code not in cache:
            try:
                cache[code] = self._cam.get_pixel_format_as_string()
            except Exception:  # noqa: BLE001
                cache[code] = f"0x{code:08x}"
        return cache[code]

    def stream_stats(self) -> dict:
        """Aravis stream counters: completed/failed buffers, missing and resent packets, underruns, bytes."""
        if self._stream is None:
            return {}
        out = {}
        for i in range(self._stream.get_n_infos()):
            name = self._stream.get_info_name(i)
            try:
                out[name] = int(self._stream.get_info_uint64(i))
            except Exception:  # noqa: BLE001 - double-typed infos
                try:
                    out[name] = float(self._stream.get_info_double(i))
                except Exception:  # noqa: BLE001
                    pass
        return out

    def close(self) -> None:
        if self.lost or self.control_lost.is_set():
            # a dead camera: stopping and finalizing would wait for GVCP timeouts (~10 s); keep the objects
            # referenced until the process exits instead
            _LOST_CAMERAS.append((self._cam, self._stream))
        else:
            self.stop()
        self._stream = None
        self._cam = None


_LOST_CAMERAS: list = []


def _to_array(data: bytes, w: int, h: int, pf: str) -> np.ndarray:
    dtype, ch = _PIXEL_DTYPES.get(pf, (None, None))
    if dtype is None:
        raise FeatureUnsupported(f"pixel format {pf!r} cannot be stored losslessly here")
    need = w * h * ch * np.dtype(dtype).itemsize
    arr = np.frombuffer(data, dtype=dtype, count=need // np.dtype(dtype).itemsize)
    arr = arr.reshape((h, w, ch) if ch > 1 else (h, w))
    if pf == "RGB8":
        arr = arr[:, :, ::-1]  # OpenCV stores BGR
    return np.ascontiguousarray(arr)


def open_camera(ident: str, devices: list[DeviceInfo] | None = None, *, retries: int = 1) -> GigECamera:
    """Open by serial number, device id, IP address or physical id (discovery retried `retries` times)."""
    last = None
    for attempt in range(retries + 1):
        try:
            info = resolve(ident, devices if attempt == 0 else None)
            return GigECamera(info)
        except CameraNotFound as e:
            last = e
            time.sleep(0.2)
    raise last
