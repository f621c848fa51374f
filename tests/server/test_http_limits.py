"""Read timeouts on a real uvicorn server: a client that never finishes its request head is
disconnected, one whose body stalls gets 408 and is disconnected; a prompt client is served."""

from __future__ import annotations

import socket
import time

import httpx

from server.app import create_app
from server.cli import _ServerThread
from server.settings import Settings


def _closed_within(sock: socket.socket, seconds: float) -> tuple[bool, bytes, float]:
    """(closed by the server, what it sent, after how long)."""
    sock.settimeout(seconds)
    t0, data = time.monotonic(), b""
    try:
        while chunk := sock.recv(4096):
            data += chunk
        return True, data, time.monotonic() - t0
    except TimeoutError:
        return False, data, time.monotonic() - t0


def test_slow_clients_hold_no_connection(tmp_path):
    settings = Settings(
        data_dir=tmp_path,
        model_path=tmp_path / "none.onnx",
        header_timeout_s=1.0,
        body_timeout_s=3.0,
        body_idle_timeout_s=1.0,
    )
    with _ServerThread(create_app(settings)) as server:
        host, port = server.url.removeprefix("http://").split(":")
        addr = (host, int(port))
        # Headers started, never finished (uvicorn alone waits for ever).
        with socket.create_connection(addr) as s:
            s.sendall(b"POST /v1/captures HTTP/1.1\r\nHost: x\r\nContent-")
            closed, _, after = _closed_within(s, 10)
            assert closed and after < 3
        # Idle after connecting, nothing sent.
        with socket.create_connection(addr) as s:
            closed, _, after = _closed_within(s, 10)
            assert closed and after < 3
        # Headers whole, the body stalls.
        with socket.create_connection(addr) as s:
            s.sendall(
                b"POST /v1/captures HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer fv_x\r\n"
                b"Content-Type: multipart/form-data; boundary=b\r\nContent-Length: 100000\r\n\r\n--b\r\n"
            )
            closed, data, after = _closed_within(s, 10)
            assert closed and after < 3 and data.startswith(b"HTTP/1.1 408"), data[:200]
        # A body that trickles in forever, each pause short: stopped at body_timeout_s.
        with socket.create_connection(addr) as s:
            s.sendall(
                b"POST /v1/captures HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                b"Content-Length: 100000\r\n\r\n"
                b'--b\r\nContent-Disposition: form-data; name="rgb"; filename="rgb.png"\r\n\r\n'
            )
            s.settimeout(0.5)
            t0, data = time.monotonic(), b""
            while time.monotonic() - t0 < 8:
                try:
                    s.sendall(b"x")
                    data += s.recv(4096)
                    if data:
                        break
                except TimeoutError:
                    continue
                except OSError:
                    break
            assert data.startswith(b"HTTP/1.1 408") and time.monotonic() - t0 < 5, data[:200]
        # A prompt client is served as before, also on a kept-alive connection, and past the
        # header deadline of its first request.
        with httpx.Client(base_url=server.url, timeout=10) as http:
            assert http.get("/v1/health").status_code == 200
            time.sleep(0.5)
            assert http.get("/v1/health").status_code == 200
            time.sleep(0.7)
            assert http.get("/v1/health").status_code == 200
