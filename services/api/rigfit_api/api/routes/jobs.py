"""/jobs: create (upload frames), list, read, events, previews, animation, cancel (docs/contract.md, HTTP).

- POST /jobs (multipart: `rig_id`, 1+ `frames` files (images, one zip of images, or one video), optional
  `options` JSON, optional `fps`, `start_frame`): every frame is decoded and checked before anything is
  created (rigfit_api.uploads); 202 {"id", "state": "queued", ...}. Limits: max_upload_mb (413),
  max_frames, max_image_pixels; bad options: 400 `bad_options` / 422 `option_unsupported`.
- GET /jobs?offset&limit&state (newest first), GET /jobs/{id}: JobPublic, with `eta_s` = elapsed since
  started_at / frames ended x frames left (null when unknown, 0 once completed or failed).
- GET /jobs/{id}/events: server-sent events (rigfit_api.api.events): `frame`, `progress`, `done`; every event
  has an `id:` that `Last-Event-ID` resumes after (422 unless an integer >= 0).
- GET /jobs/{id}/frames/{n}/preview.png: the trainer's target | fit | difference sheet (404 until written).
- GET /jobs/{id}/animation?format=json|fbx|bvh|glb|blend: see rigfit_api.exporter.
- POST /jobs/{id}/cancel: 200 with the job (state cancelled); 409 `job_finished` for an ended job.
Another key's job answers 404 `job_not_found`, exactly like a missing one.
"""

from __future__ import annotations

import math
import shutil
import time
import uuid
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from sse_starlette import EventSourceResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from rigfit_proto.animation import timing_problem
from rigfit_proto.job import OptionError, parse_options, resolve_method
from rigfit_proto.registration import Registration

from ...errors import ApiError, BadRequest, ConflictError, NotFoundError, Unprocessable
from ...exporter import FORMATS, MEDIA_TYPES, animation_document, export_file, write_job_info
from ...store.errors import NotFound
from ...store.models import Job, Rig
from ...uploads import ByteBudget, FrameLimits, stage_frames
from ..deps import OwnerDep, SettingsDep, StoreDep, Offset, FrameIndex
from ..events import event_response, resume_seq
from ..schemas import ERROR_RESPONSES, JobCreate, JobPublic, JobsPublic, JobState, eta_s, multipart_body
from .rigs import _text_field

router = APIRouter(prefix="/jobs", tags=["jobs"], responses=ERROR_RESPONSES)
FORM_FIELDS = ("rig_id", "frames", "options", "fps", "start_frame")
MAX_FIELD_BYTES = 1024 * 1024
DEFAULT_FPS = 24.0



def job_public(job: Job, now: float | None = None) -> JobPublic:
    return JobPublic(id=job.id, rig_id=job.rig_id, state=job.state, frames_total=job.frames_total,
                     frames_done=job.frames_done, frames_failed=job.frames_failed,
                     eta_s=eta_s(job, time.time() if now is None else now), error=job.error, options=job.options,
                     created_at=job.created_at, started_at=job.started_at, finished_at=job.finished_at)


def owned_job(store, owner: str, job_id: str) -> Job:
    job = store.get_job(owner, job_id)
    if job is None:
        raise NotFoundError(f"no job {job_id}", "job_not_found")
    return job


# -- POST /jobs --------------------------------------------------------------------------------------------------

def _number_field(form, name: str, kind, minimum, exclusive: bool):
    text = _text_field(form, name)
    if text is None:
        return None
    try:
        value = kind(text)
    except ValueError:
        raise Unprocessable(f"form field {name}: {text[:40]!r} is not a{'n integer' if kind is int else ' number'}") from None
    if (kind is float and not math.isfinite(value)) or value < minimum or (exclusive and value == minimum):
        raise Unprocessable(f"form field {name}: must be {'>' if exclusive else '>='} {minimum}")
    return value


def _check_timing(fps: float | None, start_frame: int, frames: int) -> None:
    """422 naming the form field when fps or start_frame cannot be exported (rigfit_proto.animation bounds)."""
    if fps is not None and (why := timing_problem(fps, None)):
        raise Unprocessable(f"form field fps: {why}")
    if why := timing_problem(None, start_frame, frames):
        raise Unprocessable(f"form field start_frame: {why}")


def _options(text: str | None, registration: dict) -> dict:
    try:
        opts = parse_options(text)
    except OptionError as e:
        raise ApiError(422 if e.code == "option_unsupported" else 400, e.code, e.message) from None
    if opts.bones is not None:
        known = {c.get("name") for c in registration.get("facial_controls", []) if isinstance(c, dict)}
        known.add(registration.get("head_bone"))  # the head row (head_motion)
        known |= {f"{k.get('mesh')}/{k.get('name')}" for k in registration.get("shape_keys", []) if isinstance(k, dict)}
        unknown = [b for b in opts.bones if b not in known]
        if unknown:
            raise BadRequest(f"options.bones: not facial controls, the head bone or shape keys (Mesh/Key) of this "
                             f"rig: {', '.join(map(str, unknown[:10]))}", "bad_options")
    return opts.model_dump(mode="json", exclude_unset=True)


def _make_job(settings, store, owner: str, rig: Rig, frames: list[UploadFile], options: dict,
              fps: float | None, start_frame: int) -> Job:
    """Decode every frame into DATA/jobs/<id>/frames, then insert the job; nothing is left behind on failure."""
    try:
        reg = Registration.model_validate(rig.registration)
    except ValidationError:
        raise ConflictError(f"rig {rig.id} has an unreadable registration: upload it again", "rig_invalid") from None
    job_id = uuid.uuid4().hex
    folder = settings.jobs_dir / job_id
    work = settings.tmp_dir / f"job-{job_id}"
    limits = FrameLimits(settings.max_frames, settings.max_image_pixels, 4 * settings.max_upload_bytes)
    try:
        staged = stage_frames(frames, work, folder / "frames", resolution=tuple(reg.camera.resolution),
                              background=tuple(reg.render.background), limits=limits,
                              budget=ByteBudget(settings.max_upload_bytes))
        if fps is None and staged.fps is not None and (why := timing_problem(staged.fps, None)):
            raise Unprocessable(f"the frames' own rate: {why}: send form field fps", "frames_invalid")
        _check_timing(None, start_frame, len(staged.sources))
        write_job_info(folder, rig, settings.rigs_dir / rig.id / "reg", fps=fps or staged.fps or DEFAULT_FPS,
                       start_frame=start_frame, method=resolve_method(options.get("method"), reg))
        try:
            return store.create_job(owner, job_id, rig.id, options, staged.sources)
        except NotFound:
            raise NotFoundError(f"no rig {rig.id} (deleted meanwhile)", "rig_not_found") from None
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    finally:
        shutil.rmtree(work, ignore_errors=True)


_CREATE_DOC = multipart_body({
    "rig_id": {"type": "string"},
    "frames": {"type": "array", "items": {"type": "string", "format": "binary"},
               "description": "image files, or one zip of images, or one video"},
    "options": {"type": "string", "description": JobCreate.model_fields["options"].description},
    "fps": {"type": "number", "description": JobCreate.model_fields["fps"].description},
    "start_frame": {"type": "integer", "description": JobCreate.model_fields["start_frame"].description},
}, ["rig_id", "frames"])


@router.post("", status_code=202, response_model=JobPublic, openapi_extra=_CREATE_DOC,
             summary="upload frames and queue a job")
async def create_job(request: Request, owner: OwnerDep, settings: SettingsDep, store: StoreDep) -> JSONResponse:
    try:
        form = await request.form(max_files=settings.max_frames, max_fields=20, max_part_size=MAX_FIELD_BYTES)
    except StarletteHTTPException as e:
        if "too many files" in str(e.detail).lower():
            raise Unprocessable(f"more than {settings.max_frames} frames (max_frames)", "too_many_frames") from None
        raise
    try:
        unknown = sorted(set(form.keys()) - set(FORM_FIELDS))
        if unknown:
            raise Unprocessable(f"unknown form field(s) {', '.join(unknown)}: known are {', '.join(FORM_FIELDS)}")
        rig_id = _text_field(form, "rig_id")
        if rig_id is None:
            raise Unprocessable("form field rig_id is required")
        frames = form.getlist("frames")
        if not frames:
            raise Unprocessable("send one or more `frames` files: images, one zip of images, or one video",
                                "frames_invalid")
        if not all(isinstance(f, UploadFile) for f in frames):
            raise Unprocessable("form field frames: must be files, not text", "frames_invalid")
        fps = _number_field(form, "fps", float, 0, exclusive=True)
        start_frame = _number_field(form, "start_frame", int, 0, exclusive=False) or 0
        _check_timing(fps, start_frame, 1)
        rig = await run_in_threadpool(store.get_rig, owner, rig_id)
        if rig is None:
            raise NotFoundError(f"no rig {rig_id}", "rig_not_found")
        options = _options(_text_field(form, "options"), rig.registration)
        job = await run_in_threadpool(_make_job, settings, store, owner, rig, frames, options, fps, start_frame)
    finally:
        await form.close()
    return JSONResponse(job_public(job).model_dump(mode="json"), status_code=202)


# -- reads ---------------------------------------------------------------------------------------------------------

@router.get("", response_model=JobsPublic, summary="this key's jobs, newest first")
def list_jobs(owner: OwnerDep, store: StoreDep, offset: Offset = 0,
              limit: Annotated[int, Query(ge=1, le=100)] = 20, state: JobState | None = None) -> JobsPublic:
    items, total = store.list_jobs(owner, offset, limit, state)
    now = time.time()
    return JobsPublic(items=[job_public(j, now) for j in items], total=total, offset=offset, limit=limit)


@router.get("/{job_id}", response_model=JobPublic, summary="one job's state")
def get_job(job_id: str, owner: OwnerDep, store: StoreDep) -> JobPublic:
    return job_public(owned_job(store, owner, job_id))


@router.post("/{job_id}/cancel", response_model=JobPublic, summary="cancel a queued or running job")
def cancel_job(job_id: str, owner: OwnerDep, store: StoreDep) -> JobPublic:
    job = owned_job(store, owner, job_id)
    if job.ended:
        raise ConflictError(f"job {job.id} has ended already ({job.state})", "job_finished")
    job = store.cancel_job(owner, job.id)
    if job is None:
        raise NotFoundError(f"no job {job_id}", "job_not_found")
    if job.state != "cancelled":
        raise ConflictError(f"job {job.id} has ended already ({job.state})", "job_finished")
    return job_public(job)


@router.get("/{job_id}/frames/{n}/preview.png", response_class=FileResponse, summary="target | fit | difference",
            responses={200: {"content": {"image/png": {}}}})
def frame_preview(job_id: str, n: FrameIndex, owner: OwnerDep, settings: SettingsDep, store: StoreDep) -> FileResponse:
    job = owned_job(store, owner, job_id)
    if not 0 <= n < job.frames_total:
        raise NotFoundError(f"job {job.id} has frames 0 to {job.frames_total - 1}, not {n}", "frame_not_found")
    path = settings.jobs_dir / job.id / "previews" / f"{int(n)}.png"
    if not path.is_file():
        raise NotFoundError(f"frame {n} of job {job.id} has no preview yet", "preview_not_ready")
    return FileResponse(path, media_type="image/png")


@router.get("/{job_id}/animation", summary="the animation (json while running: the frames fitted so far)",
            responses={200: {"content": {"application/json": {}, "application/octet-stream": {}}}})
async def animation(job_id: str, owner: OwnerDep, settings: SettingsDep, store: StoreDep,
                    format: Annotated[str, Query(description="json, fbx, bvh, glb or blend")] = "json"):
    fmt = format.lower().lstrip(".")
    if fmt not in FORMATS:
        raise BadRequest(f"format={format[:20]}: choose one of {', '.join(FORMATS)}", "format_unknown")
    job = await run_in_threadpool(owned_job, store, owner, job_id)
    if fmt == "json":
        doc, partial = await run_in_threadpool(animation_document, settings, store, job)
        return JSONResponse(doc, headers={"X-Rigfit-Partial": "true" if partial else "false",
                                          "Content-Disposition": f'inline; filename="{job.id}.json"'})
    path = await run_in_threadpool(export_file, settings, store, job, fmt)
    return FileResponse(path, media_type=MEDIA_TYPES[fmt], filename=f"{job.id}.{fmt}")


# -- events ----------------------------------------------------------------------------------------------------------

@router.get("/{job_id}/events", summary="server-sent events: progress, frame, done",
            responses={200: {"content": {"text/event-stream": {}}}})
async def job_events(job_id: str, owner: OwnerDep, store: StoreDep,
                     last_event_id: Annotated[str | None, Header(alias="Last-Event-ID")] = None) -> EventSourceResponse:
    seq = resume_seq(last_event_id)
    job = await run_in_threadpool(owned_job, store, owner, job_id)
    return event_response(store, owner, job.id, seq)
