"""Every trigger command through rfc2217://, socket:// and spy:// against the firmware in simavr: an RFC 2217
server made of pyserial's own PortManager in front of the simulator's pty (pyserial's RFC 2217 client has no
write timeout: it must not be asked for one)."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading

import pytest
import serial

from bubblebox_ctrl.trigger.box import TriggerBox
from rfc2217_server import Rfc2217Server

pytestmark = pytest.mark.firmware


def _ctrl(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "bubblebox_ctrl", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_status_set_start_stop_through_rfc2217(bbsim):
    sim = bbsim(connect=False)
    with Rfc2217Server(sim.port) as srv:
        port = ["--port", srv.url, "--boot-wait", "0.5"]
        r = _ctrl("status", *port, "--json")
        assert r.returncode == 0, r.stderr
        st = json.loads(r.stdout)
        assert st["frequency"] == 120 and st["running"] is False and "Traceback" not in r.stderr
        r = _ctrl("set", *port, "FREQ=60", "BURST=3000", "LED_WIDTH=2ms", "--json")
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["applied"] == {"frequency": 60, "burst": 3000, "led_width": 0.002}
        assert _ctrl("start", *port).returncode == 0
        r = _ctrl("status", *port, "--json")
        assert json.loads(r.stdout)["running"] is True
        assert _ctrl("flash", *port).returncode == 0
        assert _ctrl("stop", *port).returncode == 0
        r = _ctrl("set", *port, "FREQ=60", "DUTY=0.9")
        assert r.returncode == 1 and "nothing was changed" in r.stdout and "led_duty" in r.stdout
        assert _ctrl("save", *port).returncode == 0
        r = subprocess.run([sys.executable, "-m", "bubblebox_ctrl", "console", *port], input="TRIG:FREQ?\nBOGUS\n",
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and r.stdout.splitlines() == ["60", 'ERR -113,"Undefined header;BOGUS"']
        assert srv.connections == 9
    with TriggerBox(sim.port, boot_wait=0.3) as box:            # what the server's clients left behind
        assert box.query("TRIG:FREQ") == 60 and box.query("TRIG:BURS") == 3000 and box.query("LED:DUTY") == 0.25


def test_python_client_through_rfc2217_socket_and_spy(bbsim, tmp_path):
    sim = bbsim(connect=False)
    with Rfc2217Server(sim.port) as srv:
        with TriggerBox(srv.url, boot_wait=0.5) as box:
            assert box.ser.write_timeout is None                # not supported by pyserial's rfc2217 client
            assert box.set_frequency(90) == 90
            box.start()
            assert box.running()
            box.stop()
            box.wait_complete(5)
    # socket://: a raw TCP bridge to the pty (ser2net style)
    lsock = socket.socket()
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(1)
    pty = serial.Serial(sim.port, 115200, timeout=0.05)

    def bridge():
        conn, _ = lsock.accept()
        conn.settimeout(0.05)
        while True:
            try:
                data = conn.recv(4096)
                if not data:
                    break
                pty.write(data)
            except socket.timeout:
                pass
            except OSError:
                break
            out = pty.read(pty.in_waiting or 1)
            if out:
                conn.sendall(out)
        conn.close()

    t = threading.Thread(target=bridge, daemon=True)
    t.start()
    with TriggerBox(f"socket://127.0.0.1:{lsock.getsockname()[1]}", boot_wait=0.5) as box:
        assert box.query("TRIG:FREQ") == 90
        assert box.ser.write_timeout == 2.0
    t.join(5)
    pty.close()
    lsock.close()
    log = tmp_path / "spy.txt"
    r = _ctrl("status", "--port", f"spy://{sim.port}?file={log}", "--boot-wait", "0.3", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["frequency"] == 90
    assert "*IDN?;*ESR?" in log.read_text()
