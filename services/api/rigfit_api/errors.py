"""Typed HTTP errors and the handlers that turn every failure into the contract's error body.

CONTRACT.md (HTTP): errors are JSON `{"error": {"code": "...", "message": "what to fix"}}` with a 4xx status.

- Routes and the modules they call raise `ApiError(status, code, message)` (or a subclass); nothing else in
  the gateway builds error responses.
- `install_handlers(app)` maps: ApiError -> its status/code; RequestValidationError -> 422 `invalid_request`
  naming the wrong field(s); starlette's HTTPException (404 unknown route, 405 wrong method, 400 malformed
  multipart) -> that status; a client that hangs up mid-request (starlette's ClientDisconnect) -> one INFO
  log line, no traceback (the answer reaches nobody); any other exception -> 500 `internal_error` (logged
  with an incident id; the body never carries a traceback).
- `BodySizeLimit` (ASGI middleware) refuses request bodies over a byte limit with 413 `upload_too_large`:
  at once when Content-Length says so, else as soon as the streamed body passes the limit.
"""

from __future__ import annotations

import logging
import uuid
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

log = logging.getLogger("rigfit_api")


class ApiError(Exception):
    """An error answer: HTTP `status`, a stable machine-readable `code`, and a one-line `message` for people."""

    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.headers = status, code, message, headers


class BadRequest(ApiError):
    def __init__(self, message: str, code: str = "bad_request"):
        super().__init__(400, code, message)


class Unauthorized(ApiError):
    def __init__(self, message: str, code: str = "unauthorized"):
        super().__init__(401, code, message)


class NotFoundError(ApiError):
    def __init__(self, message: str, code: str = "not_found"):
        super().__init__(404, code, message)


class ConflictError(ApiError):
    def __init__(self, message: str, code: str = "conflict"):
        super().__init__(409, code, message)


class PayloadTooLarge(ApiError):
    def __init__(self, message: str, code: str = "upload_too_large"):
        super().__init__(413, code, message)


class Unprocessable(ApiError):
    def __init__(self, message: str, code: str = "invalid_request"):
        super().__init__(422, code, message)


class Unavailable(ApiError):
    def __init__(self, message: str, code: str = "unavailable"):
        super().__init__(503, code, message)


_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found", 405: "method_not_allowed",
          406: "not_acceptable", 409: "conflict", 413: "upload_too_large", 415: "unsupported_media_type",
          422: "invalid_request", 429: "too_many_requests", 500: "internal_error", 503: "unavailable"}


def error_body(code: str, message: str) -> dict:
    return {"error": {"code": code, "message": message}}


def error_response(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(error_body(code, message), status_code=status, headers=headers)


def mb(n_bytes: int) -> str:
    """A byte limit as people read it: 512 MB, 0.5 MB."""
    return f"{n_bytes / (1024 * 1024):g} MB"


def _loc(loc) -> str:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("query", "path", "header", "body", "cookie"):
        kind, rest = parts[0], parts[1:]
        return f"{kind} field {'.'.join(rest)}" if rest else kind
    return ".".join(parts) or "request"


def validation_message(errors) -> str:
    """One line naming every wrong field: 'query field limit: Input should be less than or equal to 100'."""
    items = [f"{_loc(e.get('loc', ()))}: {e.get('msg', 'invalid')}" for e in errors[:5]]
    more = f" (and {len(errors) - 5} more)" if len(errors) > 5 else ""
    return "; ".join(items) + more if items else "invalid request"


async def _api_error(_request: Request, exc: ApiError) -> JSONResponse:
    return error_response(exc.status, exc.code, exc.message, exc.headers)


async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
    return error_response(422, "invalid_request", validation_message(exc.errors()))


def _allowed_methods(request: Request) -> str | None:
    """Every method some route serves on this path (starlette's own Allow names only the first route's)."""
    from starlette.routing import Match

    methods = []
    for method in ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"):
        scope = {**request.scope, "method": method}
        if any(route.matches(scope)[0] == Match.FULL for route in getattr(request.app, "routes", [])):
            methods.append(method)
    return ", ".join(methods) or None


async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    status = exc.status_code
    code = _CODES.get(status, "error")
    detail = exc.detail if isinstance(exc.detail, str) else None
    try:
        phrase = HTTPStatus(status).phrase
    except ValueError:
        phrase = ""
    if status == 404 and (detail is None or detail == phrase):
        message = f"no such route: {request.method} {request.url.path} (see /api/v1/openapi.json)"
    elif status == 405:
        allowed = _allowed_methods(request) or (exc.headers or {}).get("Allow")
        message = f"{request.method} is not allowed on {request.url.path}" + (f" (allowed: {allowed})" if allowed else "")
        if allowed:
            return error_response(status, code, message, {**(exc.headers or {}), "Allow": allowed})
    else:
        message = detail or phrase or "error"
    return error_response(status, code, message, dict(exc.headers) if exc.headers else None)


async def _disconnected(request: Request, _exc: ClientDisconnect) -> JSONResponse:
    log.info("client disconnected during %s %s: request dropped", request.method, request.url.path)
    return error_response(400, "client_disconnected", "the client closed the connection before the request ended")


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    incident = uuid.uuid4().hex[:12]
    log.error("internal error %s on %s %s", incident, request.method, request.url.path,
              exc_info=(type(exc), exc, exc.__traceback__))
    return error_response(500, "internal_error",
                          f"the server failed on this request (incident {incident}); the server log has details")


def install_handlers(app: FastAPI) -> None:
    """Register the handlers above on `app` (every error answer becomes the contract's error body)."""
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(ClientDisconnect, _disconnected)
    app.add_exception_handler(Exception, _unexpected)


class BodyTooLarge(PayloadTooLarge):
    """Raised from the wrapped `receive` when a streamed body passes the limit (handled as an ApiError)."""


class BodySizeLimit:
    """ASGI middleware: HTTP request bodies larger than `max_bytes` get 413 `upload_too_large`."""

    def __init__(self, app, max_bytes: int, limit_bytes: int | None = None, what: str = "max_upload_mb"):
        """max_bytes: the refused size; limit_bytes: the configured limit the message names (max_bytes
        may add room for the multipart framing)."""
        self.app, self.max_bytes, self.what = app, max_bytes, what
        self.limit_bytes = max_bytes if limit_bytes is None else limit_bytes

    def _message(self) -> str:
        return f"the request is larger than the upload limit of {mb(self.limit_bytes)} ({self.what})"

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    await error_response(400, "bad_request", "Content-Length is not a number")(scope, receive, send)
                    return
        if length is not None and length > self.max_bytes:
            await error_response(413, "upload_too_large", self._message())(scope, receive, send)
            return
        seen = 0

        async def limited_receive():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLarge(self._message())
            return message

        await self.app(scope, limited_receive, send)
