"""Domain errors that services raise and the app turns into {"detail": ...} 4xx answers."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from starlette.requests import Request
    from starlette.responses import Response


class ServiceError(Exception):
    """Base: a client error with an HTTP status."""

    status_code = 400

    def __init__(self, detail: object) -> None:
        super().__init__(str(detail))
        self.detail = detail


class BadRequest(ServiceError):
    status_code = 400


class Unauthorized(ServiceError):
    status_code = 401


class Forbidden(ServiceError):
    status_code = 403


class NotFound(ServiceError):
    status_code = 404


class Conflict(ServiceError):
    status_code = 409


class PayloadTooLarge(ServiceError):
    status_code = 413


class Unprocessable(ServiceError):
    status_code = 422


def field_error(field: str, message: str) -> Unprocessable:
    """A 422 naming the field, in FastAPI's own error-list shape."""
    loc = ["body", *field.split(".")]
    return Unprocessable([{"loc": loc, "msg": message, "type": "value_error"}])


def validation_failed(exc: object, *prefix: str) -> Unprocessable:
    """A pydantic ValidationError -> a 422 listing its errors, each located under body.prefix."""
    return Unprocessable(
        [
            {"loc": ["body", *prefix, *map(str, e["loc"])], "msg": e["msg"], "type": e["type"]}
            for e in exc.errors()  # type: ignore[attr-defined]
        ]
    )


# --- the database away -------------------------------------------------------------------------
# SQLite's messages of a database another writer held past the busy timeout, or one that cannot
# be opened; any other SQLite OperationalError (no such table...) is a bug, a 500
_SQLITE_AWAY = ("database is locked", "database is busy", "unable to open", "disk i/o error")
RETRY_AFTER_S = 2


def database_unavailable(exc: BaseException) -> str | None:
    """Why the database cannot answer now, where `exc` (a SQLAlchemy DBAPIError) says so: a
    connection refused, dropped or invalidated (PostgreSQL down or restarting), or SQLite
    locked past its busy timeout; None for any other database error."""
    from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError

    if not isinstance(exc, DBAPIError):
        return None
    first = (str(exc.orig) or type(exc.orig).__name__).strip().splitlines()
    reason = (first[0] if first else type(exc.orig).__name__)[:200]
    if exc.connection_invalidated:
        return reason
    if not isinstance(exc, OperationalError | InterfaceError):
        return None
    module = type(exc.orig).__module__
    if module.startswith("sqlite3"):
        return reason if any(s in reason.lower() for s in _SQLITE_AWAY) else None
    return reason


async def database_error_handler(_request: Request, exc: Exception) -> Response:
    """A database that does not answer -> 503 {"detail": "database unavailable: ..."} with
    Retry-After (the pool's pre-ping replaces dead connections once it is back: no restart);
    any other database error is re-raised (a 500, as before)."""
    from fastapi.responses import JSONResponse

    reason = database_unavailable(exc)
    if reason is None:
        raise exc
    return JSONResponse(
        {"detail": f"database unavailable: {reason}"},
        status_code=503,
        headers={"Retry-After": str(RETRY_AFTER_S)},
    )
