"""Store: opening, schema, rigs and jobs (creation, paging, filters, owner isolation, cancel, retention),
on SQLite and PostgreSQL (`store_url`)."""

from __future__ import annotations

import multiprocessing
import sqlite3
import uuid

import pytest

from rigfit_api.store import Conflict, NotFound, Store
from api_helpers import Clock, clock, store  # noqa: F401  (fixtures)
from rigfit_api.store.engine import resolve_url




def uid() -> str:
    return uuid.uuid4().hex


def add_rig(store, owner, sha="s" * 64, rig_id=None, **kw):
    return store.add_rig(owner, rig_id or uid(), sha, kw.get("filename", "rig.glb"), kw.get("options", {}),
                         kw.get("registration", {"format": "rigfit.registration/1"}))


# ---- opening and schema

def test_default_database_is_a_wal_sqlite_file_in_data(tmp_path):
    data = tmp_path / "data"
    with Store.open(None, data) as s:
        assert s.dialect == "sqlite"
        s.create_schema()
        s.create_schema()  # idempotent
        assert s.has_keys() is False
    db = data / "rigfit.db"
    assert db.is_file()
    assert sqlite3.connect(db).execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_urls():
    assert resolve_url("postgresql://u@h:5/db", None) == "postgresql+psycopg://u@h:5/db"
    assert resolve_url("postgres://u@h/db", None) == "postgresql+psycopg://u@h/db"
    assert resolve_url("sqlite:////x/y.db", None) == "sqlite:////x/y.db"
    with pytest.raises(ValueError):
        resolve_url("mysql://h/db", None)
    with pytest.raises(ValueError):
        Store.open("sqlite://", None)  # in-memory: not shareable between processes


def _create_schema_in_child(url: str, data: str) -> None:
    s = Store.open(url, data)
    s.create_schema()
    s.create_key(f"k{uuid.uuid4().hex[:8]}")
    s.close()


def test_create_schema_concurrently_from_processes(store_url, tmp_path):
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_create_schema_in_child, args=(store_url, str(tmp_path))) for _ in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0, 0]
    with Store.open(store_url, tmp_path) as s:
        assert len(s.list_keys()) == 3


# ---- rigs

def test_rig_roundtrip_and_dedupe_per_owner(store):
    reg = {"format": "rigfit.registration/1", "facial_controls": [{"name": "Chin", "vertices": 154}],
           "camera": {"resolution": [256, 256], "lens_mm": None}}
    rig = add_rig(store, "alice", options={"armature": "Armature"}, registration=reg)
    assert rig.owner == "alice" and rig.registration == reg and rig.reg_path == f"rigs/{rig.id}/reg"
    assert store.find_rig("alice", "s" * 64) == rig
    assert store.get_rig("alice", rig.id) == rig
    assert list(store.get_rig("alice", rig.id).registration["camera"]) == ["resolution", "lens_mm"]  # key order kept
    assert store.find_rig("alice", "t" * 64) is None
    with pytest.raises(Conflict):
        add_rig(store, "alice")                    # same owner, same file
    with pytest.raises(Conflict):
        add_rig(store, "alice", sha="u" * 64, rig_id=rig.id)   # id taken
    # another owner: the same file is a separate rig, and alice's is invisible to bob
    assert store.find_rig("bob", "s" * 64) is None
    assert store.get_rig("bob", rig.id) is None
    bob_rig = add_rig(store, "bob")
    assert bob_rig.id != rig.id and store.find_rig("bob", "s" * 64) == bob_rig


def test_list_rigs_paging_and_isolation(store, clock):
    ids = []
    for i in range(5):
        clock.t += 1
        ids.append(add_rig(store, "alice", sha=f"{i:064d}").id)
    add_rig(store, "bob", sha="b" * 64)
    page, total = store.list_rigs("alice", 0, 2)
    assert total == 5 and [r.id for r in page] == ids[::-1][:2]   # newest first
    page, total = store.list_rigs("alice", 4, 10)
    assert total == 5 and [r.id for r in page] == [ids[0]]
    assert store.list_rigs("carol", 0, 10) == ([], 0)
    with pytest.raises(ValueError):
        store.list_rigs("alice", -1, 10)
    with pytest.raises(ValueError):
        store.list_rigs("alice", 0, 0)


def test_delete_rig(store):
    rig = add_rig(store, "alice")
    assert store.delete_rig("bob", rig.id) is False           # not bob's
    job = store.create_job("alice", uid(), rig.id, {}, ["a.png"])
    with pytest.raises(Conflict):
        store.delete_rig("alice", rig.id)                      # a queued job uses it
    store.cancel_job("alice", job.id)
    assert store.delete_rig("alice", rig.id) is True
    assert store.get_rig("alice", rig.id) is None
    assert store.delete_rig("alice", rig.id) is False
    assert store.get_job("alice", job.id).rig_id == rig.id    # ended jobs keep their rig id


# ---- jobs

def test_create_and_get_job(store, clock):
    rig = add_rig(store, "alice")
    opts = {"method": "cmaes", "budget": {"renders": 200}, "bones": ["Chin"], "smoothing": 0.5}
    jid = uid()
    job = store.create_job("alice", jid, rig.id, opts, ["clip.mp4#0", "clip.mp4#1", "clip.mp4#2"])
    assert (job.id, job.state, job.frames_total, job.frames_done, job.frames_failed) == (jid, "queued", 3, 0, 0)
    assert job.options == opts and job.created_at == clock.t and job.started_at is None and not job.ended
    assert store.get_job("alice", jid) == job
    assert store.get_job(None, jid) == job       # trainers: any owner
    assert store.get_job("bob", jid) is None     # isolation
    assert store.get_job("alice", uid()) is None
    frames = store.frames(jid)
    assert [(f.n, f.source, f.state, f.attempts) for f in frames] == [
        (0, "clip.mp4#0", "queued", 0), (1, "clip.mp4#1", "queued", 0), (2, "clip.mp4#2", "queued", 0)]
    assert frames[1].frame_path == f"jobs/{jid}/frames/1.png"
    assert store.frame(jid, 2) == frames[2] and store.frame(jid, 3) is None
    assert store.ended_frames(jid) == []


def test_create_job_errors(store):
    rig = add_rig(store, "alice")
    with pytest.raises(NotFound):
        store.create_job("bob", uid(), rig.id, {}, ["a"])     # not bob's rig
    with pytest.raises(NotFound):
        store.create_job("alice", uid(), uid(), {}, ["a"])
    with pytest.raises(ValueError):
        store.create_job("alice", uid(), rig.id, {}, [])
    jid = uid()
    store.create_job("alice", jid, rig.id, {}, ["a"])
    with pytest.raises(Conflict):
        store.create_job("alice", jid, rig.id, {}, ["a"])


def test_list_jobs_paging_filter_isolation(store, clock):
    rig = add_rig(store, "alice")
    ids = []
    for _ in range(5):
        clock.t += 1
        ids.append(store.create_job("alice", uid(), rig.id, {}, ["a", "b"]).id)
    bob_rig = add_rig(store, "bob")
    store.create_job("bob", uid(), bob_rig.id, {}, ["a"])
    store.cancel_job("alice", ids[1])
    page, total = store.list_jobs("alice", 0, 3)
    assert total == 5 and [j.id for j in page] == ids[::-1][:3]
    page, total = store.list_jobs("alice", 3, 3)
    assert total == 5 and [j.id for j in page] == [ids[1], ids[0]]
    page, total = store.list_jobs("alice", 0, 10, state="cancelled")
    assert total == 1 and [j.id for j in page] == [ids[1]]
    page, total = store.list_jobs("alice", 0, 10, state="queued")
    assert total == 4 and ids[1] not in {j.id for j in page}
    assert store.list_jobs("alice", 0, 10, state="completed") == ([], 0)
    assert store.list_jobs("bob", 0, 10)[1] == 1
    assert store.list_jobs("carol", 0, 10) == ([], 0)
    with pytest.raises(ValueError):
        store.list_jobs("alice", 0, 10, state="done")
    with pytest.raises(ValueError):
        store.list_jobs("alice", 0, -1)


def test_cancel_job(store, clock):
    rig = add_rig(store, "alice")
    jid = store.create_job("alice", uid(), rig.id, {}, ["a", "b"]).id
    assert store.cancel_job("bob", jid) is None
    assert store.get_job("alice", jid).state == "queued"
    clock.t += 5
    job = store.cancel_job("alice", jid)
    assert job.state == "cancelled" and job.finished_at == clock.t and job.ended
    clock.t += 5
    assert store.cancel_job("alice", jid) == job    # ended already: unchanged
    assert store.cancel_job("alice", uid()) is None
    assert store.claim("w", 30) is None             # a cancelled job's frames are never claimed


def test_retention(store, clock):
    rig = add_rig(store, "alice")
    old = store.create_job("alice", uid(), rig.id, {}, ["a", "b"]).id
    running = store.create_job("alice", uid(), rig.id, {}, ["a"]).id
    store.cancel_job("alice", old)
    c = store.claim("w", 30)
    assert c.job_id == running
    clock.t += 100
    newer = store.create_job("alice", uid(), rig.id, {}, ["a"]).id
    store.cancel_job("alice", newer)
    assert store.old_jobs(clock.t - 50) == [old]
    assert set(store.old_jobs(clock.t + 1)) == {old, newer}   # never a running job
    assert store.forget_job(old) is True
    assert store.get_job(None, old) is None and store.frames(old) == []
    assert store.forget_job(old) is False
    assert store.old_jobs(clock.t + 1) == [newer]
    assert store.get_job(None, running).state == "running"
