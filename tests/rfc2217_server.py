"""An RFC 2217 server in front of a serial port, built on pyserial's own `serial.rfc2217.PortManager` (as in
pyserial's examples/rfc2217_server.py): what a ship's network puts in front of the box.

    with Rfc2217Server(sim.port) as srv:
        url = srv.url                       # rfc2217://127.0.0.1:<port>
"""
from __future__ import annotations

import socket
import threading

import serial
import serial.rfc2217


class _PtySerial(serial.Serial):
    """A pty has no modem lines: the client's DTR/RTS/break requests are accepted and ignored, CTS/DSR/CD read
    as asserted."""

    cts = dsr = cd = property(lambda self: True)
    ri = property(lambda self: False)

    def _update_dtr_state(self):
        pass

    def _update_rts_state(self):
        pass

    def _update_break_state(self):
        pass


class Rfc2217Server:
    def __init__(self, port: str):
        self.ser = _PtySerial(port, 115200, timeout=0.05)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.url = f"rfc2217://127.0.0.1:{self.sock.getsockname()[1]}"
        self.stopped = threading.Event()
        self.connections = 0
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self):
        while not self.stopped.is_set():
            try:
                self.sock.settimeout(0.2)
                conn, _ = self.sock.accept()
            except (socket.timeout, OSError):
                continue
            self.connections += 1
            self._handle(conn)          # one client at a time, like a serial port

    def _handle(self, conn):
        conn.settimeout(None)           # accept() passed on the listening socket's timeout
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

        class Out:
            def write(self, data):
                conn.sendall(data)

        manager = serial.rfc2217.PortManager(self.ser, Out())
        done = threading.Event()

        def to_net():
            while not done.is_set():
                try:
                    data = self.ser.read(self.ser.in_waiting or 1)
                    if data:
                        conn.sendall(b"".join(manager.escape(data)))
                    manager.check_modem_lines()
                except (OSError, serial.SerialException):
                    break

        t = threading.Thread(target=to_net, daemon=True)
        t.start()
        try:
            while not self.stopped.is_set():
                data = conn.recv(1024)
                if not data:
                    break
                self.ser.write(b"".join(manager.filter(data)))
        except OSError:
            pass
        finally:
            done.set()
            t.join()
            conn.close()

    def close(self):
        self.stopped.set()
        self.sock.close()
        self._thread.join(timeout=2)
        self.ser.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
