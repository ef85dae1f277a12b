"""Domain errors that services raise and the app turns into {"detail": ...} 4xx answers."""

from __future__ import annotations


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
