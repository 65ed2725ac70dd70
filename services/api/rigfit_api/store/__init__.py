"""The durable job store (docs/gateway.md, "Store"): API keys, rigs, jobs, frames and the trainers' work
queue, in SQLite (one file, WAL) or PostgreSQL, through SQLAlchemy Core.

    store = Store.open(None, data_dir)          # or Store.open("postgresql://...", data_dir)
    store.create_schema()                        # idempotent; every process calls it at start

Modules: schema (tables), engine (connections, transactions), keys, rigs, jobs, queue (one concern
each), store (the `Store` facade), models (value types), errors (typed errors).
"""

from .errors import Conflict, KeyExists, NotFound, StoreError
from .models import (FRAME_STATES, JOB_ACTIVE, JOB_ENDED, JOB_STATES, Claim, Frame, Job, KeyInfo, Rig)
from .queue import MAX_ATTEMPTS
from .store import Store

__all__ = ["Store", "KeyInfo", "Rig", "Job", "Frame", "Claim", "StoreError", "NotFound", "Conflict",
           "KeyExists", "MAX_ATTEMPTS", "JOB_STATES", "JOB_ACTIVE", "JOB_ENDED", "FRAME_STATES"]
