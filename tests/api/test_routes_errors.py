"""The gateway's error answers (rigfit_api.errors, main, deps, settings): every failure is the contract's
`{"error": {"code", "message"}}` with the right status, never a traceback. No Blender here: the app serves an
empty data directory with a small upload limit."""

from __future__ import annotations

import json
import zipfile

import pytest
from fastapi.testclient import TestClient

from rigfit_api import __version__
from rigfit_api.main import create_app
from api_helpers import assert_error
from rigfit_api.settings import Settings

MB = 1024 * 1024




@pytest.fixture(scope="module")
def env(tmp_path_factory):
    data = tmp_path_factory.mktemp("api-errors")
    settings = Settings(data=data, database=None, broker=None, max_upload_mb=1, retention_days=30)
    app = create_app(settings)

    @app.get("/api/v1/_boom", include_in_schema=False)
    def boom():
        raise RuntimeError("secret internals /etc/passwd")

    client = TestClient(app, raise_server_exceptions=False)
    store = app.state.store
    keys = {name: store.create_key(name) for name in ("alice", "revoked")}
    store.revoke_key("revoked")
    return {"app": app, "client": client, "store": store, "keys": keys, "data": data}


def H(env, who="alice") -> dict:
    return {"X-API-Key": env["keys"][who]}


ROUTES = [("GET", "/api/v1/rigs"), ("POST", "/api/v1/rigs"), ("GET", "/api/v1/rigs/abc"),
          ("GET", "/api/v1/rigs/abc/neutral.png"), ("GET", "/api/v1/rigs/abc/impact/jaw.png"),
          ("DELETE", "/api/v1/rigs/abc"), ("POST", "/api/v1/jobs"), ("GET", "/api/v1/jobs"),
          ("GET", "/api/v1/jobs/abc"), ("GET", "/api/v1/jobs/abc/events"),
          ("GET", "/api/v1/jobs/abc/frames/0/preview.png"), ("GET", "/api/v1/jobs/abc/animation"),
          ("POST", "/api/v1/jobs/abc/cancel")]


@pytest.mark.parametrize("method,path", ROUTES)
@pytest.mark.parametrize("key", [None, "rk_wrong", "revoked"])
def test_every_route_needs_a_valid_key(env, method, path, key):
    headers = {} if key is None else {"X-API-Key": env["keys"].get(key, key)}
    resp = env["client"].request(method, path, headers=headers)
    assert_error(resp, 401, "unauthorized", "X-API-Key")


def test_health_needs_no_key(env):
    for path in ("/health", "/api/v1/health"):
        resp = env["client"].get(path)
        assert resp.status_code == 200
        assert resp.json() == {"status": "ok", "workers": 0, "version": __version__}


def test_health_workers_come_from_the_app_state(env):
    app, client = env["app"], env["client"]
    try:
        app.state.worker_count = lambda: 3
        assert client.get("/health").json()["workers"] == 3

        def broken():
            raise ConnectionError("broker away")

        app.state.worker_count = broken
        assert client.get("/api/v1/health").json() == {"status": "ok", "workers": 0, "version": __version__}
    finally:
        app.state.worker_count = None


def test_openapi_lists_the_contract(env):
    spec = env["client"].get("/api/v1/openapi.json").json()
    paths = spec["paths"]
    for path, methods in {"/api/v1/health": {"get"}, "/api/v1/rigs": {"get", "post"},
                          "/api/v1/rigs/{rig_id}": {"get", "delete"}, "/api/v1/rigs/{rig_id}/neutral.png": {"get"},
                          "/api/v1/rigs/{rig_id}/impact/{bone}.png": {"get"}, "/api/v1/jobs": {"get", "post"},
                          "/api/v1/jobs/{job_id}": {"get"}, "/api/v1/jobs/{job_id}/events": {"get"},
                          "/api/v1/jobs/{job_id}/frames/{n}/preview.png": {"get"},
                          "/api/v1/jobs/{job_id}/animation": {"get"}, "/api/v1/jobs/{job_id}/cancel": {"post"}}.items():
        assert methods <= set(paths[path]), path
    assert "_boom" not in json.dumps(paths)
    schemes = spec["components"]["securitySchemes"]
    assert any(s.get("name") == "X-API-Key" and s.get("in") == "header" for s in schemes.values())
    upload = paths["/api/v1/jobs"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert {"rig_id", "frames", "options"} <= set(upload["properties"])


def test_unknown_route_is_a_json_404(env):
    assert_error(env["client"].get("/api/v1/nothing-here"), 404, "not_found", "/api/v1/nothing-here")
    assert_error(env["client"].get("/nothing-here"), 404, "not_found")  # "/" is the studio page


def test_wrong_method_is_a_json_405(env):
    resp = env["client"].put("/api/v1/rigs", headers=H(env))
    assert_error(resp, 405, "method_not_allowed", "PUT")
    assert "GET" in resp.headers.get("allow", "")


@pytest.mark.parametrize("query,field", [("limit=abc", "limit"), ("limit=101", "limit"), ("limit=0", "limit"),
                                         ("offset=-1", "offset")])
def test_validation_errors_name_the_field(env, query, field):
    assert_error(env["client"].get(f"/api/v1/rigs?{query}", headers=H(env)), 422, "invalid_request", field)


def test_job_state_filter_is_validated(env):
    assert_error(env["client"].get("/api/v1/jobs?state=sleeping", headers=H(env)), 422, "invalid_request", "state")


def test_unexpected_exception_is_a_500_without_internals(env):
    msg = assert_error(env["client"].get("/api/v1/_boom"), 500, "internal_error", "incident")
    assert "secret" not in msg and "RuntimeError" not in msg


def test_body_larger_than_the_limit_by_content_length(env):
    resp = env["client"].post("/api/v1/rigs", headers=H(env), files={"file": ("big.blend", b"\0" * (3 * MB))})
    assert_error(resp, 413, "upload_too_large", "1 MB")


def test_body_larger_than_the_limit_while_streaming(env):
    """No Content-Length (chunked): the body is counted as it arrives."""
    boundary = "xyz"

    def body():
        yield (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"big.blend\"\r\n"
               "Content-Type: application/octet-stream\r\n\r\n").encode()
        for _ in range(3):
            yield b"\0" * MB
        yield f"\r\n--{boundary}--\r\n".encode()

    resp = env["client"].post("/api/v1/rigs", headers={**H(env), "Content-Type": f"multipart/form-data; boundary={boundary}"},
                              content=body())
    assert_error(resp, 413, "upload_too_large", "1 MB")


def test_file_larger_than_the_upload_limit(env):
    """Past the middleware's slack for the multipart framing, the file itself is counted: 413 naming the limit."""
    before = sorted(p.name for p in (env["data"] / "tmp").iterdir())
    resp = env["client"].post("/api/v1/rigs", headers=H(env), files={"file": ("big.blend", b"\0" * (MB + MB // 2))})
    assert_error(resp, 413, "upload_too_large", "limit of 1 MB")
    assert sorted(p.name for p in (env["data"] / "tmp").iterdir()) == before
    assert list((env["data"] / "rigs").iterdir()) == []


def test_job_upload_larger_than_the_limit(env):
    files = [("frames", (f"f{i}.png", b"\0" * (MB * 8 // 10), "image/png")) for i in range(3)]
    resp = env["client"].post("/api/v1/jobs", headers=H(env), data={"rig_id": "x"}, files=files)
    assert_error(resp, 413, "upload_too_large")


def test_malformed_multipart_is_a_400(env):
    resp = env["client"].post("/api/v1/rigs", headers={**H(env), "Content-Type": "multipart/form-data"},
                              content=b"garbage")
    assert_error(resp, 400, "bad_request")


def test_upload_form_errors(env):
    c = env["client"]
    assert_error(c.post("/api/v1/rigs", headers=H(env), data={"armature": "A"}), 422, "invalid_request", "file")
    assert_error(c.post("/api/v1/rigs", headers=H(env), files={"file": ("r.blend", b"x")}, data={"colour": "red"}),
                 422, "invalid_request", "colour")
    assert_error(c.post("/api/v1/jobs", headers=H(env), files={"frames": ("a.png", b"x")}), 422, "invalid_request",
                 "rig_id")
    assert_error(c.post("/api/v1/jobs", headers=H(env), data={"rig_id": "nope"}), 422, "frames_invalid")
    assert_error(c.post("/api/v1/jobs", headers=H(env), data={"rig_id": "nope"}, files={"frames": ("a.png", b"x")}),
                 404, "rig_not_found")
    assert_error(c.post("/api/v1/jobs", headers=H(env), data={"rig_id": "nope", "fps": "fast"},
                        files={"frames": ("a.png", b"x")}), 422, "invalid_request", "fps")
    assert_error(c.post("/api/v1/jobs", headers=H(env), data={"rig_id": "nope", "start_frame": "-3"},
                        files={"frames": ("a.png", b"x")}), 422, "invalid_request", "start_frame")


def test_rig_upload_of_an_unsupported_type(env):
    resp = env["client"].post("/api/v1/rigs", headers=H(env), files={"file": ("rig.txt", b"hello")})
    assert_error(resp, 415, "rig_unsupported", ".blend")


def test_missing_things_are_404(env):
    c = env["client"]
    for path, code in [("/api/v1/rigs/nope", "rig_not_found"), ("/api/v1/rigs/nope/neutral.png", "rig_not_found"),
                       ("/api/v1/rigs/nope/impact/jaw.png", "rig_not_found"), ("/api/v1/jobs/nope", "job_not_found"),
                       ("/api/v1/jobs/nope/events", "job_not_found"), ("/api/v1/jobs/nope/animation", "job_not_found"),
                       ("/api/v1/jobs/nope/frames/0/preview.png", "job_not_found")]:
        assert_error(c.get(path, headers=H(env)), 404, code, "nope")
    assert_error(c.delete("/api/v1/rigs/nope", headers=H(env)), 404, "rig_not_found")
    assert_error(c.post("/api/v1/jobs/nope/cancel", headers=H(env)), 404, "job_not_found")
    assert_error(c.get("/api/v1/jobs/nope/animation?format=obj", headers=H(env)), 400, "format_unknown", "fbx")


def test_settings_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("RIGFIT_MAX_FRAMES", "7")
    monkeypatch.setenv("RIGFIT_DATA", str(tmp_path))
    monkeypatch.setenv("RIGFIT_RETENTION_DAYS", "0")
    s = Settings()
    assert (s.max_frames, s.data, s.retention_days) == (7, tmp_path, 0)
    assert Settings(max_frames=9).max_frames == 9  # explicit values win
    assert (s.max_upload_mb, s.max_image_pixels, s.lease_s, s.register_timeout_s) == (512, 4096 * 4096, 30, 600)
    with pytest.raises(ValueError):
        Settings(max_frames=0)


def test_factory_and_lifespan(monkeypatch, tmp_path):
    """`uvicorn --factory rigfit_api.main:create_app`: Settings from RIGFIT_*; the lifespan runs retention."""
    monkeypatch.setenv("RIGFIT_DATA", str(tmp_path))
    app = create_app()
    assert (tmp_path / "rigfit.db").is_file() and (tmp_path / "tmp").is_dir()
    with TestClient(app) as client:
        assert client.get("/health").status_code == 200
        assert app.state.retention._thread is not None and app.state.retention._thread.is_alive()
    assert app.state.retention._thread is None


def test_zip_helpers_refuse_unsafe_names(tmp_path):
    """Unit check of the zip guard on names a test client could not even send through the multipart layer."""
    from rigfit_api.errors import ApiError
    from rigfit_api.uploads import ZipLimits, extract_zip

    for name in ("/abs.png", "C:/x.png", "a/../../b.png", "..\\evil.png"):
        path = tmp_path / "z.zip"
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr(name, b"x")
        with pytest.raises(ApiError) as info:
            extract_zip(path, tmp_path / "out", ZipLimits(10, MB))
        assert info.value.code == "zip_unsafe" and info.value.status == 422
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.png"))


def test_image_header_sizes(tmp_path):
    import cv2
    import numpy as np

    from rigfit_api.uploads import image_size

    img = np.zeros((30, 50, 3), np.uint8)
    for ext in (".png", ".jpg", ".bmp", ".tif", ".webp"):
        ok, buf = cv2.imencode(ext, img)
        assert ok
        p = tmp_path / f"x{ext}"
        p.write_bytes(buf.tobytes())
        assert image_size(p) == (50, 30), ext
    (tmp_path / "junk.png").write_bytes(b"junk")
    assert image_size(tmp_path / "junk.png") is None
    assert image_size(tmp_path / "missing.png") is None
