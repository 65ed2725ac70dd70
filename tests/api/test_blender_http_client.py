"""The Blender add-on's HTTP client (clients/blender/rigfit_blender/http_client.py, loaded without bpy) against a
real local HTTP server on loopback: the key header, multipart uploads, paging, the event stream resumed after
a drop, and every failure as a one-line ApiError (server error bodies, non-JSON, refused, timeouts).
"""

from __future__ import annotations

import email.parser
import email.policy
import importlib.util
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from conftest import REPO

SPEC = importlib.util.spec_from_file_location("rigfit_blender_http_client",
                                              REPO / "clients" / "blender" / "rigfit_blender" / "http_client.py")
hc = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(hc)

KEY = "rk_test"
SEEN: dict = {}


class Handler(BaseHTTPRequestHandler):
    def log_message(self, *args):  # quiet
        pass

    def _json(self, status: int, body) -> None:
        data = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self):
        SEEN.setdefault("keys", []).append(self.headers.get("X-API-Key"))
        path, _, query = self.path.partition("?")
        if self.headers.get("X-API-Key") != KEY and path != "/api/v1/health":
            return self._json(401, {"error": {"code": "unauthorized", "message": "unknown API key"}})
        if path == "/api/v1/health":
            return self._json(200, {"status": "ok", "workers": 2})
        if path == "/api/v1/rigs/missing":
            return self._json(404, {"error": {"code": "rig_not_found", "message": "no rig missing\nsecond line"}})
        if path == "/api/v1/html":
            data = b"<html>\n<body>Traceback (most recent call last): /srv/secret/app.py</body></html>"
            self.send_response(502)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            return self.wfile.write(data)
        if path == "/api/v1/slow":
            time.sleep(1.5)
            return self._json(200, {})
        if path == "/api/v1/jobs":
            q = dict(p.split("=") for p in query.split("&"))
            SEEN.setdefault("pages", []).append(q)
            off = int(q["offset"])
            items = [{"id": f"j{i}", "rig_id": "r1" if i % 3 == 0 else "r2"} for i in range(off, min(off + 100, 150))]
            return self._json(200, {"items": items, "total": 150, "offset": off, "limit": 100})
        if path == "/api/v1/jobs/j1/events":
            SEEN.setdefault("last_ids", []).append(self.headers.get("Last-Event-ID"))
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.end_headers()
            if self.headers.get("Last-Event-ID") is None:  # first connection: one event, then the line drops
                self.wfile.write(b'retry: 2000\n\n: heartbeat\n\nid: 1\nevent: progress\ndata: {"frames_done": 1}\n\n')
                self.wfile.flush()
                self.close_connection = True
                return
            self.wfile.write(b'id: 2\nevent: frame\ndata: {"n": 0,\ndata:  "preview_url": "/x"}\n\n'
                             b'id: 3\nevent: done\ndata: {"state": "completed"}\n\nid: 4\nevent: never\ndata: {}\n\n')
            return
        return self._json(404, {"error": {"code": "not_found", "message": "no such route"}})

    def do_POST(self):
        length = int(self.headers["Content-Length"])
        body = self.rfile.read(length)
        msg = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(
            b"Content-Type: " + self.headers["Content-Type"].encode() + b"\r\n\r\n" + body)
        parts = [(p.get_param("name", header="content-disposition"), p.get_filename(), p.get_payload(decode=True))
                 for p in msg.iter_parts()]
        SEEN["post"] = {"path": self.path, "key": self.headers.get("X-API-Key"), "parts": parts}
        return self._json(202, {"id": "j9", "state": "queued"})


class QuietServer(ThreadingHTTPServer):
    def handle_error(self, request, client_address):  # a client that hung up after `done` (BrokenPipe)
        pass


@pytest.fixture(scope="module")
def server():
    srv = QuietServer(("127.0.0.1", 0), Handler)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


@pytest.fixture(autouse=True)
def clean():
    SEEN.clear()


def one_line(e: Exception) -> str:
    text = str(e)
    assert "\n" not in text and "Traceback" not in text and text, text
    return text


def test_url_forms_and_the_key_header(server):
    host = server.removeprefix("http://")
    for url in (server, server + "/", host, server + "/api/v1"):
        assert hc.Client(url, KEY).url == server + "/api/v1"
    assert hc.Client(server, KEY).health() == {"status": "ok", "workers": 2}
    assert SEEN["keys"] == [KEY]
    with pytest.raises(hc.ApiError) as e:
        hc.Client("  ", KEY)
    assert e.value.code == "no_url" and "RIGFIT_URL" in one_line(e.value)


def test_server_errors_become_their_one_line_message(server):
    with pytest.raises(hc.ApiError) as e:
        hc.Client(server, KEY).rig("missing")
    assert (e.value.code, e.value.status) == ("rig_not_found", 404)
    assert one_line(e.value) == "no rig missing second line"
    with pytest.raises(hc.ApiError) as e:
        hc.Client(server, "rk_wrong").job("j1")
    assert e.value.status == 401 and one_line(e.value).startswith("unknown API key (check the API key")


def test_a_non_json_error_names_the_status_not_the_body(server):
    with pytest.raises(hc.ApiError) as e:
        hc.Client(server, KEY).json("GET", "/html")
    text = one_line(e.value)
    assert "502" in text and "/srv/secret" not in text and e.value.code == "http_error", text


def test_refused_and_timeout_are_one_line(server):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again before the request: nothing listens there
    with pytest.raises(hc.ApiError) as e:
        hc.Client(f"http://127.0.0.1:{port}", KEY).health()
    assert e.value.code == "unreachable" and "cannot reach rigfit" in one_line(e.value)
    with pytest.raises(hc.ApiError) as e:
        hc.Client(server, KEY, timeout=0.3).json("GET", "/slow")
    assert e.value.code == "unreachable" and "did not answer" in one_line(e.value), str(e.value)


def test_create_job_sends_a_multipart_the_stdlib_parses(server, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for name in ("f10.png", "f2.png", "f1.png", "notes.txt"):
        (folder / name).write_bytes(name.encode() * 3)
    files = hc.frame_files(str(folder))
    assert [f[1] for f in files] == ["f1.png", "f2.png", "f10.png"]  # natural order, images only
    job = hc.Client(server, KEY).create_job("r1", files, {"smoothing": 0.5}, fps=30, start_frame=4)
    assert job == {"id": "j9", "state": "queued"}
    post = SEEN["post"]
    assert post["path"] == "/api/v1/jobs" and post["key"] == KEY
    fields = {n: v.decode() for n, f, v in post["parts"] if f is None}
    assert fields == {"rig_id": "r1", "options": '{"smoothing": 0.5}', "fps": "30.0", "start_frame": "4"}
    assert [(f, v) for n, f, v in post["parts"] if f] == [(n, n.encode() * 3) for n in ("f1.png", "f2.png", "f10.png")]


def test_frame_files_refuses_what_it_cannot_send(tmp_path):
    (tmp_path / "empty").mkdir()
    for path, words in ((tmp_path / "empty", "no images"), (tmp_path / "gone.mp4", "no such file")):
        with pytest.raises(hc.ApiError) as e:
            hc.frame_files(str(path))
        assert words in one_line(e.value) and str(tmp_path) not in str(e.value)
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"\0" * 10)
    assert hc.frame_files(str(video)) == [("frames", "clip.mp4", b"\0" * 10)]


def test_jobs_pages_and_filters_by_rig(server):
    got = hc.Client(server, KEY).jobs(rig_id="r1", state="completed")
    assert [j["id"] for j in got] == [f"j{i}" for i in range(0, 150, 3)]
    assert [p["offset"] for p in SEEN["pages"]] == ["0", "100"] and SEEN["pages"][0]["state"] == "completed"


def test_events_resume_after_a_drop_and_stop_at_done(server):
    got = list(hc.Client(server, KEY).events("j1"))
    assert got == [("progress", {"frames_done": 1}), ("frame", {"n": 0, "preview_url": "/x"}),
                   ("done", {"state": "completed"})]
    assert SEEN["last_ids"] == [None, "1"]
