"""rigfit's HTTP API (`/api/v1`, docs/contract.md) from pure Python: urllib only, no bpy, no rigfit packages.

`Client(url, key)` sends `X-API-Key` on every request. Every failure raises `ApiError` whose str() is one
line for people: the server's `{"error": {"message"}}` (with its `code` in `.code`), or what went wrong
reaching it (no traceback, no local path). Multipart uploads are built in memory (`multipart`); server-sent
events are read with `events()` (a generator of (event, data) until `done`).
"""

from __future__ import annotations

import json
import mimetypes
import os
import socket
import time
import urllib.error
import urllib.parse
import urllib.request
import uuid

KEY_HEADER = "X-API-Key"
IMAGE_TYPES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
RESUME_S = 0.5  # pause before resuming a dropped event stream


class ApiError(Exception):
    """One line for people; `code` is the server's error code (or `unreachable`, `bad_answer`, ...)."""

    def __init__(self, message: str, code: str = "error", status: int | None = None):
        super().__init__(" ".join(str(message).split()) or code)
        self.code, self.status = code, status


def multipart(fields: dict[str, str], files: list[tuple[str, str, bytes]]) -> tuple[bytes, str]:
    """(body, content type) of a multipart/form-data request: text `fields`, then (field, filename, bytes)."""
    boundary = "rigfit-" + uuid.uuid4().hex
    parts: list[bytes] = []
    for name, value in fields.items():
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n'.encode()
                     + str(value).encode() + b"\r\n")
    for name, filename, data in files:
        safe = filename.replace('"', "_").replace("\r", "_").replace("\n", "_")
        mime = mimetypes.guess_type(filename)[0] or "application/octet-stream"
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{safe}"\r\n'
                     f"Content-Type: {mime}\r\n\r\n".encode() + data + b"\r\n")
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


def frame_files(path: str) -> list[tuple[str, str, bytes]]:
    """The `frames` parts for a video (or GIF, or zip of images) file, or every image of a folder in
    natural order; ApiError naming the problem when there is nothing to send."""
    if os.path.isdir(path):
        names = sorted((n for n in os.listdir(path) if n.lower().endswith(IMAGE_TYPES)), key=_natural)
        if not names:
            raise ApiError(f"{os.path.basename(os.path.normpath(path))}: no images in this folder "
                           f"({', '.join(IMAGE_TYPES)})", "frames_invalid")
        return [("frames", n, _read(os.path.join(path, n))) for n in names]
    if not os.path.isfile(path):
        raise ApiError(f"{os.path.basename(path) or path}: no such file or folder", "frames_invalid")
    return [("frames", os.path.basename(path), _read(path))]


def _natural(name: str) -> list:
    import re

    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _read(path: str) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise ApiError(f"{os.path.basename(path)}: cannot be read ({e.strerror or 'error'})", "file_unreadable") from None


class Client:
    """One server: `url` such as http://127.0.0.1:8000/api/v1 (a bare host gets /api/v1), `key` an API key."""

    def __init__(self, url: str, key: str, timeout: float = 60.0):
        url = (url or "").strip().rstrip("/")
        if not url:
            raise ApiError("no server URL: set it in the rigfit add-on's preferences or RIGFIT_URL", "no_url")
        if "://" not in url:
            url = "http://" + url
        if not url.endswith("/api/v1"):
            url += "/api/v1"
        self.url, self.key, self.timeout = url, (key or "").strip(), timeout

    # -- the routes ---------------------------------------------------------------------------------------------
    def health(self) -> dict:
        return self.json("GET", "/health")

    def upload_rig(self, filename: str, data: bytes, **fields: str) -> dict:
        body, ctype = multipart({k: v for k, v in fields.items() if v}, [("file", filename, data)])
        return self.json("POST", "/rigs", body, ctype, timeout=max(self.timeout, 900))

    def rig(self, rig_id: str) -> dict:
        return self.json("GET", f"/rigs/{_q(rig_id)}")

    def neutral_png(self, rig_id: str) -> bytes:
        return self.request("GET", f"/rigs/{_q(rig_id)}/neutral.png")[1]

    def create_job(self, rig_id: str, frames: list[tuple[str, str, bytes]], options: dict | None = None,
                   fps: float | None = None, start_frame: int | None = None) -> dict:
        fields = {"rig_id": rig_id}
        if options:
            fields["options"] = json.dumps(options)
        if fps is not None:
            fields["fps"] = repr(float(fps))
        if start_frame is not None:
            fields["start_frame"] = str(int(start_frame))
        body, ctype = multipart(fields, frames)
        return self.json("POST", "/jobs", body, ctype, timeout=max(self.timeout, 600))

    def job(self, job_id: str) -> dict:
        return self.json("GET", f"/jobs/{_q(job_id)}")

    def jobs(self, rig_id: str | None = None, state: str | None = None, pages: int = 5) -> list[dict]:
        """This key's jobs, newest first (at most `pages` x 100), only those of `rig_id` when given."""
        out: list[dict] = []
        for page in range(pages):
            query = {"offset": page * 100, "limit": 100, **({"state": state} if state else {})}
            got = self.json("GET", "/jobs?" + urllib.parse.urlencode(query))
            out += [j for j in got.get("items", []) if rig_id is None or j.get("rig_id") == rig_id]
            if (page + 1) * 100 >= got.get("total", 0):
                break
        return out

    def animation(self, job_id: str) -> dict:
        return self.json("GET", f"/jobs/{_q(job_id)}/animation?format=json")

    def preview_png(self, job_id: str, n: int) -> bytes:
        return self.request("GET", f"/jobs/{_q(job_id)}/frames/{int(n)}/preview.png")[1]

    def events(self, job_id: str, last_id: str | None = None, timeout: float = 60.0):
        """Yield (event, data dict) from GET /jobs/{id}/events until `done` (the last one yielded).
        A dropped stream is resumed with Last-Event-ID after RESUME_S (three drops without an event between
        them end in ApiError)."""
        tries = 0
        while True:
            headers = {"Accept": "text/event-stream", **({"Last-Event-ID": last_id} if last_id else {})}
            try:
                with self._open("GET", f"/jobs/{_q(job_id)}/events", None, headers, timeout) as r:
                    name, data = "message", []
                    for raw in r:
                        line = raw.decode("utf-8", "replace").rstrip("\r\n")
                        if line.startswith(":"):
                            continue
                        if line:
                            field, _, value = line.partition(":")
                            value = value[1:] if value.startswith(" ") else value
                            if field == "event":
                                name = value
                            elif field == "data":
                                data.append(value)
                            elif field == "id":
                                last_id = value
                            continue
                        if data:
                            tries = 0
                            yield name, json.loads("\n".join(data))
                            if name == "done":
                                return
                        name, data = "message", []
            except ApiError as e:
                if e.code != "unreachable":
                    raise
                err = e
            except (OSError, ValueError) as e:  # the stream broke mid-way
                err = ApiError(f"the event stream broke: {e.__class__.__name__}", "unreachable")
            else:
                err = ApiError("the event stream ended before the job did", "unreachable")
            tries += 1
            if tries >= 3:
                raise err
            time.sleep(RESUME_S)

    # -- plumbing -------------------------------------------------------------------------------------------------
    def json(self, method: str, path: str, body: bytes | None = None, ctype: str | None = None,
             timeout: float | None = None):
        status, data = self.request(method, path, body, ctype, timeout)
        try:
            return json.loads(data) if data else None
        except ValueError:
            raise ApiError(f"{self.url}{path.split('?')[0]} answered {status} with something that is not JSON",
                           "bad_answer", status) from None

    def request(self, method: str, path: str, body: bytes | None = None, ctype: str | None = None,
                timeout: float | None = None) -> tuple[int, bytes]:
        headers = {"Content-Type": ctype} if ctype else {}
        with self._open(method, path, body, headers, timeout or self.timeout) as r:
            return r.status, r.read()

    def _open(self, method, path, body, headers, timeout):
        req = urllib.request.Request(self.url + path, data=body, method=method,
                                     headers={"Accept": "application/json", **headers,
                                              **({KEY_HEADER: self.key} if self.key else {})})
        try:
            return urllib.request.urlopen(req, timeout=timeout)
        except urllib.error.HTTPError as e:
            raise _http_error(e) from None
        except urllib.error.URLError as e:
            reason = e.reason.strerror if isinstance(e.reason, OSError) and e.reason.strerror else e.reason
            raise ApiError(f"cannot reach rigfit at {self.url}: {reason}", "unreachable") from None
        except (socket.timeout, TimeoutError):
            raise ApiError(f"rigfit at {self.url} did not answer within {timeout:.0f} s", "unreachable") from None
        except (OSError, ValueError) as e:
            raise ApiError(f"cannot reach rigfit at {self.url}: {e.__class__.__name__}", "unreachable") from None


def _q(part: str) -> str:
    return urllib.parse.quote(str(part), safe="")


def _http_error(e: urllib.error.HTTPError) -> ApiError:
    try:
        body = e.read()
    except OSError:
        body = b""
    try:
        err = json.loads(body)["error"]
        message, code = str(err["message"]), str(err.get("code") or "error")
    except (ValueError, KeyError, TypeError):
        message, code = f"the server answered {e.code} {e.reason}", "http_error"
    if e.code == 401:
        message += " (check the API key in the rigfit add-on's preferences or RIGFIT_API_KEY)"
    return ApiError(message, code, e.code)
