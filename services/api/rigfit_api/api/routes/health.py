"""GET /health (also /api/v1/health), the one route without an API key.

`workers` is the number of live render workers: `app.state.worker_count()` when the process that serves the
app set one (`rigfit api` / `rigfit up` ask the broker in the background), else 0. It never fails the health
check: a callable that raises or returns nonsense counts as 0.
"""

from __future__ import annotations

import logging

from fastapi import APIRouter, Request

from ... import __version__
from ..schemas import HealthPublic

log = logging.getLogger("rigfit_api")
router = APIRouter(tags=["health"])


def worker_count(request: Request) -> int:
    count = getattr(request.app.state, "worker_count", None)
    if count is None:
        return 0
    try:
        n = int(count())
    except Exception:  # noqa: BLE001 - the broker's state must never break /health
        log.exception("worker_count failed")
        return 0
    return max(n, 0)


@router.get("/health", response_model=HealthPublic, summary="liveness and render workers")
def health(request: Request) -> HealthPublic:
    return HealthPublic(status="ok", workers=worker_count(request), version=__version__)
