"""/rigs: upload (register), list, read, images, delete (docs/contract.md, HTTP).

- POST /rigs (multipart: `file`, optional `armature`, `head_bone`, `include`, `exclude`, `tweakers`): 201 with the new
  rig, or 200 with the existing one when this key uploaded the same bytes before (see rigfit_api.registrar).
  The key is checked before the body is read.
- GET /rigs?offset&limit (limit <= 100, newest first), GET /rigs/{id}.
- GET /rigs/{id}/neutral.png; GET /rigs/{id}/impact/{bone}.png: the bone is looked up in registration.json's
  facial_controls and its `impact_map` path is served (a path is never built from the request).
- DELETE /rigs/{id}: 204, the row and DATA/rigs/<id>/ are deleted; 409 `rig_in_use` while a job of it is
  queued or running.
Another key's rig answers 404 `rig_not_found`, exactly like a missing one.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from starlette.datastructures import UploadFile

from ...errors import ConflictError, NotFoundError, Unprocessable
from ...registrar import register_upload
from ...store.errors import Conflict
from ...store.models import Rig
from ..deps import OwnerDep, SettingsDep, StoreDep, Offset
from ..schemas import ERROR_RESPONSES, RigCreate, RigPublic, RigsPublic, multipart_body

router = APIRouter(prefix="/rigs", tags=["rigs"], responses=ERROR_RESPONSES)
FORM_FIELDS = ("armature", "head_bone", "include", "exclude", "tweakers")
MAX_FIELD_BYTES = 64 * 1024


def rig_public(rig: Rig) -> RigPublic:
    return RigPublic(id=rig.id, sha256=rig.sha256, filename=rig.filename, options=rig.options,
                     registration=rig.registration, created_at=rig.created_at)


def owned_rig(store, owner: str, rig_id: str) -> Rig:
    rig = store.get_rig(owner, rig_id)
    if rig is None:
        raise NotFoundError(f"no rig {rig_id}", "rig_not_found")
    return rig


def _text_field(form, name: str) -> str | None:
    values = form.getlist(name)
    if len(values) > 1:
        raise Unprocessable(f"form field {name}: give it once")
    if not values:
        return None
    value = values[0]
    if not isinstance(value, str):
        raise Unprocessable(f"form field {name}: must be text, not a file")
    return value.strip() or None


_UPLOAD_DOC = multipart_body(
    {"file": {"type": "string", "format": "binary", "description": "the rig (.blend, .fbx, .glb, .gltf, .vrm) or a zip"},
     **{k: {"type": "string", "description": (RigCreate.model_fields[k].description or k)} for k in FORM_FIELDS}},
    ["file"])


@router.post("", status_code=201, response_model=RigPublic, openapi_extra=_UPLOAD_DOC,
             summary="upload and register a rig", responses={200: {"model": RigPublic,
                                                                   "description": "the same file again: the existing rig"}})
async def create_rig(request: Request, response: Response, owner: OwnerDep, settings: SettingsDep,
                     store: StoreDep) -> RigPublic:
    async with request.form(max_files=2, max_fields=20, max_part_size=MAX_FIELD_BYTES) as form:
        files = [v for v in form.getlist("file") if isinstance(v, UploadFile)]
        if len(files) != 1 or len(form.getlist("file")) != 1:
            raise Unprocessable("send the rig as exactly one multipart file field named `file`")
        unknown = sorted(set(form.keys()) - {"file", *FORM_FIELDS})
        if unknown:
            raise Unprocessable(f"unknown form field(s) {', '.join(unknown)}: known are file, {', '.join(FORM_FIELDS)}")
        options = {k: v for k in FORM_FIELDS if (v := _text_field(form, k)) is not None}
        rig, created = await run_in_threadpool(register_upload, settings, store, owner, files[0], options)
    response.status_code = 201 if created else 200
    return rig_public(rig)


@router.get("", response_model=RigsPublic, summary="this key's rigs, newest first")
def list_rigs(owner: OwnerDep, store: StoreDep, offset: Offset = 0,
              limit: Annotated[int, Query(ge=1, le=100)] = 20) -> RigsPublic:
    items, total = store.list_rigs(owner, offset, limit)
    return RigsPublic(items=[rig_public(r) for r in items], total=total, offset=offset, limit=limit)


@router.get("/{rig_id}", response_model=RigPublic, summary="one rig and its registration")
def get_rig(rig_id: str, owner: OwnerDep, store: StoreDep) -> RigPublic:
    return rig_public(owned_rig(store, owner, rig_id))


def _reg_file(settings, rig: Rig, relative: str, what: str) -> Path:
    reg = (settings.rigs_dir / rig.id / "reg").resolve()
    path = (reg / relative).resolve()
    if not path.is_relative_to(reg) or not path.is_file():
        raise NotFoundError(f"rig {rig.id} has no {what}", "image_not_found")
    return path


@router.get("/{rig_id}/neutral.png", response_class=FileResponse, summary="the neutral pose as the fitter sees it",
            responses={200: {"content": {"image/png": {}}}})
def neutral_png(rig_id: str, owner: OwnerDep, settings: SettingsDep, store: StoreDep) -> FileResponse:
    rig = owned_rig(store, owner, rig_id)
    return FileResponse(_reg_file(settings, rig, "neutral.png", "neutral.png"), media_type="image/png")


@router.get("/{rig_id}/impact/{bone:path}.png", response_class=FileResponse, summary="a facial control's impact map",
            responses={200: {"content": {"image/png": {}}}})
def impact_png(rig_id: str, bone: str, owner: OwnerDep, settings: SettingsDep, store: StoreDep) -> FileResponse:
    rig = owned_rig(store, owner, rig_id)
    for control in rig.registration.get("facial_controls", []):
        if isinstance(control, dict) and control.get("name") == bone and isinstance(control.get("impact_map"), str):
            return FileResponse(_reg_file(settings, rig, control["impact_map"], f"impact map for {bone!r}"),
                                media_type="image/png")
    raise NotFoundError(f"rig {rig.id} has no facial control named {bone!r}", "bone_not_found")


@router.delete("/{rig_id}", status_code=204, summary="delete a rig and its files")
def delete_rig(rig_id: str, owner: OwnerDep, settings: SettingsDep, store: StoreDep) -> Response:
    rig = owned_rig(store, owner, rig_id)
    try:
        deleted = store.delete_rig(owner, rig.id)
    except Conflict as e:
        raise ConflictError(str(e), "rig_in_use") from None
    if not deleted:
        raise NotFoundError(f"no rig {rig_id}", "rig_not_found")
    shutil.rmtree(settings.rigs_dir / rig.id, ignore_errors=True)
    return Response(status_code=204)
