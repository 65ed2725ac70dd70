"""Store: the trainers' work queue (claim / renew / complete / fail / release, leases, job ends,
ended_frames) and its safety across PROCESSES, on SQLite and PostgreSQL (`store_url`)."""

from __future__ import annotations

import multiprocessing
import random
import time
import traceback
import uuid

import pytest

from rigfit_api.store import MAX_ATTEMPTS, Store
from api_helpers import Clock, clock, store  # noqa: F401  (fixtures)




def make_job(store, n_frames: int, owner: str = "alice", options: dict | None = None) -> str:
    rig = store.find_rig(owner, "f" * 64) or store.add_rig(owner, uuid.uuid4().hex, "f" * 64, "rig.glb", {}, {})
    jid = uuid.uuid4().hex
    store.create_job(owner, jid, rig.id, options or {"method": "cmaes"}, [f"src#{i}" for i in range(n_frames)])
    return jid


def result(n: int, who: str = "") -> dict:
    return {"source": f"src#{n}", "loss": 0.1, "confidence": 0.9, "flags": [], "bones": {}, "shape_keys": {},
            "by": who}


def test_claim_order_and_fields(store, clock):
    assert store.claim("w1", 30) is None
    a = make_job(store, 3, options={"method": "cmaes", "smoothing": 0.5})
    clock.t += 1
    b = make_job(store, 2)
    clock.t += 1
    c = make_job(store, 2)
    store.cancel_job("alice", c)
    first = store.claim("w1", 30)
    job = store.get_job(None, a)
    assert (first.job_id, first.n, first.worker, first.attempts, first.source) == (a, 0, "w1", 1, "src#0")
    assert first.options == {"method": "cmaes", "smoothing": 0.5} and first.rig_id == job.rig_id
    assert first.frame_path == f"jobs/{a}/frames/0.png" and first.reg_path == f"rigs/{job.rig_id}/reg"
    assert first.prev_result is None
    assert job.state == "running" and job.started_at == clock.t
    assert store.get_job(None, b).state == "queued"
    got = [(cl.job_id, cl.n) for cl in (store.claim(f"w{i}", 30) for i in range(2, 6))]
    assert got == [(a, 1), (a, 2), (b, 0), (b, 1)]     # oldest job first, lowest n; cancelled c never
    assert store.claim("w9", 30) is None
    f = store.frame(a, 0)
    assert f.state == "active" and f.worker == "w1" and f.attempts == 1


def test_prev_result_for_warm_start(store):
    jid = make_job(store, 3)
    c0 = store.claim("w1", 30)
    c1 = store.claim("w2", 30)
    assert c1.n == 1 and c1.prev_result is None            # frame 0 not done yet
    assert store.complete(c0, result(0), 0.1, 2.0)
    assert store.complete(c1, result(1), 0.2, 2.0)
    c2 = store.claim("w1", 30)
    assert c2.n == 2 and c2.prev_result == result(1)


def test_lease_expiry_reclaim_and_late_complete_is_ignored(store, clock):
    jid = make_job(store, 2)
    old = store.claim("w1", 10)
    assert store.renew(old, 10)
    clock.t += 5
    assert store.claim("w2", 10).n == 1                     # frame 0 is still leased
    clock.t += 6                                            # w1's lease (renewed at t0) ran out
    new = store.claim("w3", 10)
    assert (new.n, new.worker, new.attempts) == (0, "w3", 2)
    assert store.renew(old, 10) is False
    assert store.complete(old, result(0, "w1"), 0.5, 1.0) is False   # late write: nothing changes
    assert store.fail(old, "late") is False
    assert store.release(old) is False
    f = store.frame(jid, 0)
    assert (f.state, f.worker, f.attempts, f.result, f.done_seq) == ("active", "w3", 2, None, None)
    assert store.get_job(None, jid).frames_done == 0
    assert store.complete(new, result(0, "w3"), 0.25, 3.0) is True
    assert store.complete(new, result(0, "again"), 0.25, 3.0) is False  # exactly once, even for the holder
    assert store.complete(old, result(0, "w1"), 0.5, 1.0) is False
    f = store.frame(jid, 0)
    assert (f.state, f.worker, f.result["by"], f.loss, f.seconds) == ("done", "w3", "w3", 0.25, 3.0)
    assert store.get_job(None, jid).frames_done == 1


def test_expired_but_not_reclaimed_lease_can_renew_and_complete(store, clock):
    jid = make_job(store, 1)
    c = store.claim("w1", 10)
    clock.t += 20
    assert store.renew(c, 10) is True          # nobody else took it
    clock.t += 5
    assert store.claim("w2", 10) is None       # renewed: not expired
    assert store.complete(c, result(0), 0.1, 1.0)
    assert store.get_job(None, jid).state == "completed"


def test_three_deaths_fail_the_frame(store, clock):
    jid = make_job(store, 2)
    for i in range(MAX_ATTEMPTS):
        c = store.claim(f"dead{i}", 10)
        assert (c.n, c.attempts) == (0, i + 1)
        clock.t += 11                          # the trainer died: its lease runs out
    nxt = store.claim("w", 10)                 # frame 0 is failed instead of handed out again
    assert nxt.n == 1
    f = store.frame(jid, 0)
    assert f.state == "failed" and f.attempts == MAX_ATTEMPTS and "died 3 times" in f.error
    assert f.done_seq is not None
    job = store.get_job(None, jid)
    assert (job.state, job.frames_failed) == ("running", 1)
    assert store.complete(nxt, result(1), 0.1, 1.0)
    job = store.get_job(None, jid)
    assert job.state == "completed" and job.frames_done == 1 and "frame 0" in job.error


def test_single_frame_job_fails_after_three_deaths(store, clock):
    jid = make_job(store, 1)
    for i in range(MAX_ATTEMPTS):
        store.claim(f"dead{i}", 1)
        clock.t += 2
    assert store.claim("w", 1) is None
    job = store.get_job(None, jid)
    assert job.state == "failed" and job.finished_at == clock.t and "died" in job.error


def test_renew_false_after_cancel(store, clock):
    jid = make_job(store, 3)
    c = store.claim("w1", 10)
    assert store.renew(c, 10) is True
    store.cancel_job("alice", jid)
    assert store.renew(c, 10) is False
    assert store.claim("w2", 10) is None
    clock.t += 100
    assert store.claim("w2", 10) is None       # expired frames of a cancelled job stay unclaimed too
    assert store.get_job(None, jid).state == "cancelled"


def test_complete_after_cancel_keeps_job_cancelled(store):
    jid = make_job(store, 1)
    c = store.claim("w1", 10)
    store.cancel_job("alice", jid)
    assert store.complete(c, result(0), 0.1, 1.0) is True   # still the lease holder: the result is kept
    job = store.get_job(None, jid)
    assert job.state == "cancelled" and job.frames_done == 1


def test_release_requeues_without_counting(store):
    jid = make_job(store, 2)
    c = store.claim("w1", 10)
    assert store.release(c) is True
    f = store.frame(jid, 0)
    assert (f.state, f.attempts, f.worker) == ("queued", 0, None)
    assert store.release(c) is False
    again = store.claim("w2", 10)
    assert (again.n, again.attempts) == (0, 1)
    assert store.complete(c, result(0), 0.1, 1.0) is False     # the released lease is gone
    assert store.renew(c, 10) is False


def test_job_ends_completed(store):
    jid = make_job(store, 3)
    for _ in range(3):
        c = store.claim("w", 10)
        assert store.get_job(None, jid).state == "running"
        assert store.complete(c, result(c.n), 0.1, 1.0)
    job = store.get_job(None, jid)
    assert (job.state, job.frames_done, job.frames_failed, job.error) == ("completed", 3, 0, None)
    assert job.finished_at is not None and job.ended


def test_job_ends_completed_with_error_when_some_failed(store):
    jid = make_job(store, 3)
    for _ in range(3):
        c = store.claim("w", 10)
        if c.n == 1:
            assert store.fail(c, "bad image: not a face") is True
            assert store.complete(c, result(1), 0.1, 1.0) is False
        else:
            store.complete(c, result(c.n), 0.1, 1.0)
    job = store.get_job(None, jid)
    assert (job.state, job.frames_done, job.frames_failed) == ("completed", 2, 1)
    assert "frame 1" in job.error and "bad image" in job.error
    f = store.frame(jid, 1)
    assert f.state == "failed" and f.error == "bad image: not a face"


def test_job_ends_failed_when_all_failed(store):
    jid = make_job(store, 2)
    for _ in range(2):
        store.fail(store.claim("w", 10), "pool refused the rig")
    job = store.get_job(None, jid)
    assert (job.state, job.frames_done, job.frames_failed) == ("failed", 0, 2)
    assert "pool refused the rig" in job.error


def test_ended_frames_in_end_order(store, clock):
    a = make_job(store, 3)
    clock.t += 1
    b = make_job(store, 1)
    claims = {c.n: c for c in (store.claim(f"w{i}", 10) for i in range(3))}
    cb = store.claim("wb", 10)
    store.complete(claims[2], result(2), 0.1, 1.0)
    store.complete(cb, result(0), 0.1, 1.0)               # another job's frame in between
    store.fail(claims[0], "bad image")
    store.complete(claims[1], result(1), 0.1, 1.0)
    ended = store.ended_frames(a)
    assert [(f.n, f.state) for f in ended] == [(2, "done"), (0, "failed"), (1, "done")]
    seqs = [f.done_seq for f in ended]
    assert seqs == sorted(seqs) and len(set(seqs)) == 3
    assert store.frame(b, 0).done_seq == seqs[0] + 1         # store-wide numbering
    assert [f.n for f in store.ended_frames(a, after_seq=seqs[0])] == [0, 1]
    assert store.ended_frames(a, after_seq=seqs[-1]) == []


# ---- across processes

def _worker(url: str, data: str, name: str, lease_s: float, max_sleep: float, seed: int, barrier, out) -> None:
    """Claim-and-complete until the job has ended; report every claim and every accepted complete."""
    try:
        rnd = random.Random(seed)
        s = Store.open(url, data)
        claimed, completed, rejected = [], [], 0
        barrier.wait(60)
        deadline = time.monotonic() + 45
        while time.monotonic() < deadline:
            c = s.claim(name, lease_s)
            if c is None:
                if all(j.ended for j in s.list_jobs("alice", 0, 10)[0]):
                    break
                time.sleep(0.02)
                continue
            claimed.append((c.n, c.attempts))
            if max_sleep:
                time.sleep(rnd.uniform(0, max_sleep))
            if s.complete(c, {"by": name, "n": c.n}, 0.1, 0.0):
                completed.append(c.n)
            else:
                rejected += 1
        s.close()
        out.put((name, claimed, completed, rejected, None))
    except BaseException:  # noqa: BLE001 - report, never hang the parent
        out.put((name, [], [], 0, traceback.format_exc()))


def _run_workers(url: str, data, n_workers: int, lease_s: float, max_sleep: float) -> dict:
    ctx = multiprocessing.get_context("spawn")
    barrier, out = ctx.Barrier(n_workers), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(url, str(data), f"trainer-{i}", lease_s, max_sleep, i,
                                               barrier, out)) for i in range(n_workers)]
    for p in procs:
        p.start()
    reports = {}
    try:
        for _ in procs:
            name, claimed, completed, rejected, err = out.get(timeout=90)
            assert err is None, f"{name} crashed:\n{err}"
            reports[name] = (claimed, completed, rejected)
    finally:
        for p in procs:
            p.join(10)
            if p.is_alive():
                p.terminate()
    return reports


def test_processes_claim_each_frame_once(store_url, tmp_path):
    s = Store.open(store_url, tmp_path)
    s.create_schema()
    jid = make_job(s, 60)
    reports = _run_workers(store_url, tmp_path, 4, lease_s=60, max_sleep=0.02)  # a 0-20 ms "fit"
    claimed = [n for c, _, _ in reports.values() for n, _ in c]
    completed = {name: done for name, (_, done, _) in reports.items()}
    all_done = [n for done in completed.values() for n in done]
    assert sorted(claimed) == list(range(60)), "a frame was claimed twice (or never)"
    assert sorted(all_done) == list(range(60))
    assert sum(r for _, _, r in reports.values()) == 0
    assert sum(1 for done in completed.values() if done) >= 2, "the workers did not run concurrently"
    frames = s.frames(jid)
    for f in frames:
        assert f.state == "done" and f.attempts == 1
        assert f.result["by"] == f.worker and f.n in completed[f.worker]
    seqs = [f.done_seq for f in s.ended_frames(jid)]
    assert len(seqs) == 60 and len(set(seqs)) == 60 and seqs == sorted(seqs)
    job = s.get_job(None, jid)
    assert (job.state, job.frames_done, job.frames_failed, job.error) == ("completed", 60, 0, None)
    s.close()


def test_processes_with_expiring_leases_write_each_frame_once(store_url, tmp_path):
    """Leases shorter than some fits: frames are reclaimed, late completes lose, nothing is written twice."""
    s = Store.open(store_url, tmp_path)
    s.create_schema()
    jid = make_job(s, 40)
    reports = _run_workers(store_url, tmp_path, 4, lease_s=0.15, max_sleep=0.25)
    accepted: dict[int, list[str]] = {}
    for name, (_, done, _) in reports.items():
        for n in done:
            accepted.setdefault(n, []).append(name)
    assert all(len(v) == 1 for v in accepted.values()), f"a frame was written twice: {accepted}"
    frames = s.frames(jid)
    for f in frames:
        assert f.state in ("done", "failed")
        if f.state == "done":
            assert accepted[f.n] == [f.worker] and f.result["by"] == f.worker
        else:
            assert f.n not in accepted and f.attempts == MAX_ATTEMPTS
    job = s.get_job(None, jid)
    assert job.ended and job.frames_done == len(accepted) and job.frames_done + job.frames_failed == 40
    reclaims = sum(1 for c, _, _ in reports.values() for _, a in c if a > 1)
    assert reclaims > 0, "no lease expired: the test did not exercise reclaiming"
    s.close()
