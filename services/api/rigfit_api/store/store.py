"""`Store`: the durable job store of docs/gateway.md ("Store"), a thin facade over the concern modules.

Each public method is one database transaction (engine.Database.write / read): keys.py, rigs.py, jobs.py
and queue.py hold the rules and state them in their docstrings. One Store is thread-safe (share it
across request threads); every process (api, each trainer, the cli) opens its own, and they may all
share one database (SQLite file in WAL mode, or PostgreSQL).

`clock` (default time.time) gives every timestamp and lease deadline; tests may inject a fake one.
Methods beyond the design: `fail`, `release` and `forget_job` return bool; `Store.url`, `Store.dialect`,
`Store.data`; context-manager support (`with Store.open(...) as s:`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from sqlalchemy import exc

from . import jobs as _jobs
from . import keys as _keys
from . import queue as _queue
from . import rigs as _rigs
from .engine import Database, make_engine
from .errors import Conflict, KeyExists
from .models import Claim, Frame, Job, KeyInfo, Rig
from .schema import create_schema


class Store:
    def __init__(self, db: Database, data: Path | None, clock: Callable[[], float] = time.time):
        self._db = db
        self.data = data
        self.clock = clock

    @classmethod
    def open(cls, database: str | None, data: Path | str | None, *, clock: Callable[[], float] = time.time,
             busy_timeout_s: float = 30.0, pool_size: int = 5, max_overflow: int = 10) -> "Store":
        """Connect (lazily: nothing is opened until the first call). Call create_schema() once per process."""
        engine = make_engine(database, data, busy_timeout_s=busy_timeout_s, pool_size=pool_size,
                             max_overflow=max_overflow)
        return cls(Database(engine), Path(data) if data is not None else None, clock)

    @property
    def url(self) -> str:
        """The database URL without its password (for logs)."""
        return self._db.engine.url.render_as_string(hide_password=True)

    @property
    def dialect(self) -> str:
        """'sqlite' or 'postgresql'."""
        return self._db.dialect

    def create_schema(self) -> None:
        create_schema(self._db.engine)

    def close(self) -> None:
        self._db.dispose()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # ---- API keys
    def create_key(self, name: str) -> str:
        """A new key's token (shown once). KeyExists if the name is taken; ValueError for a bad name."""
        _keys.check_name(name)
        token = _keys.new_token()
        try:
            self._db.write(lambda c: _keys.create_key(c, name, self.clock(), token))
        except exc.IntegrityError as e:
            raise KeyExists(f"an API key named {name!r} exists already") from e
        return token

    def list_keys(self) -> list[KeyInfo]:
        return self._db.read(_keys.list_keys)

    def revoke_key(self, name: str) -> None:
        self._db.write(lambda c: _keys.revoke_key(c, name, self.clock()))

    def has_keys(self) -> bool:
        return self._db.read(_keys.has_keys)

    def authenticate(self, token: str) -> str | None:
        return self._db.read(lambda c: _keys.authenticate(c, token))

    # ---- rigs
    def find_rig(self, owner: str, sha256: str) -> Rig | None:
        return self._db.read(lambda c: _rigs.find_rig(c, owner, sha256))

    def add_rig(self, owner: str, rig_id: str, sha256: str, filename: str, options: dict,
                registration: dict) -> Rig:
        try:
            return self._db.write(lambda c: _rigs.add_rig(c, owner, rig_id, sha256, filename, options,
                                                          registration, self.clock()))
        except exc.IntegrityError as e:
            raise Conflict(f"a rig of sha256 {sha256} (or id {rig_id}) exists already") from e

    def get_rig(self, owner: str, rig_id: str) -> Rig | None:
        return self._db.read(lambda c: _rigs.get_rig(c, owner, rig_id))

    def list_rigs(self, owner: str, offset: int, limit: int) -> tuple[list[Rig], int]:
        return self._db.read(lambda c: _rigs.list_rigs(c, owner, offset, limit))

    def delete_rig(self, owner: str, rig_id: str) -> bool:
        return self._db.write(lambda c: _rigs.delete_rig(c, owner, rig_id))

    # ---- jobs
    def create_job(self, owner: str, job_id: str, rig_id: str, options: dict, sources: list[str]) -> Job:
        try:
            return self._db.write(lambda c: _jobs.create_job(c, owner, job_id, rig_id, options, sources,
                                                             self.clock()))
        except exc.IntegrityError as e:
            raise Conflict(f"job id {job_id} is taken") from e

    def get_job(self, owner: str | None, job_id: str) -> Job | None:
        return self._db.read(lambda c: _jobs.get_job(c, owner, job_id))

    def list_jobs(self, owner: str, offset: int, limit: int, state: str | None = None) -> tuple[list[Job], int]:
        return self._db.read(lambda c: _jobs.list_jobs(c, owner, offset, limit, state))

    def cancel_job(self, owner: str, job_id: str) -> Job | None:
        return self._db.write(lambda c: _jobs.cancel_job(c, owner, job_id, self.clock()))

    def ended_frames(self, job_id: str, after_seq: int = 0) -> list[Frame]:
        return self._db.read(lambda c: _jobs.ended_frames(c, job_id, after_seq))

    def frame(self, job_id: str, n: int) -> Frame | None:
        return self._db.read(lambda c: _jobs.frame(c, job_id, n))

    def frames(self, job_id: str) -> list[Frame]:
        return self._db.read(lambda c: _jobs.all_frames(c, job_id))

    # ---- work queue (trainers)
    def claim(self, worker: str, lease_s: float) -> Claim | None:
        return self._db.write(lambda c: _queue.claim(c, worker, lease_s, self.clock()))

    def renew(self, claim: Claim, lease_s: float) -> bool:
        return self._db.write(lambda c: _queue.renew(c, claim, lease_s, self.clock()))

    def complete(self, claim: Claim, result: dict, loss: float, seconds: float) -> bool:
        return self._db.write(lambda c: _queue.complete(c, claim, result, loss, seconds, self.clock()))

    def fail(self, claim: Claim, error: str) -> bool:
        return self._db.write(lambda c: _queue.fail(c, claim, error, self.clock()))

    def release(self, claim: Claim) -> bool:
        return self._db.write(lambda c: _queue.release(c, claim))

    # ---- retention
    def old_jobs(self, finished_before: float) -> list[str]:
        return self._db.read(lambda c: _jobs.old_jobs(c, finished_before))

    def forget_job(self, job_id: str) -> bool:
        return self._db.write(lambda c: _jobs.forget_job(c, job_id))
