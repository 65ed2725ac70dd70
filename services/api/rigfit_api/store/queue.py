"""The work queue: leases on frames, for trainers (the Flamenco rules: never trust a trainer to be alive).

Contract (every function runs inside ONE write transaction given by the caller: BEGIN IMMEDIATE on SQLite,
row locks on PostgreSQL, so it is safe across processes, not just threads):
- `claim(worker, lease_s)`: jobs in state queued/running and not cancelled are tried oldest first
  (created_at, then id); in the first one that has one, the lowest-n frame that is `queued`, or `active`
  with an expired lease, is leased: state active, lease_owner = worker, a fresh lease token,
  lease_expires = now + lease_s, attempts + 1; the job becomes running (started_at set once). On
  PostgreSQL the frame row is taken with `SELECT ... FOR UPDATE SKIP LOCKED`, so concurrent trainers
  pass each other instead of queueing on one row. An expired frame that has had MAX_ATTEMPTS (3) leases
  already is failed ("trainer died 3 times on this frame") instead of being leased again.
  `prev_result` is frame n-1's result when that frame is done. None when there is nothing to do.
- `renew`: extends the lease; False when the frame is no longer active under this worker and lease
  (lost, reclaimed, released, ended, forgotten) or its job is no longer queued/running (cancelled).
  A lease that expired but was not reclaimed yet can still be renewed: nobody else holds the frame.
- `complete` / `fail`: count only for the current lease holder (state active, lease_owner and lease
  token match); otherwise they return False and change nothing: each frame is written exactly once.
  The frame gets the next store-wide `done_seq`; the job's counters are updated in the same transaction
  and, when every frame has ended, a queued/running job ends: `completed` (error names the failed frames
  if any failed) or `failed` (no frame could be fitted). A cancelled job stays cancelled.
- `release`: the lease holder gives the frame back (queued, attempt not counted). False if not holder.
- Lock order (PostgreSQL, no deadlock cycles): frame row -> store_meta done_seq row -> job row.
  The done_seq row lock is held to commit, so seqs become visible in increasing order.
- Every state change is one the job contract's table allows (rigfit_proto.job.TRANSITIONS): the conditional
  UPDATEs match `sources(kind, new)`, and the moves decided in Python pass `check_transition`.
"""

from __future__ import annotations

import secrets

from sqlalchemy import Connection, and_, case, exists, false, or_, select, update

from rigfit_proto.job import JOB_ACTIVE, check_transition, sources

from .models import Claim
from .schema import frames, jobs, store_meta

MAX_ATTEMPTS = 3
_ERRORS_LISTED = 10


def _holder(claim: Claim):
    return and_(frames.c.job_id == claim.job_id, frames.c.n == claim.n, frames.c.state == "active",
                frames.c.lease_owner == claim.worker, frames.c.lease_token == claim.lease)


def _lock_held_frame(conn: Connection, claim: Claim) -> bool:
    q = select(frames.c.n).where(_holder(claim))
    if conn.dialect.name == "postgresql":
        q = q.with_for_update()
    return conn.execute(q).first() is not None


def next_seq(conn: Connection) -> int:
    """The next store-wide done_seq (its row stays locked until this transaction ends)."""
    return conn.execute(update(store_meta).where(store_meta.c.key == "done_seq")
                        .values(value=store_meta.c.value + 1).returning(store_meta.c.value)).scalar_one()


def _job_error(conn: Connection, job_id: str, failed: int, total: int, done: int) -> str:
    rows = conn.execute(select(frames.c.n, frames.c.error)
                        .where(frames.c.job_id == job_id, frames.c.state == "failed")
                        .order_by(frames.c.n).limit(_ERRORS_LISTED)).all()
    listed = "; ".join(f"frame {r.n}: {r.error or 'failed'}" for r in rows)
    more = f"; and {failed - len(rows)} more" if failed > len(rows) else ""
    if done == 0:
        return f"no frame could be fitted ({failed} of {total} failed): {listed}{more}"
    return f"{failed} of {total} frames could not be fitted: {listed}{more}"


def end_frame(conn: Connection, job_id: str, n: int, state: str, now: float, *, result: dict | None = None,
              loss: float | None = None, seconds: float | None = None, error: str | None = None) -> None:
    """Frame (already locked / verified by the caller) ends as `done` or `failed`; the job follows."""
    check_transition("frame", "active", state)
    seq = next_seq(conn)
    conn.execute(update(frames).where(frames.c.job_id == job_id, frames.c.n == n)
                 .values(state=state, result=result, loss=loss, seconds=seconds, error=error,
                         done_seq=seq, finished_at=now, lease_token=None, lease_expires=None))
    counter = jobs.c.frames_done if state == "done" else jobs.c.frames_failed
    row = conn.execute(update(jobs).where(jobs.c.id == job_id).values({counter: counter + 1})
                       .returning(jobs.c.state, jobs.c.frames_total, jobs.c.frames_done,
                                  jobs.c.frames_failed)).first()
    if row is None or row.frames_done + row.frames_failed < row.frames_total:
        return
    job_state = "completed" if row.frames_done else "failed"
    if row.state not in sources("job", job_state):  # a cancelled job stays cancelled
        return
    error_text = None
    if row.frames_failed:
        error_text = _job_error(conn, job_id, row.frames_failed, row.frames_total, row.frames_done)
    conn.execute(update(jobs).where(jobs.c.id == job_id)
                 .values(state=job_state, error=error_text,
                         finished_at=now))


def _claimable_frame(conn: Connection, job_id: str, now: float):
    q = (select(frames.c.n, frames.c.state, frames.c.attempts, frames.c.source, frames.c.lease_owner)
         .where(frames.c.job_id == job_id,
                or_(frames.c.state == "queued",
                    and_(frames.c.state == "active", frames.c.lease_expires < now)))
         .order_by(frames.c.n).limit(1))
    if conn.dialect.name == "postgresql":
        q = q.with_for_update(skip_locked=True)
    return conn.execute(q).first()


def claim(conn: Connection, worker: str, lease_s: float, now: float) -> Claim | None:
    if not worker:
        raise ValueError("a worker name is needed")
    if not lease_s > 0:
        raise ValueError(f"lease_s must be > 0, not {lease_s!r}")
    candidates = conn.execute(select(jobs.c.id, jobs.c.rig_id, jobs.c.options)
                              .where(jobs.c.state.in_(JOB_ACTIVE), jobs.c.cancel_requested == false())
                              .order_by(jobs.c.created_at, jobs.c.id)).all()
    for job in candidates:
        while True:
            f = _claimable_frame(conn, job.id, now)
            if f is None:
                break
            if f.state == "active" and f.attempts >= MAX_ATTEMPTS:
                end_frame(conn, job.id, f.n, "failed", now,
                          error=f"trainer died {f.attempts} times on this frame (last: {f.lease_owner})")
                continue
            check_transition("frame", f.state, "active")
            lease = secrets.token_hex(16)
            attempts = f.attempts + 1
            conn.execute(update(frames).where(frames.c.job_id == job.id, frames.c.n == f.n)
                         .values(state="active", lease_owner=worker, lease_token=lease,
                                 lease_expires=now + lease_s, attempts=attempts))
            conn.execute(update(jobs).where(jobs.c.id == job.id, jobs.c.state.in_(sources("job", "running")))
                         .values(state="running", started_at=now))
            prev = None
            if f.n > 0:
                prev = conn.execute(select(frames.c.result).where(frames.c.job_id == job.id,
                                                                  frames.c.n == f.n - 1,
                                                                  frames.c.state == "done")).scalar()
            return Claim(job_id=job.id, n=f.n, worker=worker, rig_id=job.rig_id,
                         options=dict(job.options or {}), source=f.source,
                         frame_path=f"jobs/{job.id}/frames/{f.n}.png", reg_path=f"rigs/{job.rig_id}/reg",
                         prev_result=prev, attempts=attempts, lease=lease)
    return None


def renew(conn: Connection, claim_: Claim, lease_s: float, now: float) -> bool:
    job_alive = exists(select(jobs.c.id).where(jobs.c.id == frames.c.job_id, jobs.c.state.in_(JOB_ACTIVE),
                                               jobs.c.cancel_requested == false()))
    res = conn.execute(update(frames).where(_holder(claim_), job_alive).values(lease_expires=now + lease_s))
    return res.rowcount == 1


def complete(conn: Connection, claim_: Claim, result: dict, loss: float, seconds: float, now: float) -> bool:
    if not _lock_held_frame(conn, claim_):
        return False
    end_frame(conn, claim_.job_id, claim_.n, "done", now, result=result,
              loss=None if loss is None else float(loss), seconds=None if seconds is None else float(seconds))
    return True


def fail(conn: Connection, claim_: Claim, error: str, now: float) -> bool:
    if not _lock_held_frame(conn, claim_):
        return False
    end_frame(conn, claim_.job_id, claim_.n, "failed", now, error=str(error) or "failed")
    return True


def release(conn: Connection, claim_: Claim) -> bool:
    res = conn.execute(update(frames).where(_holder(claim_))
                       .values(state="queued", lease_owner=None, lease_token=None, lease_expires=None,
                               attempts=case((frames.c.attempts > 0, frames.c.attempts - 1), else_=0)))
    return res.rowcount == 1
