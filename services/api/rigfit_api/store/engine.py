"""Engines and transactions: the only place that knows SQLite from PostgreSQL connection details.

Contract:
- `make_engine(database, data)`: `None` -> `sqlite:///DATA/rigfit.db` (DATA is created); `sqlite:///PATH`
  as given (the folder is created); `postgresql://`, `postgres://` or `postgresql+psycopg://` -> psycopg 3.
  Anything else: ValueError.
- Every SQLite connection (pool event "connect") gets `busy_timeout` (30 s by default), `journal_mode=WAL`
  and `foreign_keys=ON`; pysqlite's own transaction handling is switched off and SQLAlchemy emits `BEGIN`
  itself, or `BEGIN IMMEDIATE` for connections marked `rigfit_immediate` (every write transaction), so a
  write transaction holds the database's write lock from its first statement: two processes can never
  both read "frame 7 is queued" and both claim it, and no deferred transaction dies upgrading its lock.
- The Engine is thread-safe (a QueuePool; SQLite connections are made with check_same_thread=False), so
  one `Store` serves all request threads of the api. After `os.fork()` the child drops (without closing)
  the pooled connections it inherited; open a Store per process anyway.
- `Database.write(fn)` / `Database.read(fn)` run `fn(conn)` in one transaction and return its result;
  write transactions that die of a deadlock, a serialization failure or a lock timeout are retried
  (the transaction rolled back, so `fn` must only touch the database).
"""

from __future__ import annotations

import os
import time
import weakref
from pathlib import Path
from typing import Callable, TypeVar

from sqlalchemy import Connection, Engine, create_engine, event, exc
from sqlalchemy.engine import make_url

T = TypeVar("T")

_engines: "weakref.WeakSet[Engine]" = weakref.WeakSet()


def _after_fork_in_child() -> None:
    for eng in list(_engines):
        try:
            eng.dispose(close=False)
        except Exception:  # noqa: BLE001 - never break a fork
            pass


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def resolve_url(database: str | None, data: Path | str | None) -> str:
    """The SQLAlchemy URL for `database` (see the module contract)."""
    if database is None or database == "":
        if data is None:
            raise ValueError("no database URL and no data directory")
        return f"sqlite:///{Path(data) / 'rigfit.db'}"
    scheme = database.split(":", 1)[0].lower()
    if scheme in ("postgresql", "postgres"):
        return "postgresql+psycopg:" + database.split(":", 1)[1]
    if scheme in ("postgresql+psycopg", "sqlite", "sqlite+pysqlite"):
        return database
    raise ValueError(f"unsupported database URL {database!r}: use sqlite:///PATH or postgresql://...")


def make_engine(database: str | None, data: Path | str | None, *, busy_timeout_s: float = 30.0,
                pool_size: int = 5, max_overflow: int = 10) -> Engine:
    url = make_url(resolve_url(database, data))
    if url.get_backend_name() == "sqlite":
        if not url.database or url.database == ":memory:" or url.database.startswith("file:"):
            raise ValueError("the store needs an SQLite FILE (shared by processes), not an in-memory database")
        Path(url.database).expanduser().parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": busy_timeout_s},
                               pool_size=pool_size, max_overflow=max_overflow)
        ms = int(busy_timeout_s * 1000)

        @event.listens_for(engine, "connect")
        def _on_connect(dbapi_conn, _record):  # noqa: ANN001
            dbapi_conn.isolation_level = None          # SQLAlchemy emits BEGIN (below), not pysqlite
            cur = dbapi_conn.cursor()
            try:
                cur.execute(f"PRAGMA busy_timeout = {ms}")   # first: WAL switch may need to wait
                cur.execute("PRAGMA journal_mode = WAL")
                cur.execute("PRAGMA foreign_keys = ON")
            finally:
                cur.close()

        @event.listens_for(engine, "begin")
        def _on_begin(conn: Connection) -> None:
            if conn.get_execution_options().get("rigfit_immediate"):
                conn.exec_driver_sql("BEGIN IMMEDIATE")
            else:
                conn.exec_driver_sql("BEGIN")
    else:
        engine = create_engine(url, pool_size=pool_size, max_overflow=max_overflow, pool_pre_ping=True,
                               pool_recycle=1800, connect_args={"connect_timeout": 10})
    _engines.add(engine)
    return engine


_PG_RETRY_SQLSTATES = {"40001", "40P01", "55P03"}   # serialization failure, deadlock, lock not available


def _transient(e: exc.DBAPIError) -> bool:
    orig = getattr(e, "orig", None)
    if getattr(orig, "sqlstate", None) in _PG_RETRY_SQLSTATES:
        return True
    msg = str(orig if orig is not None else e).lower()
    return "database is locked" in msg or "database is busy" in msg


class Database:
    """An Engine plus the transaction helpers every store module uses."""

    def __init__(self, engine: Engine, retries: int = 5):
        self.engine = engine
        self.retries = retries

    @property
    def dialect(self) -> str:
        return self.engine.dialect.name

    def write(self, fn: Callable[[Connection], T]) -> T:
        """Run `fn(conn)` in a write transaction (BEGIN IMMEDIATE on SQLite), retrying transient failures."""
        for attempt in range(self.retries):
            try:
                with self.engine.connect() as conn:
                    conn.execution_options(rigfit_immediate=True)
                    with conn.begin():
                        return fn(conn)
            except exc.DBAPIError as e:
                if isinstance(e, exc.IntegrityError) or not _transient(e) or attempt == self.retries - 1:
                    raise
                time.sleep(min(0.02 * 2 ** attempt, 0.5))
        raise AssertionError("unreachable")

    def read(self, fn: Callable[[Connection], T]) -> T:
        """Run `fn(conn)` in a read transaction (one consistent snapshot on SQLite)."""
        with self.engine.connect() as conn:
            with conn.begin():
                return fn(conn)

    def dispose(self) -> None:
        self.engine.dispose()
