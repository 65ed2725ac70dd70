"""A client that hangs up in the middle of an upload, against the gateway served by a real uvicorn on loopback:
the gateway logs one line saying so (no traceback, no "internal error") and keeps serving."""

from __future__ import annotations

import logging
import socket
import threading
import time

import httpx
import pytest
import uvicorn

from rigfit_api.main import create_app
from rigfit_api.settings import Settings


@pytest.fixture
def server(tmp_path):
    app = create_app(Settings(data=tmp_path, database=None, broker=None, max_upload_mb=8, retention_days=0))
    key = app.state.store.create_key("quitter")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="info", lifespan="on"))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not srv.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield {"port": port, "key": key, "data": tmp_path}
    srv.should_exit = True
    thread.join(10)


def _hang_up(port: int, key: str, path: str, field: str) -> None:
    """Send the headers and part of a multipart body that declares 4 MB, then close the connection."""
    boundary = "hostileboundary"
    head = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"{field}\"; filename=\"x.png\"\r\n"
            "Content-Type: application/octet-stream\r\n\r\n").encode()
    request = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nX-API-Key: {key}\r\n"
               f"Content-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {4 * 1024 * 1024}\r\n"
               "\r\n").encode()
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(request + head + b"\0" * 200_000)
        time.sleep(0.3)


@pytest.mark.parametrize("path,field", [("/api/v1/jobs", "frames"), ("/api/v1/rigs", "file")])
def test_a_hang_up_mid_upload_is_logged_as_a_disconnect(server, caplog, path, field):
    caplog.set_level(logging.INFO)
    _hang_up(server["port"], server["key"], path, field)
    deadline = time.monotonic() + 10
    while not any("disconnected" in r.getMessage() for r in caplog.records) and time.monotonic() < deadline:
        time.sleep(0.05)
    records = [r for r in caplog.records if r.name.startswith(("rigfit_api", "uvicorn"))]
    said = [r.getMessage() for r in records if "disconnected" in r.getMessage()]
    assert len(said) == 1 and path in said[0], [r.getMessage() for r in records]
    assert not any(r.exc_info for r in records), [r.getMessage() for r in records if r.exc_info]
    assert not any("internal error" in r.getMessage() or "Exception in ASGI" in r.getMessage() for r in records)
    assert httpx.get(f"http://127.0.0.1:{server['port']}/health", timeout=5).status_code == 200
    assert list((server["data"] / "tmp").iterdir()) == []
