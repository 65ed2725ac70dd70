"""Helpers and the module fixture of the /jobs route tests (tests/api is on sys.path when they run)."""

from __future__ import annotations

import io
import json
import threading
import time
import zipfile

import av
import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from rigfit_api.api import events as job_events
from rigfit_api.main import Retention, create_app
from api_helpers import assert_error
from rigfit_api.settings import Settings
from rigfit_proto.bundle import bundle_id

API = "/api/v1"
MAX_FRAMES = 6
MAX_PIXELS = 600 * 600
MAX_UPLOAD_MB = 4
MB = 1024 * 1024


# -- helpers ---------------------------------------------------------------------------------------------------

def png(w=256, h=256, channels=3, value=None, seed=0) -> bytes:
    rng = np.random.default_rng(seed)
    shape = (h, w) if channels == 1 else (h, w, channels)
    img = rng.integers(0, 255, shape, dtype=np.uint8) if value is None else np.full(shape, value, np.uint8)
    return cv2.imencode(".png", img)[1].tobytes()


def jpeg(w, h) -> bytes:
    return cv2.imencode(".jpg", np.zeros((h, w, 3), np.uint8))[1].tobytes()


def zip_bytes(entries: dict[str, bytes], *, compression=zipfile.ZIP_DEFLATED, tweak=None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression) as zf:
        for name, data in entries.items():
            info = zipfile.ZipInfo(name)
            info.compress_type = compression
            if tweak:
                tweak(name, info)
            zf.writestr(info, data)
    return buf.getvalue()


def video(n: int, w=64, h=64, fps=10, ext="mp4") -> bytes:
    buf = io.BytesIO()
    with av.open(buf, "w", format={"mp4": "mp4", "avi": "avi"}[ext]) as c:
        s = c.add_stream("mpeg4", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        c.start_encoding()
        for i in range(n):
            frame = av.VideoFrame.from_ndarray(np.full((h, w, 3), 30 * i % 255, np.uint8), format="rgb24")
            for p in s.encode(frame):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return buf.getvalue()


def parse_sse(text: str) -> list[dict]:
    """[{"id", "event", "data"} | {"comment"}] of an event stream."""
    out = []
    for block in text.split("\n\n"):
        lines = [ln for ln in block.split("\n") if ln]
        if not lines:
            continue
        if all(ln.startswith(":") for ln in lines):
            out.append({"comment": lines[0][1:].strip()})
            continue
        ev = {}
        for ln in lines:
            key, _, value = ln.partition(": ")
            ev[key] = value
        if "data" in ev:
            ev["data"] = json.loads(ev["data"])
        out.append(ev)
    return out




@pytest.fixture(scope="module")
def env(tmp_path_factory, sample_rig_blend):
    data = tmp_path_factory.mktemp("api-jobs")
    settings = Settings(data=data, database=None, broker=None, max_frames=MAX_FRAMES, max_image_pixels=MAX_PIXELS,
                        max_upload_mb=MAX_UPLOAD_MB, retention_days=30, register_timeout_s=300)
    app = create_app(settings)
    client = TestClient(app)
    store = app.state.store
    keys = {name: store.create_key(name) for name in ("alice", "bob")}
    with open(sample_rig_blend, "rb") as f:
        resp = client.post(f"{API}/rigs", headers={"X-API-Key": keys["alice"]}, files={"file": ("sample.blend", f)})
    assert resp.status_code == 201, resp.text
    owners = {name: store.authenticate(k) for name, k in keys.items()}
    return {"app": app, "client": client, "store": store, "keys": keys, "owners": owners, "data": data,
            "rig": resp.json(), "settings": settings}


def H(env, who="alice") -> dict:
    return {"X-API-Key": env["keys"][who]}


def post_job(env, files, who="alice", rig_id=None, **fields):
    parts = [("frames", f) for f in files]
    return env["client"].post(f"{API}/jobs", headers=H(env, who), data={"rig_id": rig_id or env["rig"]["id"], **fields},
                              files=parts)


def only_active(env, job_id: str) -> None:
    """Cancel every other queued/running job, so the store's queue hands out this job's frames."""
    store = env["store"]
    for owner in env["owners"].values():
        items, _ = store.list_jobs(owner, 0, 100)
        for j in items:
            if j.id != job_id and j.state in ("queued", "running"):
                store.cancel_job(owner, j.id)


def result(source: str, loss: float, confidence=None) -> dict:
    return {"source": source, "loss": loss, "confidence": confidence, "flags": [],
            "bones": {"jaw": {"location": [0.0, 0.0, 0.0], "rotation_quaternion": [1.0, 0.0, 0.0, 0.0]}},
            "shape_keys": {}}


def snapshot(env) -> tuple:
    data = env["data"]
    totals = tuple(env["store"].list_jobs(o, 0, 1)[1] for o in env["owners"].values())
    return (sorted(p.name for p in (data / "jobs").iterdir()), sorted(p.name for p in (data / "tmp").iterdir()), totals)


