"""Fixture: two real Aravis fake GigE Vision cameras (arv-fake-gv-camera-0.8) on 127.0.0.2 and 127.0.0.3.

The addresses are added to `lo` (idempotent, needs root, as on the CI machine). Each test gets fresh camera
processes (frame ids start near 65400, so a capture of ~150 frames crosses the 16-bit wrap). Tests using this
fixture carry @pytest.mark.xdist_group("fakecam") so they never run concurrently (fixed addresses/ports).
"""
from __future__ import annotations

import pytest

from bubblebox_ctrl.cameras.fake import ADDRESSES, FakeCamera, ensure_loopback_addresses


@pytest.fixture
def fake_cameras(request):
    """Start fresh fake cameras A (127.0.0.2) and B (127.0.0.3); per-camera packet loss via the gvsp_lost mark."""
    ensure_loopback_addresses()
    marker = request.node.get_closest_marker("gvsp_lost")
    lost = marker.args[0] if marker else {}
    cams = {}
    try:
        for serial, addr in ADDRESSES.items():
            cams[serial] = FakeCamera(serial, addr, lost.get(serial))
        yield cams
    finally:
        for c in cams.values():
            c.stop()
