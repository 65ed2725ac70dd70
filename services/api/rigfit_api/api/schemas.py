"""Request and response bodies of the HTTP contract (docs/contract.md, "HTTP"), in Create/Public sets.

Public models are what the gateway answers; the multipart forms of POST /rigs and POST /jobs are parsed by
the routes themselves (so the API key is checked before the upload is read) and described for OpenAPI by
`multipart_body`. Every field the contract names is here; the others are additive.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, Field

from rigfit_proto.animation import MAX_FPS, MAX_FRAME, MIN_FPS
from rigfit_proto.job import JOB_STATES

if TYPE_CHECKING:
    from ..store.models import Job

JobState = Literal[JOB_STATES]  # the job contract's states (rigfit_proto.job), defined there once


class ErrorDetail(BaseModel):
    code: str = Field(description="stable machine-readable code, e.g. upload_too_large")
    message: str = Field(description="what to fix, for people")


class ErrorBody(BaseModel):
    error: ErrorDetail


class HealthPublic(BaseModel):
    status: Literal["ok"] = "ok"
    workers: int = Field(description="live render workers of the broker (0 when unknown)")
    version: str


class RigCreate(BaseModel):
    """The optional form fields of POST /rigs (the rig itself is the `file` part)."""

    armature: str | None = None
    head_bone: str | None = None
    include: str | None = Field(None, description="regex of bones to consider even if excluded by default")
    exclude: str | None = Field(None, description="regex of bones never to use as controls")
    tweakers: str | None = Field(None, description="true: a control rig's tweakers are facial controls too "
                                                   "(true/false, 1/0, yes/no, on/off; default false)")


class RigPublic(BaseModel):
    id: str
    sha256: str = Field(description="sha256 of the uploaded bytes")
    filename: str
    options: dict[str, Any] = Field(description="the registration options given at upload")
    registration: dict[str, Any] = Field(description="registration.json (format rigfit.registration/1)")
    created_at: float


class RigsPublic(BaseModel):
    items: list[RigPublic]
    total: int
    offset: int
    limit: int


class JobCreate(BaseModel):
    """The form fields of POST /jobs besides the `frames` files."""

    rig_id: str
    options: str | None = Field(None, description="job options as JSON (docs/contract.md, Job options)")
    fps: float | None = Field(None, ge=MIN_FPS, le=MAX_FPS,
                              description=f"frames per second, {MIN_FPS:g} to {MAX_FPS:g} (default: the video's or "
                                          "GIF's, else 24)")
    start_frame: int = Field(0, ge=0, le=MAX_FRAME, description=f"scene frame of the first input frame; the last "
                                                                 f"frame (start_frame + frames - 1) ends by {MAX_FRAME}")


class JobPublic(BaseModel):
    id: str
    rig_id: str
    state: JobState
    frames_total: int
    frames_done: int
    frames_failed: int = 0
    eta_s: float | None = Field(None, description="seconds left, estimated; null when unknown")
    error: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)
    created_at: float
    started_at: float | None = None
    finished_at: float | None = None


class JobsPublic(BaseModel):
    items: list[JobPublic]
    total: int
    offset: int
    limit: int


def multipart_body(properties: dict[str, dict], required: list[str]) -> dict:
    """`openapi_extra` describing a multipart/form-data request body (for routes that parse the form)."""
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "properties": properties, "required": required}}}}}


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    s: {"model": ErrorBody, "description": d} for s, d in {
        400: "bad request", 401: "missing, unknown or revoked X-API-Key", 404: "not found (or another key's)",
        409: "state conflict", 413: "upload too large", 422: "invalid input"}.items()}


def eta_s(job: "Job", now: float) -> float | None:
    """Seconds left: elapsed since started_at / frames ended x frames left; None when unknown."""
    if job.state in ("completed", "failed"):
        return 0.0
    if job.state != "running" or job.started_at is None:
        return None
    ended = job.frames_done + job.frames_failed
    if ended <= 0:
        return None
    left = max(job.frames_total - ended, 0)
    return round(max(now - job.started_at, 0.0) / ended * left, 3)
