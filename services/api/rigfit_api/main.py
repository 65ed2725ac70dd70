"""The gateway app (docs/gateway.md): `create_app(settings, store) -> FastAPI`.

    uvicorn --factory rigfit_api.main:create_app      # Settings() from RIGFIT_* variables

Contract:
- Routes live under /api/v1 (OpenAPI at /api/v1/openapi.json, docs at /api/v1/docs); GET /health answers at
  /health and /api/v1/health, without a key; the studio page answers at / (static files under /static,
  `api/routes/page.py`), without a key.
- `store` None: the app opens `Store.open(settings.database, settings.data)` and closes it at shutdown; a
  given store is the caller's to close. Either way `create_schema()` runs once here.
- DATA/tmp, DATA/rigs and DATA/jobs are made at start.
- `app.state.worker_count`: an optional zero-argument callable giving the live render workers for /health
  (set by `rigfit api` / `rigfit up`); None answers 0.
- Request bodies are limited to max_upload_mb (+ FORM_SLACK_BYTES for the multipart framing): 413.
- Retention (lifespan): a daemon thread sweeps once at start and every RETENTION_EVERY_S, deleting the files
  and rows of jobs that ended more than retention_days ago (0 keeps everything) and leftovers in DATA/tmp
  older than TMP_MAX_AGE_S. `app.state.retention.sweep()` runs one sweep now.
"""

from __future__ import annotations

import logging
import shutil
import threading
import time
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import APIRouter, FastAPI

from . import __version__
from .api.routes import health, jobs, page, rigs
from .errors import BodySizeLimit, install_handlers
from .settings import Settings
from .store import Store

log = logging.getLogger("rigfit_api")
API_PREFIX = "/api/v1"
FORM_SLACK_BYTES = 1024 * 1024
RETENTION_EVERY_S = 3600.0
TMP_MAX_AGE_S = 24 * 3600.0


class Retention:
    """Deletes ended jobs older than settings.retention_days (files, then rows) and stale DATA/tmp entries."""

    def __init__(self, settings: Settings, store: Store, every_s: float = RETENTION_EVERY_S):
        self.settings, self.store, self.every_s = settings, store, every_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def sweep(self, now: float | None = None) -> list[str]:
        """One pass; returns the ids of the jobs it deleted."""
        now = time.time() if now is None else now
        deleted: list[str] = []
        if self.settings.retention_days > 0:
            for job_id in self.store.old_jobs(now - self.settings.retention_days * 86400.0):
                shutil.rmtree(self.settings.jobs_dir / job_id, ignore_errors=True)
                self.store.forget_job(job_id)
                deleted.append(job_id)
        tmp = self.settings.tmp_dir
        if tmp.is_dir():
            for entry in tmp.iterdir():
                try:
                    if now - entry.lstat().st_mtime > TMP_MAX_AGE_S:
                        if entry.is_dir() and not entry.is_symlink():
                            shutil.rmtree(entry, ignore_errors=True)
                        else:
                            entry.unlink(missing_ok=True)
                except OSError:
                    continue
        if deleted:
            log.info("retention: deleted %d job(s) older than %g days", len(deleted), self.settings.retention_days)
        return deleted

    def _loop(self) -> None:
        while True:
            try:
                self.sweep()
            except Exception:  # noqa: BLE001 - a failed sweep (database away) is retried next time
                log.exception("retention sweep failed")
            if self._stop.wait(self.every_s):
                return

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="retention", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
            self._thread = None


def create_app(settings: Settings | None = None, store: Store | None = None) -> FastAPI:
    """The gateway for `settings` (default: Settings() from the environment); see the module docstring."""
    settings = settings if settings is not None else Settings()
    for folder in (settings.data, settings.tmp_dir, settings.rigs_dir, settings.jobs_dir):
        Path(folder).mkdir(parents=True, exist_ok=True)
    own_store = store is None
    if store is None:
        store = Store.open(settings.database, settings.data)
    store.create_schema()
    retention = Retention(settings, store)

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        retention.start()
        try:
            yield
        finally:
            retention.stop()
            if own_store:
                store.close()

    app = FastAPI(title="rigfit gateway", version=__version__, lifespan=lifespan,
                  description="Fits facial animation from video frames onto 3D character rigs.",
                  openapi_url=f"{API_PREFIX}/openapi.json", docs_url=f"{API_PREFIX}/docs", redoc_url=None)
    app.state.settings = settings
    app.state.store = store
    app.state.retention = retention
    app.state.worker_count = None
    install_handlers(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_upload_bytes + FORM_SLACK_BYTES,
                       limit_bytes=settings.max_upload_bytes)
    app.include_router(health.router, include_in_schema=False)
    api = APIRouter(prefix=API_PREFIX)
    api.include_router(health.router)
    api.include_router(rigs.router)
    api.include_router(jobs.router)
    app.include_router(api)
    app.include_router(page.router)
    page.mount_static(app)
    return app
