"""FastAPI dependencies: the runtime, a database session per request, and the caller."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Query, Request
from sqlalchemy.orm import Session

from backend.auth import Principal, authenticate
from backend.errors import Forbidden, Unauthorized
from backend.runtime import Runtime
from backend.settings import Settings


def get_runtime(request: Request) -> Runtime:
    """The process runtime built by create_app."""
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def get_settings(runtime: RuntimeDep) -> Settings:
    """The process settings."""
    return runtime.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


def get_session(runtime: RuntimeDep) -> Iterator[Session]:
    """A session for one request; services commit their own unit of work."""
    session = runtime.session_factory()
    try:
        yield session
    finally:
        session.rollback()
        session.close()


SessionDep = Annotated[Session, Depends(get_session)]


def get_principal(request: Request, session: SessionDep, settings: SettingsDep) -> Principal:
    """The caller from `Authorization: Bearer <token>`; 401 when missing or unknown."""
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise Unauthorized("missing bearer token (Authorization: Bearer <token>)")
    principal = authenticate(session, token.strip(), admin_token=settings.admin_token)
    if principal is None:
        raise Unauthorized("invalid token")
    session.commit()
    return principal


PrincipalDep = Annotated[Principal, Depends(get_principal)]


def require_admin(principal: PrincipalDep) -> Principal:
    """Only admins pass."""
    if not principal.is_admin:
        raise Forbidden("admin role required")
    return principal


AdminDep = Annotated[Principal, Depends(require_admin)]


def require_writer(principal: PrincipalDep) -> Principal:
    """Admins and annotators pass; viewers never write."""
    if principal.role == "viewer":
        raise Forbidden("viewers cannot change anything")
    return principal


WriterDep = Annotated[Principal, Depends(require_writer)]


class Paging:
    """?offset=&limit= for every list route."""

    def __init__(
        self,
        offset: Annotated[int, Query(ge=0, le=10**9)] = 0,  # (a database's integers end)
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    ) -> None:
        self.offset = offset
        self.limit = limit


PagingDep = Annotated[Paging, Depends()]
