"""Jobs and their frames as the api sees them: creation, reads, cancellation, retention.

Contract:
- `create_job` inserts the job (state `queued`) and one `queued` frame row per source (n = 0, 1, ...) in
  one transaction. The rig must be the owner's (NotFound otherwise; the rig row is held FOR SHARE on
  PostgreSQL, see rigs.py); no sources: ValueError; a taken job id: Conflict.
- `get_job(None, id)` reads any owner's job (trainers, the cli); with an owner it is scoped like every
  other api read: another owner's job is None.
- `list_jobs` is newest first (created_at, then id, descending), optionally filtered by state (a name
  outside rigfit_proto.job.JOB_STATES: ValueError), with the total count of the filtered set.
- `cancel_job` moves a queued or running job to `cancelled` at once (finished_at now); its queued frames
  are never claimed and trainers fitting its frames see `renew() == False`. A job that has ended already
  is returned unchanged. Not the owner's / missing: None.
- `ended_frames(job, after_seq)`: frames that ended (done or failed) with done_seq > after_seq, by done_seq.
  done_seq values are given under a lock held to commit (queue.py), so they become visible in order:
  a reader that has seen seq X never later sees another frame end with a seq <= X.
- Retention: `old_jobs(t)` lists ended jobs with finished_at < t (oldest first); `forget_job` deletes the
  job's rows (frames, then job). Files under DATA/jobs/<id>/ are the caller's.
"""

from __future__ import annotations

from sqlalchemy import Connection, delete, func, insert, select, true, update

from rigfit_proto.job import FRAME_ENDED, JOB_ENDED, JOB_STATES, sources

from .errors import Conflict, NotFound
from .models import Frame, Job
from .rigs import check_page, get_rig
from .schema import frames, jobs


def create_job(conn: Connection, owner: str, job_id: str, rig_id: str, options: dict, sources: list[str],
               now: float) -> Job:
    sources = list(sources)
    if not sources:
        raise ValueError("a job needs at least one frame")
    if get_rig(conn, owner, rig_id, lock="share") is None:
        raise NotFound(f"no rig {rig_id}")
    if conn.execute(select(jobs.c.id).where(jobs.c.id == job_id)).first() is not None:
        raise Conflict(f"job id {job_id} is taken")
    row = dict(id=job_id, owner=owner, rig_id=rig_id, state="queued", options=dict(options or {}),
               frames_total=len(sources), frames_done=0, frames_failed=0, error=None, created_at=now,
               started_at=None, finished_at=None, cancel_requested=False)
    conn.execute(insert(jobs).values(**row))
    conn.execute(insert(frames), [dict(job_id=job_id, n=n, source=str(s), state="queued", attempts=0)
                                  for n, s in enumerate(sources)])
    return Job.from_row(row)


def get_job(conn: Connection, owner: str | None, job_id: str) -> Job | None:
    q = select(jobs).where(jobs.c.id == job_id)
    if owner is not None:
        q = q.where(jobs.c.owner == owner)
    r = conn.execute(q).mappings().first()
    return Job.from_row(r) if r is not None else None


def list_jobs(conn: Connection, owner: str, offset: int, limit: int,
              state: str | None = None) -> tuple[list[Job], int]:
    check_page(offset, limit)
    cond = [jobs.c.owner == owner]
    if state is not None:
        if state not in JOB_STATES:
            raise ValueError(f"unknown job state {state!r}: one of {', '.join(JOB_STATES)}")
        cond.append(jobs.c.state == state)
    total = conn.execute(select(func.count()).select_from(jobs).where(*cond)).scalar_one()
    rows = conn.execute(select(jobs).where(*cond).order_by(jobs.c.created_at.desc(), jobs.c.id.desc())
                        .offset(offset).limit(limit)).mappings()
    return [Job.from_row(r) for r in rows], total


def cancel_job(conn: Connection, owner: str, job_id: str, now: float) -> Job | None:
    conn.execute(update(jobs).where(jobs.c.id == job_id, jobs.c.owner == owner,
                                     jobs.c.state.in_(sources("job", "cancelled")))
                 .values(state="cancelled", cancel_requested=true(), finished_at=now))
    return get_job(conn, owner, job_id)


def ended_frames(conn: Connection, job_id: str, after_seq: int = 0) -> list[Frame]:
    rows = conn.execute(select(frames).where(frames.c.job_id == job_id, frames.c.state.in_(FRAME_ENDED),
                                             frames.c.done_seq > after_seq)
                        .order_by(frames.c.done_seq)).mappings()
    return [Frame.from_row(r) for r in rows]


def frame(conn: Connection, job_id: str, n: int) -> Frame | None:
    r = conn.execute(select(frames).where(frames.c.job_id == job_id, frames.c.n == n)).mappings().first()
    return Frame.from_row(r) if r is not None else None


def all_frames(conn: Connection, job_id: str) -> list[Frame]:
    rows = conn.execute(select(frames).where(frames.c.job_id == job_id).order_by(frames.c.n)).mappings()
    return [Frame.from_row(r) for r in rows]


def old_jobs(conn: Connection, finished_before: float) -> list[str]:
    return list(conn.execute(select(jobs.c.id).where(jobs.c.state.in_(JOB_ENDED),
                                                      jobs.c.finished_at < finished_before)
                             .order_by(jobs.c.finished_at, jobs.c.id)).scalars())


def forget_job(conn: Connection, job_id: str) -> bool:
    conn.execute(delete(frames).where(frames.c.job_id == job_id))
    return conn.execute(delete(jobs).where(jobs.c.id == job_id)).rowcount > 0
