"""GET /jobs/{id}/events as server-sent events (docs/contract.md, "Events"), served by sse-starlette.

The stream polls the store every POLL_S: `frame` {n, state, source, loss, confidence, preview_url, error} for
every ended frame in done_seq order, `progress` {frames_done, frames_failed, frames_total, eta_s, state} when
it changes, `done` {state, error} at the end (state `deleted` if the job went meanwhile), then it closes. It
opens with `retry: 2000`; every event has `id: <done_seq of the last frame sent>`, so `Last-Event-ID`
resumes after it. sse-starlette sends the `: heartbeat` comment every HEARTBEAT_S and stops the generator
when the client goes away.
"""

from __future__ import annotations

import asyncio
import json
import time

from fastapi.concurrency import run_in_threadpool
from sse_starlette import EventSourceResponse, ServerSentEvent

from ..errors import Unprocessable
from ..store.models import Frame, Job
from .schemas import eta_s

POLL_S = 0.5
HEARTBEAT_S = 15.0
RETRY_MS = 2000
SEP = "\n"


def resume_seq(last_event_id: str | None) -> int:
    """The done_seq to resume after: 0 without a Last-Event-ID; 422 unless it is an integer >= 0."""
    if last_event_id is None or not last_event_id.strip():
        return 0
    try:
        seq = int(last_event_id.strip())
    except ValueError:
        raise Unprocessable("Last-Event-ID must be an id this stream sent (an integer)") from None
    if seq < 0:
        raise Unprocessable("Last-Event-ID must be >= 0")
    return seq


def _event(name: str, data: dict, seq: int) -> dict:
    return {"id": str(seq), "event": name, "data": json.dumps(data, separators=(",", ":"))}


def frame_data(job_id: str, f: Frame) -> dict:
    result = f.result or {}
    data = {"n": f.n, "state": f.state, "source": f.source, "loss": f.loss, "confidence": result.get("confidence"),
            "preview_url": f"/api/v1/jobs/{job_id}/frames/{f.n}/preview.png" if f.state == "done" else None}
    if f.state == "failed":
        data["error"] = f.error
    return data


def progress_data(job: Job) -> dict:
    return {"frames_done": job.frames_done, "frames_failed": job.frames_failed, "frames_total": job.frames_total,
            "eta_s": eta_s(job, time.time()), "state": job.state}


async def job_events(store, owner: str, job_id: str, seq: int):
    """The events of one job after done_seq `seq`, as sse-starlette dicts; ends after `done`."""
    last_progress = None
    yield {"retry": RETRY_MS}
    while True:
        job = await run_in_threadpool(store.get_job, owner, job_id)
        if job is None:  # deleted (retention) while streaming
            yield _event("done", {"state": "deleted", "error": "the job was deleted"}, seq)
            return
        for f in await run_in_threadpool(store.ended_frames, job_id, seq):
            # read after the job: a job seen ended has all its frames ended
            seq = max(seq, f.done_seq or 0)
            yield _event("frame", frame_data(job_id, f), seq)
        key = (job.frames_done, job.frames_failed, job.state)
        if key != last_progress:
            last_progress = key
            yield _event("progress", progress_data(job), seq)
        if job.ended:
            yield _event("done", {"state": job.state, "error": job.error}, seq)
            return
        await asyncio.sleep(POLL_S)


def event_response(store, owner: str, job_id: str, seq: int) -> EventSourceResponse:
    return EventSourceResponse(job_events(store, owner, job_id, seq), sep=SEP, ping=HEARTBEAT_S,
                               ping_message_factory=lambda: ServerSentEvent(comment="heartbeat", sep=SEP),
                               headers={"Cache-Control": "no-cache"})
