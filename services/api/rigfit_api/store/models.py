"""The store's value types: frozen dataclasses built from rows, never bound to a connection.

Times are UTC epoch seconds (float, `time.time()` of the process that wrote them). JSON columns come back
as plain dicts. Paths are relative to the data directory (docs/gateway.md, "Data directory"). Job and frame
states and their allowed moves are the job contract's (rigfit_proto.job), re-exported here for the store.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from rigfit_proto.job import FRAME_ENDED, FRAME_STATES, JOB_ACTIVE, JOB_ENDED, JOB_STATES

__all__ = ["FRAME_ENDED", "FRAME_STATES", "JOB_ACTIVE", "JOB_ENDED", "JOB_STATES", "Claim", "Frame", "Job",
           "KeyInfo", "Rig"]


@dataclass(frozen=True)
class KeyInfo:
    """An API key as listed: never the token nor its hash."""
    id: str
    name: str
    prefix: str            # the token's first 8 characters ("rk_" + 5)
    created_at: float
    revoked_at: float | None

    @property
    def revoked(self) -> bool:
        return self.revoked_at is not None

    @classmethod
    def from_row(cls, r: Mapping[str, Any]) -> "KeyInfo":
        return cls(id=r["id"], name=r["name"], prefix=r["prefix"], created_at=r["created_at"],
                   revoked_at=r["revoked_at"])


@dataclass(frozen=True)
class Rig:
    id: str
    owner: str
    sha256: str
    filename: str
    options: dict
    registration: dict
    created_at: float

    @property
    def reg_path(self) -> str:
        """The registration folder, relative to the data directory."""
        return f"rigs/{self.id}/reg"

    @classmethod
    def from_row(cls, r: Mapping[str, Any]) -> "Rig":
        return cls(id=r["id"], owner=r["owner"], sha256=r["sha256"], filename=r["filename"],
                   options=dict(r["options"] or {}), registration=dict(r["registration"] or {}),
                   created_at=r["created_at"])


@dataclass(frozen=True)
class Job:
    id: str
    owner: str
    rig_id: str
    state: str             # one of JOB_STATES
    options: dict
    frames_total: int
    frames_done: int
    frames_failed: int
    error: str | None
    created_at: float
    started_at: float | None
    finished_at: float | None

    @property
    def ended(self) -> bool:
        return self.state in JOB_ENDED

    @classmethod
    def from_row(cls, r: Mapping[str, Any]) -> "Job":
        return cls(id=r["id"], owner=r["owner"], rig_id=r["rig_id"], state=r["state"],
                   options=dict(r["options"] or {}), frames_total=r["frames_total"],
                   frames_done=r["frames_done"], frames_failed=r["frames_failed"], error=r["error"],
                   created_at=r["created_at"], started_at=r["started_at"], finished_at=r["finished_at"])


@dataclass(frozen=True)
class Frame:
    job_id: str
    n: int
    source: str
    state: str             # one of FRAME_STATES
    attempts: int
    result: dict | None    # the animation frame of docs/contract.md without "frame", once done
    loss: float | None
    error: str | None
    seconds: float | None
    done_seq: int | None   # store-wide order in which frames ended (done or failed)
    finished_at: float | None
    worker: str | None = None   # the lease holder (while active) or the worker that ended it (extra field)

    @property
    def frame_path(self) -> str:
        return f"jobs/{self.job_id}/frames/{self.n}.png"

    @classmethod
    def from_row(cls, r: Mapping[str, Any]) -> "Frame":
        return cls(job_id=r["job_id"], n=r["n"], source=r["source"], state=r["state"],
                   attempts=r["attempts"], result=r["result"], loss=r["loss"], error=r["error"],
                   seconds=r["seconds"], done_seq=r["done_seq"], finished_at=r["finished_at"],
                   worker=r["lease_owner"])


@dataclass(frozen=True)
class Claim:
    """One leased frame, as a trainer gets it from `Store.claim`.

    `lease` identifies this particular lease (extra field): `renew`, `complete`, `fail` and `release`
    count only while the frame is still active under this worker AND this lease.
    """
    job_id: str
    n: int
    worker: str
    rig_id: str
    options: dict
    source: str
    frame_path: str          # jobs/<job>/frames/<n>.png, relative to the data directory
    reg_path: str            # rigs/<rig>/reg, relative to the data directory
    prev_result: dict | None  # frame n-1's result when it is done (warm start), else None
    attempts: int            # this claim's attempt number, 1-based
    lease: str = ""
