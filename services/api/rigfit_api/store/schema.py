"""Table definitions (one schema for SQLite and PostgreSQL) and `create_schema`.

Contract:
- `create_schema(engine)` is idempotent and safe to call from several processes at once (every rigfit
  process calls it at start): on PostgreSQL it runs under a transaction-scoped advisory lock (DDL is
  transactional there); on SQLite inside `BEGIN IMMEDIATE` (the write lock). A lost race that still
  surfaces as "already exists" is retried.
- `store_meta` holds the schema version and the `done_seq` counter (one row each). A database made by a
  NEWER schema version than this code knows is refused (StoreError), never silently used.
- A database that cannot be reached or opened raises SQLAlchemy's own error (OperationalError), unchanged:
  callers retry on it while a PostgreSQL server is still starting.
- Columns beyond docs/gateway.md: `frames.lease_token` (identifies one lease, see queue.py).
"""

from __future__ import annotations

import time

from sqlalchemy import (JSON, BigInteger, Boolean, Column, Double, Engine, ForeignKey, Index, Integer,
                        MetaData, PrimaryKeyConstraint, String, Table, Text, UniqueConstraint, exc, false,
                        insert, select, text)

from .errors import StoreError

SCHEMA_VERSION = 1
_PG_LOCK_KEY = 0x72696766_00000001  # "rigf" + 1: advisory lock id for schema creation

metadata = MetaData(naming_convention={
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
})

# JSON: SQL NULL for Python None. Plain `json` on PostgreSQL (not jsonb): the text is kept as written, so
# dict key order (bones, registration) reads back the same on both backends. Nothing queries inside it.
JSONType = JSON(none_as_null=True)

api_keys = Table(
    "api_keys", metadata,
    Column("id", String(64), primary_key=True),
    Column("name", String(64), nullable=False, unique=True),
    Column("prefix", String(16), nullable=False),
    Column("hash", String(64), nullable=False, unique=True),   # sha256(token) hex
    Column("created_at", Double, nullable=False),
    Column("revoked_at", Double),
)

rigs = Table(
    "rigs", metadata,
    Column("id", String(64), primary_key=True),
    Column("owner", String(64), nullable=False),
    Column("sha256", String(64), nullable=False),
    Column("filename", Text, nullable=False),
    Column("options", JSONType, nullable=False),
    Column("registration", JSONType, nullable=False),
    Column("created_at", Double, nullable=False),
    UniqueConstraint("owner", "sha256"),
    Index(None, "owner", "created_at"),
)

jobs = Table(
    "jobs", metadata,
    Column("id", String(64), primary_key=True),
    Column("owner", String(64), nullable=False),
    Column("rig_id", String(64), nullable=False),   # no FK: finished jobs may outlive their rig
    Column("state", String(16), nullable=False),
    Column("options", JSONType, nullable=False),
    Column("frames_total", Integer, nullable=False),
    Column("frames_done", Integer, nullable=False, default=0),
    Column("frames_failed", Integer, nullable=False, default=0),
    Column("error", Text),
    Column("created_at", Double, nullable=False),
    Column("started_at", Double),
    Column("finished_at", Double),
    Column("cancel_requested", Boolean, nullable=False, default=False, server_default=false()),
    Index(None, "owner", "created_at"),
    Index(None, "state", "created_at"),
    Index(None, "rig_id"),
    Index(None, "finished_at"),
)

frames = Table(
    "frames", metadata,
    Column("job_id", String(64), ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
    Column("n", Integer, nullable=False),
    Column("source", Text, nullable=False),
    Column("state", String(16), nullable=False),
    Column("attempts", Integer, nullable=False, default=0),
    Column("lease_owner", String(200)),
    Column("lease_token", String(64)),
    Column("lease_expires", Double),
    Column("result", JSONType),
    Column("loss", Double),
    Column("error", Text),
    Column("seconds", Double),
    Column("done_seq", BigInteger),
    Column("finished_at", Double),
    PrimaryKeyConstraint("job_id", "n"),
    Index(None, "job_id", "state", "n"),
    Index(None, "job_id", "done_seq"),
)

store_meta = Table(
    "store_meta", metadata,
    Column("key", String(64), primary_key=True),
    Column("value", BigInteger, nullable=False),
)

META_DEFAULTS = {"schema_version": SCHEMA_VERSION, "done_seq": 0}


def _create(conn) -> None:
    if conn.dialect.name == "postgresql":
        conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_LOCK_KEY})
    metadata.create_all(conn, checkfirst=True)
    have = dict(conn.execute(select(store_meta.c.key, store_meta.c.value)).all())
    missing = [{"key": k, "value": v} for k, v in META_DEFAULTS.items() if k not in have]
    if missing:
        conn.execute(insert(store_meta), missing)
    version = have.get("schema_version", SCHEMA_VERSION)
    if version > SCHEMA_VERSION:
        raise StoreError(f"the database has schema version {version}, newer than this rigfit "
                         f"({SCHEMA_VERSION}): upgrade rigfit")


def create_schema(engine: Engine, attempts: int = 5) -> None:
    """Create every table, index and meta row that is missing. Idempotent; concurrent callers are safe."""
    for i in range(attempts):
        try:
            with engine.connect() as conn:
                conn.execution_options(rigfit_immediate=True)   # BEGIN IMMEDIATE on SQLite
                with conn.begin():
                    _create(conn)
            return
        except (exc.OperationalError, exc.ProgrammingError, exc.IntegrityError) as e:
            orig = e.orig if getattr(e, "orig", None) is not None else e
            msg = str(orig).lower()
            racy = "already exists" in msg or "duplicate" in msg or "locked" in msg or "busy" in msg
            if not racy or i == attempts - 1:
                raise
            time.sleep(0.05 * (i + 1))
