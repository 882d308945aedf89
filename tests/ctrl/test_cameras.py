"""Cameras through Aravis against real fake GigE Vision cameras: discovery, opening, read-back, errors."""
import subprocess

import numpy as np
import pytest

from bubblebox_ctrl.cameras.aravis import (
    CameraNotFound,
    CameraSettings,
    FeatureUnsupported,
    FrameIdUnwrapper,
    buffers_for_rate,
    discover,
    open_camera,
)

pytestmark = [pytest.mark.xdist_group("fakecam"), pytest.mark.cameras]


def _arv_tool(address, *features):
    """Read features with Aravis's own command-line tool (independent of our code)."""
    out = subprocess.run(["arv-tool-0.8", "-a", address, "control", *features], capture_output=True, text=True,
                         check=True).stdout
    vals = {}
    for line in out.splitlines():
        if " = " in line:
            k, v = line.split(" = ", 1)
            vals[k.strip()] = v.split(" min:")[0].strip()
    return vals


def test_discover_and_open_by_serial_id_address(fake_cameras):
    devs = {d.serial: d for d in discover()}
    assert devs["A"].address == "127.0.0.2" and devs["B"].address == "127.0.0.3"
    for ident in ("A", "Aravis-Fake-A", "127.0.0.2"):
        cam = open_camera(ident)
        assert cam.info.serial == "A"
        cam.close()


def test_configuration_read_back_matches_the_camera(fake_cameras):
    cam = open_camera("B")
    applied = cam.configure(CameraSettings(exposure_s=0.0025, gain=4.0, pixel_format="Mono8",
                                           roi=(16, 8, 640, 480), trigger="Line0"))
    cam.close()
    truth = _arv_tool("127.0.0.3", "ExposureTimeAbs", "GainRaw", "Width", "Height", "OffsetX", "OffsetY",
                      "PixelFormat", "TriggerMode", "TriggerSource")
    assert float(truth["ExposureTimeAbs"]) * 1e-6 == pytest.approx(applied["exposure_s"])
    assert applied["exposure_s"] == pytest.approx(0.0025)
    assert float(truth["GainRaw"]) == applied["gain"] == 4.0 and applied["gain_feature"] == "GainRaw"
    assert applied["roi"] == [int(truth["OffsetX"]), int(truth["OffsetY"]), int(truth["Width"]),
                              int(truth["Height"])] == [16, 8, 640, 480]
    assert applied["pixel_format"] == truth["PixelFormat"] == "Mono8"
    assert (applied["trigger_mode"], applied["trigger_source"]) == (truth["TriggerMode"], truth["TriggerSource"]) \
        == ("On", "Line0")
    assert "temperature_c" not in applied  # the fake camera has no temperature sensor: not invented


def test_missing_camera_and_unsupported_features_are_clear(fake_cameras):
    with pytest.raises(CameraNotFound, match=r"'NOPE' not found; cameras found: .*Aravis-Fake-A"):
        open_camera("NOPE", retries=0)
    cam = open_camera("A")
    with pytest.raises(FeatureUnsupported, match=r"no pixel format 'Mono12'.*offers"):
        cam.configure(CameraSettings(pixel_format="Mono12"))
    with pytest.raises(FeatureUnsupported, match=r"no trigger source 'Line3'.*Line0"):
        cam.configure(CameraSettings(trigger="Line3"))
    with pytest.raises(FeatureUnsupported, match=r"exposure 20 s outside its range"):
        cam.configure(CameraSettings(exposure_s=20.0))
    with pytest.raises(FeatureUnsupported, match="ROI 4096x480 outside"):
        cam.configure(CameraSettings(roi=(0, 0, 4096, 480)))
    cam.close()


def test_frames_carry_the_fakes_pattern_for_their_frame_id(fake_cameras):
    """The fake fills pixel (x, y) with (x + y + frame_id) % 255 at gain 0, 10 ms: checks id, size, bytes."""
    cam = open_camera("127.0.0.2")
    cam.configure(CameraSettings(exposure_s=0.010, gain=0.0, roi=(0, 0, 320, 200), trigger="Software"))
    cam.start(10.0)
    frames = []
    for _ in range(3):
        cam.software_trigger()
        f = cam.pop(2.0)
        assert f is not None and f.ok
        frames.append(f)
    stats = cam.stream_stats()
    # gain and exposure reach the fake's sensor model: value = ramp * (1 + gain + log10(exposure / 10 ms))
    cam.configure(CameraSettings(exposure_s=0.001, gain=2.0, trigger="Software"))  # while streaming
    cam.software_trigger()
    scaled = cam.pop(2.0)
    cam.close()
    y, x = np.mgrid[:200, :320]
    for f in frames:
        assert f.image.shape == (200, 320) and f.image.dtype == np.uint8
        assert np.array_equal(f.image, ((x + y + f.frame_id) % 255).astype(np.uint8))
    assert stats["n_completed_buffers"] == 3 and stats["n_missing_packets"] == 0
    want = np.clip(((x + y + scaled.frame_id) % 255) * 2.0, 0, 255).astype(np.uint8)  # 1 + 2 + log10(0.1) = 2
    assert np.abs(scaled.image.astype(int) - want).max() <= 1


def test_frame_id_unwrap_skips_zero_and_handles_late_frames():
    u = FrameIdUnwrapper()
    raw = [65533, 65534, 65535, 1, 2, 4, 3, 5]  # GVSP: 0 is never used; 3 arrives late
    got = [u(r) for r in raw]
    assert got == [65533, 65534, 65535, 65536, 65537, 65539, 65538, 65540]
    u = FrameIdUnwrapper()
    assert [u(r) for r in (70000, 70001, 70003)] == [70000, 70001, 70003]  # 64-bit ids pass through


def test_buffer_pool_sized_for_rate():
    assert buffers_for_rate(120, 1 << 20) == 120
    assert buffers_for_rate(2, 1 << 20) == 8
    assert buffers_for_rate(1000, 64 << 20, max_bytes=1 << 30) == 16
