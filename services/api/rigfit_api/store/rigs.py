"""Rigs: one row per registered upload, deduplicated per owner by the file's sha256.

Contract:
- Every read and delete is scoped to an owner: another owner's rig is indistinguishable from a missing one.
- `add_rig` raises Conflict when the owner has a rig of that sha256 already or the id is taken (a lost
  race between two uploads of one file: the caller finds the winner with `find_rig` and drops its copy).
- `delete_rig` returns False when there is no such rig, raises Conflict while a job of it is queued or
  running; it runs in a write transaction that locks the rig row (PostgreSQL: FOR UPDATE, matched by
  `create_job`'s FOR SHARE), so a job can never be created for a rig that is being deleted. Ended jobs
  keep their rig_id (no foreign key). Files under DATA/rigs/<id>/ are the caller's.
- Listings are newest first (created_at, then id, descending) with the total count.
"""

from __future__ import annotations

from sqlalchemy import Connection, delete, func, insert, select

from rigfit_proto.job import JOB_ACTIVE

from .errors import Conflict
from .models import Rig
from .schema import jobs, rigs


def check_page(offset: int, limit: int) -> None:
    if not isinstance(offset, int) or offset < 0:
        raise ValueError(f"offset must be an integer >= 0, not {offset!r}")
    if not isinstance(limit, int) or limit < 1:
        raise ValueError(f"limit must be an integer >= 1, not {limit!r}")


def find_rig(conn: Connection, owner: str, sha256: str) -> Rig | None:
    r = conn.execute(select(rigs).where(rigs.c.owner == owner, rigs.c.sha256 == sha256)).mappings().first()
    return Rig.from_row(r) if r is not None else None


def get_rig(conn: Connection, owner: str, rig_id: str, lock: str | None = None) -> Rig | None:
    q = select(rigs).where(rigs.c.owner == owner, rigs.c.id == rig_id)
    if lock == "share":
        q = q.with_for_update(read=True)
    elif lock == "update":
        q = q.with_for_update()
    r = conn.execute(q).mappings().first()
    return Rig.from_row(r) if r is not None else None


def add_rig(conn: Connection, owner: str, rig_id: str, sha256: str, filename: str, options: dict,
            registration: dict, now: float) -> Rig:
    if find_rig(conn, owner, sha256) is not None:
        raise Conflict(f"this key has a rig of sha256 {sha256} already")
    if conn.execute(select(rigs.c.id).where(rigs.c.id == rig_id)).first() is not None:
        raise Conflict(f"rig id {rig_id} is taken")
    row = dict(id=rig_id, owner=owner, sha256=sha256, filename=filename, options=dict(options or {}),
               registration=dict(registration or {}), created_at=now)
    conn.execute(insert(rigs).values(**row))
    return Rig.from_row(row)


def list_rigs(conn: Connection, owner: str, offset: int, limit: int) -> tuple[list[Rig], int]:
    check_page(offset, limit)
    total = conn.execute(select(func.count()).select_from(rigs).where(rigs.c.owner == owner)).scalar_one()
    rows = conn.execute(select(rigs).where(rigs.c.owner == owner)
                        .order_by(rigs.c.created_at.desc(), rigs.c.id.desc())
                        .offset(offset).limit(limit)).mappings()
    return [Rig.from_row(r) for r in rows], total


def delete_rig(conn: Connection, owner: str, rig_id: str) -> bool:
    if get_rig(conn, owner, rig_id, lock="update") is None:
        return False
    busy = conn.execute(select(func.count()).select_from(jobs)
                        .where(jobs.c.rig_id == rig_id, jobs.c.state.in_(JOB_ACTIVE))).scalar_one()
    if busy:
        raise Conflict(f"rig {rig_id} has {busy} queued or running job(s): cancel them first")
    conn.execute(delete(rigs).where(rigs.c.id == rig_id, rigs.c.owner == owner))
    return True
