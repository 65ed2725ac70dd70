"""The studio page (README "From a browser"): GET / answers static/index.html; its scripts, styles and the
vendored libraries are served under /static/ (`mount_static`). Neither needs a key: the page holds no data
and calls the API with the key its user enters (kept in the tab's sessionStorage, sent as X-API-Key).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().parents[2] / "static"
STATIC_PREFIX = "/static"
router = APIRouter(include_in_schema=False)


@router.get("/")
def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})


def mount_static(app: FastAPI) -> None:
    """Serves STATIC_DIR under /static (a missing file is the app's usual 404 `not_found`)."""
    app.mount(STATIC_PREFIX, StaticFiles(directory=STATIC_DIR), name="static")
