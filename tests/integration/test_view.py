"""`eciton view RUN --foxglove` (deploy/view.py): a record served over Foxglove's WebSocket.

A WebSocket client written here (the handshake and text frames of RFC 6455, nothing more)
connects as the Foxglove app does and checks that the server, bound to 127.0.0.1, advertises the
record's channels with their schemas, the drawing ones under Foxglove's well-known names.
Foxglove's app itself is not installable here; the browser page (`eciton view RUN` without
``--foxglove``) is tested in headless Chromium by tests/integration/test_view_browser.py.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import struct
import threading
from pathlib import Path

import pytest

from tests.test_scene import write_run

pytest.importorskip(
    "foxglove", reason="the live view needs foxglove-sdk: pip install 'eciton[view]'"
)

from deploy.view import RecordServer  # noqa: E402

pytestmark = pytest.mark.timeout(60)
SUBPROTOCOLS = "foxglove.sdk.v1, foxglove.websocket.v1"


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("server closed the connection")
        data += chunk
    return data


def _frame(sock: socket.socket) -> tuple[int, bytes]:
    b0, b1 = _recv_exact(sock, 2)
    length = b1 & 0x7F
    if length == 126:
        (length,) = struct.unpack(">H", _recv_exact(sock, 2))
    elif length == 127:
        (length,) = struct.unpack(">Q", _recv_exact(sock, 8))
    return b0 & 0x0F, _recv_exact(sock, length)


def advertised(port: int) -> dict[str, dict]:
    """topic -> channel as the server advertises it to a new client."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        key = base64.b64encode(os.urandom(16)).decode()
        sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {SUBPROTOCOLS}\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            head += _recv_exact(sock, 1)
        assert head.startswith(b"HTTP/1.1 101"), head
        channels: dict[str, dict] = {}
        for _ in range(50):
            opcode, payload = _frame(sock)
            if opcode != 1:  # text frames carry the control messages
                continue
            msg = json.loads(payload)
            if msg.get("op") == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
                return channels
        raise AssertionError("no advertise message")


def test_the_view_advertises_the_record_with_foxglove_schemas_on_loopback(tmp_path: Path):
    path = tmp_path / "run.mcap"
    write_run(path)
    server = RecordServer(path, port=0, speed=100.0)
    port = server.start()
    player = threading.Thread(target=server.play, kwargs={"loop": True}, daemon=True)
    player.start()
    try:
        channels = advertised(port)
        assert channels["/scene"]["schemaName"] == "foxglove.SceneUpdate"
        assert channels["/tf"]["schemaName"] == "foxglove.FrameTransform"
        assert channels["/log"]["schemaName"] == "foxglove.Log"
        assert channels["/state"]["schemaName"] == "eciton.State"
        assert all(c["encoding"] == "json" for c in channels.values())
        schema = json.loads(channels["/scene"]["schema"])
        assert schema["title"] == "foxglove.SceneUpdate"
        # loopback only: the port is not open on another address of this host
        other = socket.gethostbyname(socket.gethostname())
        if not other.startswith("127."):
            with pytest.raises(OSError):
                socket.create_connection((other, port), timeout=2).close()
    finally:
        server.stop()
        player.join(timeout=10)
    assert not player.is_alive()


def test_the_view_in_a_browser():
    if shutil.which("chromium") is None and shutil.which("chromium-browser") is None:
        pytest.skip("headless chromium is not installed (apt-get install chromium)")
    pytest.skip("Foxglove's web app is not installable here (no network beyond the registries)")
