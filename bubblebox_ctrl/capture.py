"""Synchronized stereo capture from GigE cameras into a crash-safe session (docs/capture.md).

Pairing (never by arrival order): every frame gets a trigger index, and frames with the same index in all
cameras are one synchronized set (the session's `frame` number).

- ``software`` trigger: the host triggers every camera, lock-step (trigger k is sent once each camera has
  delivered frame k-1 or timed out). Index = unwrapped GVSP frame id minus the id of the camera's first frame,
  which is the answer to trigger 0 (the capture waits for it before going on). A frame lost in transport still
  consumes its id, so the index of every later frame stays right.
- ``free-run`` / hardware trigger at a known rate: index = round((camera timestamp - T0) / period) with T0 the
  first timestamp of the first camera; valid when the cameras' clocks share a time base (PTP-synchronized
  cameras, or the fake cameras, which all read the host clock). The frame-id sequence is checked against the
  index sequence: ids lost in transport and triggers the camera never answered are both reported.

Frames that arrive but fail (missing packets) are reported with their index and not written. Per-frame metadata
goes into `cam*/frames.jsonl` through SessionWriter; the manifest's `meta.capture` holds the final report.
"""
from __future__ import annotations

import dataclasses
import queue
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from bubblebox_core.errors import HardwareError
from bubblebox_core.session import CameraInfo, SessionWriter
from bubblebox_ctrl.board_feedback import Coverage
from bubblebox_ctrl.cameras.aravis import (
    CameraError,
    CameraLost,
    CameraSettings,
    FrameIdUnwrapper,
    GigECamera,
    discover,
    open_camera,
)
from bubblebox_ctrl.trigger.box import TriggerBox, TriggerBoxError

FIRST_FRAME_TIMEOUT_S = 5.0


class CaptureError(HardwareError):
    """Capture could not start (bad options, cameras disagree); nothing was recorded beyond what is reported."""


@dataclasses.dataclass
class CaptureOptions:
    """Capture request. exposure_s in seconds; rate_hz in Hz; roi = (x, y, width, height) in pixels.

    trigger: "software", "free-run", or a pyserial URL of the trigger box (hardware trigger on Line0).
    """
    cameras: list[str]
    out: Path
    frames: int
    trigger: str = "software"
    rate_hz: float = 10.0
    exposure_s: float | None = None
    gain: float | None = None
    pixel_format: str | None = "Mono8"
    roi: tuple[int, int, int, int] | None = None
    target: str | None = None
    png_compression: int = 1
    frame_timeout_s: float | None = None
    trigger_line: str = "Line0"
    medium: str = "water"
    durable: bool = True
    buffer_seconds: float = 1.0
    image_format: str = "png"

    @property
    def ext(self) -> str:
        return "." + self.image_format
    def timeout_s(self) -> float:
        return self.frame_timeout_s if self.frame_timeout_s else max(1.0, 20.0 / self.rate_hz)

    @property
    def mode(self) -> str:
        return self.trigger if self.trigger in ("software", "free-run") else "hardware"


@dataclasses.dataclass
class _CamState:
    name: str
    cam: GigECamera
    unwrap: FrameIdUnwrapper = dataclasses.field(default_factory=FrameIdUnwrapper)
    base_id: int | None = None
    received: int = 0
    failed: list = dataclasses.field(default_factory=list)        # indices of failed buffers (+ status)
    written: set = dataclasses.field(default_factory=set)
    seen: set = dataclasses.field(default_factory=set)
    out_of_range: int = 0
    duplicates: list = dataclasses.field(default_factory=list)
    id_gaps: list = dataclasses.field(default_factory=list)       # (after frame index, ids skipped)
    max_index: int = -1
    last_arrival: float = 0.0
    last_id: int | None = None
    last_index: int | None = None
    max_residual: float = 0.0
    silent_triggers: int = 0
    t0_ns: float | None = None
    writer_dropped: list = dataclasses.field(default_factory=list)
    error: str | None = None
    temperature_c: float | None = None
    cond: threading.Condition = dataclasses.field(default_factory=threading.Condition)


class StereoCapture:
    """Capture `opts.frames` synchronized sets from `opts.cameras` into the session `opts.out`.

    `on_frame(index, {camera: bool})` is called once per complete set written (for progress);
    `on_board(index, found, coverage)` once per set checked by the board finder (when `opts.target`).
    """

    def __init__(self, opts: CaptureOptions, *, on_progress: Callable[[int], None] | None = None,
                 on_board: Callable[[int, dict, dict], None] | None = None):
        if opts.frames < 1:
            raise CaptureError("--frames must be at least 1")
        if opts.rate_hz <= 0:
            raise CaptureError("--rate must be positive (Hz)")
        if opts.image_format not in ("png", "pgm", "tiff"):
            raise CaptureError(f"--image-format {opts.image_format!r}: choose png, pgm or tiff (all lossless)")
        t = opts.trigger
        if opts.mode == "hardware" and not ("://" in t or t.startswith("/") or t.upper().startswith("COM")):
            raise CaptureError(f"--trigger {t!r}: use 'software', 'free-run', or the trigger box's pyserial URL "
                               "(/dev/ttyUSB0, socket://host:port, loop://)")
        if len(set(opts.cameras)) != len(opts.cameras) or not opts.cameras:
            raise CaptureError(f"--cameras needs distinct camera ids, got {opts.cameras}")
        self.opts = opts
        self.on_progress = on_progress
        self.on_board = on_board
        self._stop = threading.Event()
        self._fatal: str | None = None
        self._t0_ns: int | None = None
        self._t0_ready = threading.Event()
        self._lock = threading.Lock()
        self._complete_sets = 0
        self.states: list[_CamState] = []
        self.writer: SessionWriter | None = None
        self._board_q: queue.Queue | None = None
        self._settle_until = 0.0
        self._latest: dict = {}  # (index, camera) -> image, for the board finder

    # ------------------------------------------------------------------ public
    def run(self) -> dict:
        o = self.opts
        box = None
        if o.mode == "hardware":
            box_cls = _trigger_box_class()  # raises CaptureError before any camera is touched
        finder = None
        if o.target:
            from bubblebox_ctrl.board_feedback import BoardFinder
            finder = BoardFinder(o.target)
        if (Path(o.out) / "session.json").exists():
            raise CaptureError(f"{Path(o.out) / 'session.json'}: a session already exists here; choose another "
                               "--out folder or remove it first")
        devices = discover()
        cams = []
        saved = []
        self.restore_problems: list[str] = []
        try:
            for ident in o.cameras:
                cams.append(open_camera(ident, devices))
                saved.append(_camera_trigger_state(cams[-1]))
            settings = CameraSettings(exposure_s=o.exposure_s, gain=o.gain, pixel_format=o.pixel_format,
                                      roi=o.roi, trigger={"software": "Software", "free-run": None}.get(
                                          o.mode, o.trigger_line), frame_rate_hz=o.rate_hz)
            applied = [c.configure(settings) for c in cams]
            infos = [CameraInfo(f"cam{i}", a["width"], a["height"], a["pixel_format"], serial=c.info.serial or None,
                                model=c.info.model or None) for i, (c, a) in enumerate(zip(cams, applied))]
            self.states = [_CamState(f"cam{i}", c) for i, c in enumerate(cams)]
            meta = {"trigger": {"mode": o.mode, "source": o.trigger, "rate_hz": o.rate_hz,
                                "line": o.trigger_line if o.mode == "hardware" else None},
                    "requested": {"frames": o.frames, "exposure_s": o.exposure_s, "gain": o.gain,
                                  "pixel_format": o.pixel_format, "roi": list(o.roi) if o.roi else None},
                    "applied": {f"cam{i}": a for i, a in enumerate(applied)},
                    "camera_ids": {f"cam{i}": ident for i, ident in enumerate(o.cameras)},
                    "target": o.target}
            if o.mode == "hardware":
                box = _open_trigger_box(box_cls, o.trigger)
            self.writer = SessionWriter(o.out, infos, source="capture", medium=o.medium, meta=meta,
                                        durable=o.durable)
            try:
                return self._run_streams(applied, finder, box)
            finally:
                box = None                              # _run_streams stopped, restored and closed it
        finally:
            if box is not None:                         # opened, but the streams never ran
                self.restore_problems += _stop_trigger_box(box, None)
            for c, state in zip(cams, saved):           # after errors and Ctrl-C too
                self.restore_problems += _restore_camera_trigger(c, state)
            for c in cams:
                c.close()

    # ------------------------------------------------------------------ internals
    def _run_streams(self, applied, finder, box) -> dict:
        o = self.opts
        writer_qs = [queue.Queue(maxsize=max(16, int(o.rate_hz * 2))) for _ in self.states]
        threads = []
        if finder is not None:
            self._board_q = queue.Queue(maxsize=8)
            threads.append(threading.Thread(target=self._board_loop, args=(finder, applied), daemon=True,
                                            name="board"))
        for st, q in zip(self.states, writer_qs):
            threads.append(threading.Thread(target=self._write_loop, args=(st, q, applied), daemon=True,
                                            name=f"write-{st.name}"))
            threads.append(threading.Thread(target=self._receive_loop, args=(st, q), daemon=True,
                                            name=f"recv-{st.name}"))
        error = None
        box_saved = None
        t_start = time.monotonic()
        try:
            for st in self.states:
                st.cam.start(o.rate_hz, buffer_seconds=o.buffer_seconds)
                st.last_arrival = time.monotonic()
            # free-run/hardware: ignore the first frames (a camera may still run at its old rate/phase)
            self._settle_until = time.monotonic() + (0.3 + 2.0 / o.rate_hz if o.mode == "free-run" else 0.0)
            for t in threads:
                t.start()
            if o.mode == "software":
                self._software_loop()
            else:
                if box is not None:
                    box_saved = _box_train(box)
                    _start_trigger_box(box, o.rate_hz, o.frames)
                self._wait_timestamped()
        except CameraError as e:
            error = str(e)
        except KeyboardInterrupt:
            error = "interrupted by the user (Ctrl-C)"
        except HardwareError as e:                  # the trigger box refused, was lost or kept resetting
            error = str(e)
        finally:
            if box is not None:
                self.restore_problems += _stop_trigger_box(box, box_saved)
            self._drain(error)
            for st in self.states:
                st.cam.stop()
            time.sleep(0.05)
            self._stop.set()
            started = [t for t in threads if t.ident is not None]
            for t in started:
                if t.name.startswith("recv"):
                    t.join(timeout=5)
            for t, q in zip([t for t in threads if t.name.startswith("write")], writer_qs):
                if t.ident is not None:
                    q.put(None)
                    t.join()
            if self._board_q is not None:
                for t in started:
                    if t.name == "board":
                        self._board_q.put(None)
                        t.join(timeout=30)
        error = error or self._fatal or next((s.error for s in self.states if s.error), None)
        elapsed = time.monotonic() - t_start
        report = self._report(error, elapsed)
        self.writer.set_meta(capture=report)
        self.writer.close("aborted" if error else "complete", error=error)
        return report

    def _drain(self, error, drain_s: float = 1.0) -> None:
        """Give late buffers (failed frames are delivered after the packet timeout) time to arrive."""
        if error:
            return
        want = set(range(self.opts.frames))
        deadline = time.monotonic() + drain_s
        while time.monotonic() < deadline and not all(want <= st.seen for st in self.states):
            time.sleep(0.02)

    def _poll_temperatures(self) -> None:
        """Read camera temperatures about once a second (cameras without a sensor are skipped)."""
        now = time.monotonic()
        if now - getattr(self, "_last_temp", 0.0) < 1.0:
            return
        self._last_temp = now
        for st in self.states:
            if getattr(st, "has_temperature", True):
                t = st.cam.temperature_c()
                st.has_temperature = t is not None
                st.temperature_c = t

    def _software_loop(self) -> None:
        o = self.opts
        period = 1.0 / o.rate_hz
        t_next = time.monotonic()
        for k in range(o.frames):
            if self._fatal:
                raise CameraLost(self._fatal)
            now = time.monotonic()
            if t_next > now:
                time.sleep(t_next - now)
            t_next = max(t_next + period, time.monotonic())
            self._poll_temperatures()
            for st in self.states:
                st.cam.software_trigger()
            timeout = (o.frame_timeout_s or FIRST_FRAME_TIMEOUT_S) if k == 0 else o.timeout_s()
            for st in self.states:
                self._wait_for(st, k, timeout)

    def _wait_for(self, st: _CamState, k: int, timeout: float) -> None:
        """Lock-step: wait until `st` delivered (or failed) frame k; two silent triggers in a row = lost."""
        deadline = time.monotonic() + timeout
        with st.cond:
            while st.max_index < k and not self._fatal:
                left = deadline - time.monotonic()
                if left <= 0 or st.cam.control_lost.is_set():
                    break
                st.cond.wait(min(left, 0.1))
        if st.max_index >= k:
            st.silent_triggers = 0
            return
        st.silent_triggers += 1
        if k == 0:
            raise CameraLost(f"camera {st.cam.label} ({st.name}) delivered no frame within "
                             f"{timeout:g} s of the first trigger; check its trigger source and stream")
        if st.cam.control_lost.is_set() or st.silent_triggers >= 2:
            raise CameraLost(f"camera {st.cam.label} ({st.name}) stopped delivering frames after frame "
                             f"{st.max_index} (nothing for {time.monotonic() - st.last_arrival:.1f} s, "
                             f"{st.silent_triggers} triggers unanswered)")

    def _wait_timestamped(self) -> None:
        o = self.opts
        deadline = time.monotonic() + FIRST_FRAME_TIMEOUT_S + o.frames / o.rate_hz + o.timeout_s()
        while True:
            if self._fatal:
                raise CameraLost(self._fatal)
            if all(st.max_index >= o.frames - 1 for st in self.states):
                return
            now = time.monotonic()
            for st in self.states:
                waited = now - st.last_arrival
                first = st.received == 0
                limit = (o.frame_timeout_s or FIRST_FRAME_TIMEOUT_S) if first else o.timeout_s()
                if st.cam.control_lost.is_set() or waited > limit:
                    if first:
                        raise CameraLost(f"camera {st.cam.label} ({st.name}) delivered no frame within "
                                         f"{limit:g} s of the start; check its trigger source "
                                         f"{o.trigger_line if o.mode == 'hardware' else ''} and the trigger wiring")
                    raise CameraLost(f"camera {st.cam.label} ({st.name}) stopped delivering frames after frame "
                                     f"{st.max_index} (nothing for {limit:g} s)")
            if now > deadline:
                return
            self._poll_temperatures()
            time.sleep(0.02)

    def _index_of(self, st: _CamState, frame) -> tuple[int | None, int]:
        o = self.opts
        count = st.unwrap(frame.frame_id)
        if o.mode == "software":
            if st.base_id is None:
                st.base_id = count
            return count - st.base_id, count
        if time.monotonic() < self._settle_until:
            return None, count  # frames still at the old rate right after start: not part of the capture
        period_ns = 1e9 / o.rate_hz
        if st.t0_ns is None:
            if st is self.states[0]:
                self._t0_ns, self._host0_ns = frame.timestamp_ns, frame.system_timestamp_ns
                self._t0_ready.set()
            else:
                while not self._t0_ready.wait(0.05):
                    if self._stop.is_set():
                        return None, count
            if o.mode == "free-run":  # one clock for all cameras (PTP / the fakes' host clock)
                st.t0_ns = self._t0_ns
            else:  # hardware trigger: every camera has its own clock; anchor on its first frame and place
                # that frame by host arrival time relative to camera 0's first frame
                st.t0_ns = frame.timestamp_ns - round((frame.system_timestamp_ns - self._host0_ns) / period_ns) \
                    * period_ns
        x = (frame.timestamp_ns - st.t0_ns) / period_ns
        idx = int(round(x))
        st.max_residual = max(st.max_residual, abs(x - idx))
        if st.last_id is not None and st.last_index is not None and idx > st.last_index:
            id_step, idx_step = count - st.last_id, idx - st.last_index
            if id_step != idx_step:
                st.id_gaps.append({"after_frame": st.last_index, "index_step": idx_step, "id_step": id_step})
        if st.last_index is None or idx > st.last_index:
            st.last_id, st.last_index = count, idx
        return idx, count

    def _receive_loop(self, st: _CamState, q: queue.Queue) -> None:
        o = self.opts
        try:
            while not self._stop.is_set():
                frame = st.cam.pop(0.05)
                if frame is None:
                    continue
                now = time.monotonic()
                idx, _ = self._index_of(st, frame)
                if idx is None:
                    continue
                with st.cond:
                    st.received += 1
                    st.last_arrival = now
                    if idx > st.max_index:
                        st.max_index = idx
                    st.cond.notify_all()
                if idx < 0 or idx >= o.frames:
                    st.out_of_range += 1
                    continue
                if idx in st.seen:
                    st.duplicates.append(idx)
                    continue
                st.seen.add(idx)
                if not frame.ok:
                    st.failed.append({"frame": idx, "status": frame.status, "frame_id": frame.frame_id})
                    continue
                try:
                    q.put_nowait((idx, frame))
                except queue.Full:  # the disk/encoder cannot keep up: drop here, never stall the stream
                    st.writer_dropped.append(idx)
        except Exception as e:  # noqa: BLE001 - a receiver must report, never die silently
            st.error = f"camera {st.cam.label} ({st.name}): receiving failed: {e}"
            self._fatal = self._fatal or st.error

    def _write_loop(self, st: _CamState, q: queue.Queue, applied) -> None:
        """Writes what the receiver queued, in batches (one filesystem sync per batch: group commit)."""
        import cv2

        a = applied[int(st.name[3:])]
        ext = self.opts.ext
        params = [cv2.IMWRITE_PNG_COMPRESSION, int(self.opts.png_compression)] if ext == ".png" else []
        static = {k: a[k] for k in ("exposure_s", "gain") if k in a}
        if a.get("gain_feature") == "Gain":
            static["gain_db"] = a["gain"]
        done = False
        while not done:
            batch = [q.get()]
            while len(batch) < 64:
                try:
                    batch.append(q.get_nowait())
                except queue.Empty:
                    break
            if None in batch:
                done = True
                batch = [b for b in batch if b is not None]
            if not batch or st.error:
                continue
            items = []
            for idx, frame in batch:
                meta = dict(frame_id=frame.frame_id, trigger_count=idx, timestamp_s=frame.timestamp_ns * 1e-9,
                            host_time_s=frame.system_timestamp_ns * 1e-9, **static)
                if st.temperature_c is not None:
                    meta["temperature_c"] = st.temperature_c
                items.append((idx, frame.image, meta))
            try:
                self.writer.write_frames(st.name, items, ext=ext, encode_params=params)
            except Exception as e:  # noqa: BLE001 - disk full, permissions: abort the capture clearly
                st.error = f"writing {st.name} frames {batch[0][0]}..{batch[-1][0]} to {self.opts.out} failed: {e}"
                self._fatal = self._fatal or st.error
                continue
            for idx, frame in batch:
                with self._lock:
                    st.written.add(idx)
                    complete = all(idx in s.written for s in self.states)
                    if complete:
                        self._complete_sets += 1
                        n = self._complete_sets
                if complete:
                    if self.on_progress:
                        self.on_progress(n)
                    if self._board_q is not None:
                        self._latest[(idx, st.name)] = frame.image
                        try:
                            self._board_q.put_nowait(idx)
                        except queue.Full:
                            pass
                elif self._board_q is not None:
                    self._latest[(idx, st.name)] = frame.image
                    if len(self._latest) > 256:  # sets that never complete: forget the oldest images
                        for key in sorted(self._latest)[:64]:
                            self._latest.pop(key, None)

    def _board_loop(self, finder, applied) -> None:

        cov = {st.name: Coverage(applied[i]["width"], applied[i]["height"]) for i, st in enumerate(self.states)}
        self.board_results = {}
        self.coverage = {k: v.counts.tolist() for k, v in cov.items()}
        while True:
            idx = self._board_q.get()
            if idx is None:
                return
            found = {}
            for st in self.states:
                img = self._latest.pop((idx, st.name), None)
                if img is None:
                    img = self._read_back(st.name, idx)
                if img is None:
                    found[st.name] = None
                    continue
                ok, pts = finder.find(img)
                found[st.name] = ok
                if ok:
                    cov[st.name].add(pts)
            self.board_results[idx] = found
            if self.on_board:
                self.on_board(idx, found, {k: v.text() for k, v in cov.items()})
            self.coverage = {k: v.counts.tolist() for k, v in cov.items()}

    def _read_back(self, cam, idx):
        import cv2
        p = Path(self.opts.out) / cam / f"{idx:06d}{self.opts.ext}"
        return cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p.exists() else None

    def _report(self, error, elapsed) -> dict:
        o = self.opts
        want = set(range(o.frames))
        written = [st.written for st in self.states]
        pairs = sorted(set.intersection(*written)) if written else []
        cams = {}
        for st in self.states:
            stats = st.cam.stream_stats() if st.cam._stream is not None else {}
            others = set.intersection(*[s.written for s in self.states if s is not st]) \
                if len(self.states) > 1 else st.written
            cams[st.name] = {
                "camera": st.cam.label, "received": st.received, "written": len(st.written),
                "missing_frames": sorted(want - st.seen),
                "failed_frames": st.failed,
                "writer_dropped_frames": st.writer_dropped,
                "unpaired_frames": sorted(st.written - others),
                "duplicates": st.duplicates, "out_of_range": st.out_of_range,
                "id_gaps": st.id_gaps[:100], "max_timestamp_residual_periods": round(st.max_residual, 4),
                "packets": {k: stats.get(k, 0) for k in ("n_received_packets", "n_missing_packets",
                                                         "n_resent_packets", "n_resend_requests",
                                                         "n_error_packets", "n_duplicated_packets")},
                "stream": {k: stats.get(k, 0) for k in ("n_completed_buffers", "n_failures", "n_underruns",
                                                        "n_missing_frames", "n_timeouts", "n_transferred_bytes")},
                "buffers": st.cam.n_buffers,
            }
        nbytes = sum(c["stream"]["n_transferred_bytes"] for c in cams.values())
        ok = not error and len(pairs) == o.frames
        rep = {"ok": ok, "error": error, "frames_requested": o.frames, "complete_sets": len(pairs),
               "incomplete_sets": sorted(want - set(pairs)), "trigger": o.mode, "rate_hz": o.rate_hz,
               "elapsed_s": round(elapsed, 3),
               "achieved_rate_hz": round(len(pairs) / elapsed, 3) if elapsed > 0 else None,
               "received_mb_per_s": round(nbytes / elapsed / 1e6, 2) if elapsed > 0 else None,
               "cameras": cams}
        if getattr(self, "coverage", None) is not None:
            rep["board"] = {"coverage": self.coverage,
                            "found": {k: sum(1 for f in self.board_results.values() if f.get(k))
                                      for k in (s.name for s in self.states)}}
        return rep


# ---------------------------------------------------------------- hardware trigger box
def _trigger_box_class():

    return TriggerBox


def _open_trigger_box(cls, url):

    try:
        return cls(url)
    except TriggerBoxError as e:
        raise CaptureError(f"trigger box {url}: {e}") from None


def _start_trigger_box(box, rate_hz, frames):
    """Burst of exactly `frames` triggers at `rate_hz` (all or none, each read back by the client)."""
    box.apply({"TRIG:FREQ": rate_hz, "TRIG:BURS": frames})
    box.start()


_BOX_TRAIN = ("TRIG:FREQ", "TRIG:BURS")


def _box_train(box) -> dict:
    """The box's train settings before the capture changes them."""
    return {h: box.query(h) for h in _BOX_TRAIN}


def _stop_trigger_box(box, saved: dict | None) -> list[str]:
    """Stop the train, put back `saved`, close; what could not be done, as sentences."""
    problems = []
    try:
        box.stop()
        box.wait_complete(timeout=5.0)
        if saved:
            unrestored = box.restore(saved)
            if unrestored:
                problems.append("trigger box: could not restore " + ", ".join(
                    f"{h} {saved[h]!r} (now {v!r})" for h, v in unrestored.items()))
    except HardwareError as e:
        problems.append(f"trigger box: could not stop it / restore its train settings "
                        f"{saved or {}}: {e}")
    except KeyboardInterrupt:
        problems.append(f"trigger box: interrupted while restoring its train settings {saved or {}}")
    for n in box.notes:
        problems.append(f"trigger box: {n}")
    box.close()
    return problems


def _camera_trigger_state(cam) -> dict:
    return cam.trigger_state()


def _restore_camera_trigger(cam, state: dict) -> list[str]:
    try:
        return cam.restore_trigger(state)
    except CameraError as e:
        return [f"camera {cam.label}: could not restore its trigger settings {state}: {e}"]


def unwrap_frame_ids(raw_ids) -> np.ndarray:
    """Unwrap a sequence of 16-bit GVSP frame ids (1..65535, 0 skipped) into increasing counts."""
    u = FrameIdUnwrapper()
    return np.array([u(r) for r in raw_ids], dtype=np.int64)
