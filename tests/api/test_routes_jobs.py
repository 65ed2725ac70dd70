"""/api/v1/jobs through FastAPI's TestClient: frames decoded and written at upload, every upload limit, options,
paging, cancel, isolation between keys, events, previews, animations and retention. No trainer: frames are
ended through the store's queue (claim / complete / fail), the protocol trainers use. The sample rig is
registered once for the module (a real `rigfit register` subprocess)."""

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


# -- creating jobs ----------------------------------------------------------------------------------------------

def test_image_frames_become_a_queued_job(env):
    frames = [(f"take_{i}.png", png(seed=i), "image/png") for i in (3, 1, 2)]
    resp = post_job(env, frames)
    assert resp.status_code == 202, resp.text
    job = resp.json()
    assert job["state"] == "queued" and job["id"]
    assert (job["frames_total"], job["frames_done"], job["eta_s"], job["error"]) == (3, 0, None, None)
    assert job["rig_id"] == env["rig"]["id"]
    folder = env["data"] / "jobs" / job["id"] / "frames"
    assert sorted(p.name for p in folder.iterdir()) == ["0.png", "1.png", "2.png"]
    for n, (_, data, _) in enumerate(frames):  # upload order, pixels kept (same size)
        want = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert np.array_equal(cv2.imread(str(folder / f"{n}.png")), want)
    assert [f.source for f in env["store"].frames(job["id"])] == ["take_3.png", "take_1.png", "take_2.png"]
    info = json.loads((env["data"] / "jobs" / job["id"] / "job.json").read_text())
    assert (info["fps"], info["start_frame"]) == (24.0, 0)
    assert env["client"].get(f"{API}/jobs/{job['id']}", headers=H(env)).json() == job
    assert list((env["data"] / "tmp").iterdir()) == []


def test_frames_are_conformed_to_the_registration(env):
    """Grayscale is expanded, RGBA composited on the background, other sizes of the same aspect resampled."""
    resp = post_job(env, [("gray.png", png(512, 512, 1, value=200), "image/png"),
                          ("clear.png", png(128, 128, 4, value=0), "image/png")])
    assert resp.status_code == 202, resp.text
    folder = env["data"] / "jobs" / resp.json()["id"] / "frames"
    gray, clear = (cv2.imread(str(folder / f"{n}.png"), cv2.IMREAD_UNCHANGED) for n in (0, 1))
    assert gray.shape == clear.shape == (256, 256, 3)
    assert (gray == 200).all() and (clear == 0).all()


def test_zip_of_frames_in_natural_order(env):
    entries = {"take/": b"", "take/f10.png": png(seed=10), "take/f2.png": png(seed=2), "take/f1.png": png(seed=1),
               "take/readme.txt": b"notes", "__MACOSX/take/._f1.png": b"junk", "take/.hidden.png": b"junk"}
    resp = post_job(env, [("frames.zip", zip_bytes(entries), "application/zip")])
    assert resp.status_code == 202, resp.text
    job = resp.json()
    assert job["frames_total"] == 3
    assert [f.source for f in env["store"].frames(job["id"])] == ["take/f1.png", "take/f2.png", "take/f10.png"]
    got = cv2.imread(str(env["data"] / "jobs" / job["id"] / "frames" / "2.png"))
    assert np.array_equal(got, cv2.imdecode(np.frombuffer(entries["take/f10.png"], np.uint8), cv2.IMREAD_COLOR))


def test_video_frames_and_fps(env):
    resp = post_job(env, [("clip.mp4", video(4, fps=10), "video/mp4")], start_frame="5")
    assert resp.status_code == 202, resp.text
    job = resp.json()
    assert job["frames_total"] == 4
    assert [f.source for f in env["store"].frames(job["id"])] == [f"clip.mp4#{i}" for i in range(4)]
    info = json.loads((env["data"] / "jobs" / job["id"] / "job.json").read_text())
    assert (info["fps"], info["start_frame"]) == (10.0, 5)
    assert cv2.imread(str(env["data"] / "jobs" / job["id"] / "frames" / "3.png")).shape == (256, 256, 3)


def test_file_without_a_usable_name_is_sniffed(env):
    resp = post_job(env, [("blob", png(seed=4), "application/octet-stream")])
    assert resp.status_code == 202, resp.text
    assert [f.source for f in env["store"].frames(resp.json()["id"])] == ["blob"]


def _symlink(name, info):
    info.create_system = 3
    info.external_attr = (0o120777 << 16)


def encrypted_zip() -> bytes:
    """A zip whose entry says it is encrypted (flag bit 0 in the local and central headers)."""
    data = bytearray(zip_bytes({"a.png": png()}))
    for sig, off in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        at = data.index(sig) + off
        data[at] |= 0x1
    return bytes(data)


LIMITS = {
    "too_many_images": (lambda: [(f"f{i}.png", png(64, 64, seed=i), "image/png") for i in range(MAX_FRAMES + 1)],
                        422, "too_many_frames", str(MAX_FRAMES)),
    "far_too_many_images": (lambda: [(f"f{i}.png", b"x", "image/png") for i in range(MAX_FRAMES + 3)], 422,
                            "too_many_frames", str(MAX_FRAMES)),
    "too_many_in_zip": (lambda: [("z.zip", zip_bytes({f"f{i}.png": png(64, 64, seed=i) for i in range(MAX_FRAMES + 1)}),
                                  "application/zip")], 422, "too_many_frames", str(MAX_FRAMES)),
    "too_many_in_video": (lambda: [("long.mp4", video(MAX_FRAMES + 2), "video/mp4")], 422, "too_many_frames",
                          str(MAX_FRAMES)),
    "image_too_large_png": (lambda: [("big.png", png(700, 700, value=1), "image/png")], 422, "image_too_large",
                            "big.png"),
    "image_too_large_jpeg": (lambda: [("ok.png", png(), "image/png"), ("big.jpg", jpeg(800, 800), "image/jpeg")],
                             422, "image_too_large", "big.jpg"),
    "image_too_large_in_zip": (lambda: [("z.zip", zip_bytes({"a/big.png": png(700, 700, value=1)}), "application/zip")],
                               422, "image_too_large", "a/big.png"),
    "video_too_large": (lambda: [("wide.mp4", video(2, 640, 640), "video/mp4")], 422, "image_too_large", "wide.mp4"),
    "wrong_aspect_ratio": (lambda: [("wide.png", png(320, 256), "image/png")], 422, "frame_invalid", "aspect ratio"),
    "video_wrong_aspect_ratio": (lambda: [("wide.mp4", video(2, 96, 64), "video/mp4")], 422, "frame_invalid",
                                 "aspect ratio"),
    "tiny_frame": (lambda: [("tiny.png", png(16, 16), "image/png")], 422, "frame_invalid", "tiny.png"),
    "corrupt_image": (lambda: [("broken.png", b"\x89PNG\r\n\x1a\n" + b"\0" * 50, "image/png")], 422, "frame_invalid",
                      "broken.png"),
    "second_frame_bad": (lambda: [("good.png", png(), "image/png"), ("bad.jpg", b"not a jpeg", "image/jpeg")], 422,
                         "frame_invalid", "frame 1"),
    "empty_zip": (lambda: [("empty.zip", zip_bytes({}), "application/zip")], 422, "frames_invalid", "no images"),
    "zip_without_images": (lambda: [("docs.zip", zip_bytes({"a.txt": b"x", "b/": b""}), "application/zip")], 422,
                           "frames_invalid", "no images"),
    "zip_dot_dot_entry": (lambda: [("evil.zip", zip_bytes({"ok.png": png(), "../evil.png": png()}), "application/zip")],
                          422, "zip_unsafe", "../evil.png"),
    "zip_absolute_entry": (lambda: [("evil.zip", zip_bytes({"/tmp/evil.png": png()}), "application/zip")], 422,
                           "zip_unsafe", "outside"),
    "zip_symlink": (lambda: [("link.zip", zip_bytes({"link.png": b"/etc/passwd"}, tweak=_symlink), "application/zip")],
                    422, "zip_unsafe", "symbolic link"),
    "zip_encrypted": (lambda: [("secret.zip", encrypted_zip(), "application/zip")], 422,
                      "zip_unsafe", "encrypted"),
    "zip_bomb_ratio": (lambda: [("bomb.zip", zip_bytes({"bomb.png": b"\0" * (8 * MB)}), "application/zip")], 422,
                       "zip_unsafe", "bomb"),
    "zip_bomb_total": (lambda: [("bomb.zip", zip_bytes({f"b{i}.png": b"\0" * (9 * MB) for i in range(2)}),
                                 "application/zip")], 422, "zip_unsafe", "unpacks to"),
    "zip_corrupt": (lambda: [("bad.zip", b"PK\x03\x04" + b"\x01" * 200, "application/zip")], 422, "zip_invalid",
                    "bad.zip"),
    "video_without_frames": (lambda: [("empty.avi", video(0, ext="avi"), "video/x-msvideo")], 422, "frames_invalid",
                             "no frames"),
    "unreadable_video": (lambda: [("junk.mp4", b"\0\0\0\x18ftypmp42" + b"\0" * 100, "video/mp4")], 422,
                         "frames_invalid", "junk.mp4"),  # and no server path in the message (checked below)
    "video_and_image": (lambda: [("a.png", png(), "image/png"), ("clip.mp4", video(2), "video/mp4")], 422,
                        "frames_invalid", "not a mix"),
    "two_zips": (lambda: [("a.zip", zip_bytes({"a.png": png()}), "application/zip"),
                          ("b.zip", zip_bytes({"b.png": png()}), "application/zip")], 422, "frames_invalid", "mix"),
    "unknown_type": (lambda: [("notes.txt", b"hello", "text/plain")], 422, "frames_invalid", "notes.txt"),
    "upload_too_large": (lambda: [("huge.png", b"\0" * (MAX_UPLOAD_MB * MB + MB // 2), "image/png")], 413,
                         "upload_too_large", f"{MAX_UPLOAD_MB} MB"),
    "request_too_large": (lambda: [(f"h{i}.png", b"\0" * (2 * MB), "image/png") for i in range(3)], 413,
                          "upload_too_large", f"{MAX_UPLOAD_MB} MB"),
}


@pytest.mark.parametrize("case", list(LIMITS))
def test_every_limit_and_bad_input_is_a_4xx_that_leaves_nothing(env, case):
    make, status, code, needle = LIMITS[case]
    before = snapshot(env)
    resp = post_job(env, make())
    msg = assert_error(resp, status, code, needle)
    print(f"BAD-INPUT | {case} | {resp.status_code} {code} | {msg} |")  # `pytest -s` lists every answer
    assert str(env["data"].parent) not in msg, "an error message shows a server path"
    assert snapshot(env) == before


def test_options(env):
    c = env["client"]
    ok = post_job(env, [("a.png", png(), "image/png")],
                  options=json.dumps({"method": "cmaes", "budget": {"renders": 50}, "bones": ["jaw", "lip.T"]}))
    assert ok.status_code == 202, ok.text
    assert ok.json()["options"] == {"method": "cmaes", "budget": {"renders": 50}, "bones": ["jaw", "lip.T"]}
    assert env["store"].get_job(None, ok.json()["id"]).options == ok.json()["options"]
    head = post_job(env, [("a.png", png(), "image/png")],  # the head bone is a name `bones` may hold (head_motion)
                    options=json.dumps({"bones": ["jaw", "head"], "head_motion": True}))
    assert head.status_code == 202, head.text
    before = snapshot(env)
    for options, status, code, needle in [
            ('{"smoothing": 1.5}', 400, "bad_options", "smoothing"),
            ('{"head_motion": "maybe"}', 400, "bad_options", "head_motion"),
            ('{"colour": "red"}', 422, "option_unsupported", "colour"),
            ("{not json", 400, "bad_options", "JSON"),
            ("[1, 2]", 400, "bad_options", "object"),
            ('{"expressiveness": 5}', 400, "bad_options", "expressiveness"),
            ('{"method": "magic"}', 400, "bad_options", "magic"),
            ('{"bones": ["jaw", "tail"]}', 400, "bad_options", "tail")]:
        assert_error(post_job(env, [("a.png", png(), "image/png")], options=options), status, code, needle)
    assert snapshot(env) == before
    assert c.get(f"{API}/jobs/{ok.json()['id']}", headers=H(env)).json()["options"]["method"] == "cmaes"


def test_isolation_between_keys(env):
    c = env["client"]
    assert_error(post_job(env, [("a.png", png(), "image/png")], who="bob"), 404, "rig_not_found")
    job = post_job(env, [("a.png", png(), "image/png")]).json()
    jid = job["id"]
    (env["data"] / "jobs" / jid / "previews").mkdir()
    (env["data"] / "jobs" / jid / "previews" / "0.png").write_bytes(png())
    for method, suffix in [("GET", ""), ("GET", "/events"), ("GET", "/animation"), ("GET", "/animation?format=fbx"),
                           ("GET", "/frames/0/preview.png"), ("POST", "/cancel")]:
        other = c.request(method, f"{API}/jobs/{jid}{suffix}", headers=H(env, "bob"))
        missing = c.request(method, f"{API}/jobs/{'0' * 32}{suffix}", headers=H(env, "bob"))
        assert_error(other, 404, "job_not_found")
        assert other.json()["error"]["message"].replace(jid, "ID") == missing.json()["error"]["message"].replace("0" * 32, "ID")
    assert jid not in {j["id"] for j in c.get(f"{API}/jobs?limit=100", headers=H(env, "bob")).json()["items"]}
    assert c.get(f"{API}/jobs/{jid}", headers=H(env)).json()["state"] == "queued"


def test_paging_and_state_filter(env):
    c = env["client"]
    bob_rig = c.post(f"{API}/rigs", headers=H(env, "bob"),
                     files={"file": ("s.blend", (env["data"] / "rigs" / env["rig"]["id"] / "upload" / "sample.blend").read_bytes())})
    assert bob_rig.status_code == 201, bob_rig.text
    ids = []
    for i in range(3):
        resp = post_job(env, [("a.png", png(seed=i), "image/png")], who="bob", rig_id=bob_rig.json()["id"])
        assert resp.status_code == 202, resp.text
        ids.append(resp.json()["id"])
    assert c.post(f"{API}/jobs/{ids[0]}/cancel", headers=H(env, "bob")).status_code == 200
    page = c.get(f"{API}/jobs?limit=2", headers=H(env, "bob")).json()
    assert (page["total"], page["offset"], page["limit"]) == (3, 0, 2)
    assert [j["id"] for j in page["items"]] == [ids[2], ids[1]]  # newest first
    assert [j["id"] for j in c.get(f"{API}/jobs?limit=2&offset=2", headers=H(env, "bob")).json()["items"]] == [ids[0]]
    cancelled = c.get(f"{API}/jobs?state=cancelled", headers=H(env, "bob")).json()
    assert (cancelled["total"], [j["id"] for j in cancelled["items"]]) == (1, [ids[0]])
    assert c.get(f"{API}/jobs?state=queued", headers=H(env, "bob")).json()["total"] == 2
    assert_error(c.get(f"{API}/jobs?limit=101", headers=H(env, "bob")), 422, "invalid_request", "limit")


def test_cancel(env):
    c = env["client"]
    jid = post_job(env, [("a.png", png(), "image/png"), ("b.png", png(seed=1), "image/png")]).json()["id"]
    resp = c.post(f"{API}/jobs/{jid}/cancel", headers=H(env))
    assert resp.status_code == 200, resp.text
    job = resp.json()
    assert job["state"] == "cancelled" and job["finished_at"] and job["eta_s"] is None
    assert_error(c.post(f"{API}/jobs/{jid}/cancel", headers=H(env)), 409, "job_finished", "cancelled")
    events = parse_sse(c.get(f"{API}/jobs/{jid}/events", headers=H(env)).text)
    assert events[-1]["event"] == "done" and events[-1]["data"]["state"] == "cancelled"
    assert_error(c.get(f"{API}/jobs/{jid}/animation?format=bvh", headers=H(env)), 409, "animation_empty")


# -- a job's life: queue, events, previews, animation -----------------------------------------------------------

def test_job_life_events_previews_and_animation(env):
    c, store = env["client"], env["store"]
    resp = post_job(env, [(f"{i}.png", png(seed=i), "image/png") for i in range(3)], fps="30", start_frame="10")
    jid = resp.json()["id"]
    only_active(env, jid)
    claim = store.claim("trainer-1", 30)
    assert (claim.job_id, claim.n) == (jid, 0)
    assert claim.frame_path == f"jobs/{jid}/frames/0.png" and (env["data"] / claim.frame_path).is_file()
    assert (env["data"] / claim.reg_path / "registration.json").is_file()
    job = c.get(f"{API}/jobs/{jid}", headers=H(env)).json()
    assert job["state"] == "running" and job["eta_s"] is None
    # JSON while running: what is done so far, marked partial; other formats wait for the end
    partial = c.get(f"{API}/jobs/{jid}/animation", headers=H(env))
    assert partial.status_code == 200 and partial.headers["x-rigfit-partial"] == "true"
    assert partial.json()["partial"] is True and partial.json()["frames"] == []
    assert_error(c.get(f"{API}/jobs/{jid}/animation?format=fbx", headers=H(env)), 409, "job_not_finished")
    assert_error(c.get(f"{API}/jobs/{jid}/animation?format=obj", headers=H(env)), 400, "format_unknown")
    assert store.complete(claim, result("0.png", 0.25, 0.9), 0.25, 1.5)
    job = c.get(f"{API}/jobs/{jid}", headers=H(env)).json()
    assert job["frames_done"] == 1 and job["eta_s"] is not None and job["eta_s"] >= 0
    store.fail(store.claim("trainer-1", 30), "no face found")
    assert store.complete(store.claim("trainer-1", 30), result("2.png", 0.5), 0.5, 1.0)
    job = c.get(f"{API}/jobs/{jid}", headers=H(env)).json()
    assert (job["state"], job["frames_done"], job["frames_failed"], job["eta_s"]) == ("completed", 2, 1, 0.0)
    assert "1" in job["error"]

    # events: every ended frame in done_seq order, progress, done; ids resume with Last-Event-ID
    stream = c.get(f"{API}/jobs/{jid}/events", headers=H(env))
    assert stream.status_code == 200 and stream.headers["content-type"].startswith("text/event-stream")
    events = [e for e in parse_sse(stream.text) if "event" in e]
    frames = [e for e in events if e["event"] == "frame"]
    assert [e["data"]["n"] for e in frames] == [0, 1, 2]
    ids = [int(e["id"]) for e in frames]
    assert ids == sorted(ids) and len(set(ids)) == 3
    assert frames[0]["data"]["loss"] == 0.25 and frames[0]["data"]["confidence"] == 0.9
    assert frames[0]["data"]["preview_url"] == f"/api/v1/jobs/{jid}/frames/0/preview.png"
    assert frames[1]["data"]["state"] == "failed" and frames[1]["data"]["error"] == "no face found"
    progress = [e for e in events if e["event"] == "progress"][-1]["data"]
    assert (progress["frames_done"], progress["frames_total"], progress["eta_s"]) == (2, 3, 0.0)
    assert events[-1]["event"] == "done" and events[-1]["data"] == {"state": "completed", "error": job["error"]}
    assert int(events[-1]["id"]) == ids[-1]
    resumed = parse_sse(c.get(f"{API}/jobs/{jid}/events", headers={**H(env), "Last-Event-ID": str(ids[0])}).text)
    assert [e["data"]["n"] for e in resumed if e.get("event") == "frame"] == [1, 2]
    assert_error(c.get(f"{API}/jobs/{jid}/events", headers={**H(env), "Last-Event-ID": "abc"}), 422, "invalid_request")

    # previews: 404 until the trainer writes them
    assert_error(c.get(f"{API}/jobs/{jid}/frames/0/preview.png", headers=H(env)), 404, "preview_not_ready")
    assert_error(c.get(f"{API}/jobs/{jid}/frames/3/preview.png", headers=H(env)), 404, "frame_not_found")
    sheet = png(768, 256)
    (env["data"] / "jobs" / jid / "previews").mkdir()
    (env["data"] / "jobs" / jid / "previews" / "0.png").write_bytes(sheet)
    got = c.get(f"{API}/jobs/{jid}/frames/0/preview.png", headers=H(env))
    assert got.status_code == 200 and got.headers["content-type"] == "image/png" and got.content == sheet

    # the animation: done frames in n order at start_frame + n, the fields fit_frames writes
    anim = c.get(f"{API}/jobs/{jid}/animation?format=json", headers=H(env))
    assert anim.headers["x-rigfit-partial"] == "false"
    doc = anim.json()
    reg_dir = env["data"] / "rigs" / env["rig"]["id"] / "reg"
    assert doc["format"] == "rigfit.animation/1" and "partial" not in doc
    assert (doc["fps"], doc["start_frame"], doc["armature"]) == (30.0, 10, "Armature")
    assert doc["rig_sha256"] == env["rig"]["registration"]["rig"]["sha256"]
    assert doc["registration_bundle"] == bundle_id(reg_dir) and doc["method"] == "flow"  # the default: exact rig model
    assert [(f["frame"], f["source"], f["loss"]) for f in doc["frames"]] == [(10, "0.png", 0.25), (12, "2.png", 0.5)]
    assert doc["frames"][0]["bones"]["jaw"]["rotation_quaternion"] == [1.0, 0.0, 0.0, 0.0]

    # an export through the renderer's subprocess, cached for the finished job
    fbx = c.get(f"{API}/jobs/{jid}/animation?format=fbx", headers=H(env))
    assert fbx.status_code == 200, fbx.text
    cached = env["data"] / "jobs" / jid / "animation.fbx"
    assert cached.read_bytes() == fbx.content and len(fbx.content) > 1000
    assert f'filename="{jid}.fbx"' in fbx.headers["content-disposition"]
    mtime = cached.stat().st_mtime_ns
    assert c.get(f"{API}/jobs/{jid}/animation?format=fbx", headers=H(env)).content == fbx.content
    assert cached.stat().st_mtime_ns == mtime
    for fmt, magic in (("bvh", b"HIERARCHY"), ("glb", b"glTF"), ("blend", b"BLENDER")):  # the other exports
        got = c.get(f"{API}/jobs/{jid}/animation?format={fmt}", headers=H(env))
        assert got.status_code == 200 and got.content.startswith(magic), (fmt, got.status_code, got.content[:80])
    assert list((env["data"] / "tmp").iterdir()) == []


def test_live_event_stream(env, monkeypatch):
    """The stream follows a running job: progress as frames end, heartbeats while idle, done at the end."""
    monkeypatch.setattr(job_events, "POLL_S", 0.05)
    monkeypatch.setattr(job_events, "HEARTBEAT_S", 0.2)
    store = env["store"]
    jid = post_job(env, [("a.png", png(seed=7), "image/png"), ("b.png", png(seed=8), "image/png")]).json()["id"]
    only_active(env, jid)

    def trainer():
        time.sleep(0.5)
        cl = store.claim("trainer-live", 30)
        time.sleep(0.4)
        store.complete(cl, result("a.png", 0.1), 0.1, 0.4)
        time.sleep(0.4)
        cl = store.claim("trainer-live", 30)
        store.complete(cl, result("b.png", 0.2), 0.2, 0.1)

    t = threading.Thread(target=trainer)
    t.start()
    try:
        text = env["client"].get(f"{API}/jobs/{jid}/events", headers=H(env)).text
    finally:
        t.join()
    events = parse_sse(text)
    assert any("comment" in e for e in events), text
    named = [e for e in events if "event" in e]
    states = [e["data"]["state"] for e in named if e["event"] == "progress"]
    assert states[0] == "queued" and "running" in states and states[-1] == "completed", states
    assert [e["data"]["n"] for e in named if e["event"] == "frame"] == [0, 1]
    assert named[-1]["event"] == "done" and named[-1]["data"]["state"] == "completed"


def test_retention_deletes_old_ended_jobs(env):
    store, settings = env["store"], env["settings"]
    owner = env["owners"]["alice"]
    ended = post_job(env, [("a.png", png(), "image/png")]).json()["id"]
    env["client"].post(f"{API}/jobs/{ended}/cancel", headers=H(env))
    active = post_job(env, [("a.png", png(), "image/png")]).json()["id"]
    later = time.time() + 31 * 86400
    keep_all = Retention(settings.model_copy(update={"retention_days": 0}), store)
    assert keep_all.sweep(now=later) == []
    assert store.get_job(owner, ended) is not None
    assert Retention(settings, store).sweep(now=time.time()) == []  # nothing is 30 days old yet
    deleted = Retention(settings, store).sweep(now=later)
    assert ended in deleted and active not in deleted
    assert store.get_job(owner, ended) is None and not (env["data"] / "jobs" / ended).exists()
    assert store.get_job(owner, active) is not None and (env["data"] / "jobs" / active / "frames" / "0.png").is_file()
    assert_error(env["client"].get(f"{API}/jobs/{ended}", headers=H(env)), 404, "job_not_found")
