"""Dependencies of the routes, as `Annotated` aliases.

- `SettingsDep`: the app's Settings (app.state.settings).
- `StoreDep`: the app's Store (app.state.store; opened by create_app).
- `OwnerDep`: the owner id of the request's `X-API-Key`; 401 `unauthorized` when the header is missing or the
  key is unknown or revoked. Every route but /health depends on it, so another key's rigs and jobs are never
  visible (they answer 404 exactly like missing ones).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import APIKeyHeader

from ..errors import Unauthorized
from ..settings import Settings
from ..store import Store

API_KEY_HEADER = "X-API-Key"
_api_key = APIKeyHeader(name=API_KEY_HEADER, auto_error=False, description="an API key (`rigfit keys create`)")


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> Store:
    return request.app.state.store


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[Store, Depends(get_store)]


async def get_owner(store: StoreDep, key: Annotated[str | None, Depends(_api_key)]) -> str:
    if not key:
        raise Unauthorized(f"send an API key in the {API_KEY_HEADER} header (make one with `rigfit keys create NAME`)")
    owner = await run_in_threadpool(store.authenticate, key.strip())
    if owner is None:
        raise Unauthorized(f"the {API_KEY_HEADER} key is unknown or revoked")
    return owner


OwnerDep = Annotated[str, Depends(get_owner)]


MAX_INDEX = 2**31 - 1  # offsets and frame numbers fit every database's INTEGER (larger: 422, not a 500)
Offset = Annotated[int, Query(ge=0, le=MAX_INDEX, description="items to skip")]
FrameIndex = Annotated[int, Path(ge=0, le=MAX_INDEX, description="0-based frame number in the job")]
