"""/api/v1/jobs: a job's life through FastAPI's TestClient: frames ended through the store's queue (the protocol
trainers use), the event stream (and its resume), previews, the animation document, retention."""

from __future__ import annotations

import threading
import time

from rigfit_api.api import events as job_events
from rigfit_api.main import Retention
from api_helpers import assert_error
from rigfit_proto.bundle import bundle_id
from jobs_helpers import API, H, env, only_active, parse_sse, png, post_job, result  # noqa: F401 - env: a fixture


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
