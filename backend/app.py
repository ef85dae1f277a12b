"""The FastAPI app factory: create_app(settings) builds everything once per process."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm.exc import StaleDataError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.errors import ServiceError, database_error_handler
from backend.runtime import Runtime, build_runtime
from backend.settings import Settings
from backend.text_checks import RejectNul

log = logging.getLogger("dlolab.api")
FRONTEND_DIR = Path(__file__).resolve().parents[1] / "frontend"
API_PREFIX = "/api/v1"


class BodyLimit:
    """Reject request bodies over their limit with 413, by header or while streaming: a
    multipart upload may carry up to `max_upload_bytes`, any other body (JSON) only
    `max_json_bytes`, much less (a JSON body is parsed whole into Python objects)."""

    def __init__(self, app: ASGIApp, *, max_upload_bytes: int, max_json_bytes: int) -> None:
        self.app = app
        self.max_upload_bytes = max_upload_bytes
        self.max_json_bytes = max_json_bytes

    def _limit(self, headers: dict[bytes, bytes]) -> tuple[int, str]:
        """(the byte limit, what it is named) of a request by its content type."""
        content_type = headers.get(b"content-type", b"").split(b";")[0].strip().lower()
        if content_type == b"multipart/form-data":
            return self.max_upload_bytes, "an upload (DLOLAB_MAX_UPLOAD_BYTES)"
        return self.max_json_bytes, "a JSON body (DLOLAB_MAX_JSON_BYTES)"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        limit, what = self._limit(headers)
        # multipart framing adds a little to the file itself: allow for it
        max_bytes = limit + 64 * 1024 if what.startswith("an upload") else limit
        length = headers.get(b"content-length")
        too_large = JSONResponse(
            {"detail": f"request body larger than {limit} bytes, the limit for {what}"},
            status_code=413,
        )
        if length is not None and length.isdigit() and int(length) > max_bytes:
            await too_large(scope, receive, send)
            return
        seen = 0

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > max_bytes:
                    raise _TooLarge()
            return message

        try:
            await self.app(scope, limited_receive, send)
        except _TooLarge:
            await too_large(scope, receive, send)


class _TooLarge(Exception):
    pass


def _install_error_handlers(app: FastAPI) -> None:
    # the database away (PostgreSQL down, SQLite locked past its busy timeout): 503
    app.add_exception_handler(DBAPIError, database_error_handler)

    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status_code == 401 else None
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=headers)

    @app.exception_handler(StaleDataError)
    async def _stale_row(_: Request, exc: StaleDataError) -> JSONResponse:
        # a versioned row changed under a write that no service mapped itself (they name the
        # row and its version): still a 409, never a 500 or a lost update
        return JSONResponse(
            {"detail": f"the row changed while this request wrote it; read it again ({exc})"},
            status_code=409,
        )

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = []
        for err in exc.errors():
            item = {k: v for k, v in err.items() if k in ("loc", "msg", "type")}
            errors.append(item)
        return JSONResponse({"detail": errors}, status_code=422)


def create_app(settings: Settings, *, runtime: Runtime | None = None) -> FastAPI:
    """Build the API app for these settings (the runtime may be shared, e.g. in tests)."""
    runtime = runtime or build_runtime(settings)
    settings.ensure_dirs()
    app = FastAPI(
        title="dlolab",
        version="0.1.0",
        description="Weakly supervised DLO labelling and manipulation planning",
    )
    app.state.runtime = runtime
    _install_error_handlers(app)

    from backend.routes import (
        auth,
        health,
        jobs,
        labeling,
        planning,
        projects,
        recordings,
        scene,
        segmenters,
        users,
        viewer,
    )

    routers: list[Any] = [
        health.router,
        auth.router,
        users.router,
        projects.router,
        jobs.router,
        labeling.router,
        recordings.router,
        planning.router,
        segmenters.router,
        scene.router,
        viewer.router,
    ]
    for router in routers:
        app.include_router(router, prefix=API_PREFIX)
    if FRONTEND_DIR.is_dir():
        app.mount("/", StaticFiles(directory=FRONTEND_DIR, html=True), name="frontend")
    # inside BodyLimit (added last, so outermost), which caps what RejectNul reads
    app.add_middleware(RejectNul)
    app.add_middleware(
        BodyLimit,
        max_upload_bytes=settings.max_upload_bytes,
        max_json_bytes=settings.max_json_bytes,
    )
    return app
