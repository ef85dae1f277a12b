"""FastAPI dependencies: the runtime, a database session per request, and the caller."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Query, Request
from sqlalchemy.orm import Session

from backend.auth import Principal, authenticate
from backend.errors import Forbidden, Unauthorized
from backend.ratelimit import LoginThrottle, RateLimiter, retry_after_header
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
    """The caller from `Authorization: Bearer <token>`; 401 when missing, unknown, expired or
    revoked. It commits only when authenticate refreshed the token's last_used_at (at most once
    a minute): other requests end their read here without a write."""
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise Unauthorized("missing bearer token (Authorization: Bearer <token>)")
    principal = authenticate(session, token.strip(), admin_token=settings.admin_token)
    if principal is None:
        raise Unauthorized("invalid token")
    if session.dirty:
        session.commit()
    else:
        session.rollback()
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

_LIMITER_ATTR = "cpu_rate_limiter"


def _cpu_limiter(request: Request, settings: Settings) -> RateLimiter:
    """The app's limiter of CPU-heavy requests (one per app, made on first use)."""
    limiter = getattr(request.app.state, _LIMITER_ATTR, None)
    if limiter is None:
        limiter = RateLimiter(settings.rate_cpu_per_min)
        # two first requests at once may both make one: the last one set is kept (harmless)
        setattr(request.app.state, _LIMITER_ATTR, limiter)
    return limiter


def require_cpu_work(request: Request, principal: PrincipalDep, settings: SettingsDep) -> Principal:
    """For routes that start CPU-heavy work (correct, estimate, best-action, datasets, jobs,
    planning sessions and experiments): viewers get 403, and each user other than an admin
    has DLOLAB_RATE_CPU_PER_MIN such requests a minute (a token bucket), then 429 with
    Retry-After. Admins (who run the service and its sweeps) are not limited."""
    if principal.role == "viewer":
        raise Forbidden("viewers cannot start CPU-heavy work")
    if principal.is_admin:
        return principal
    wait_s = _cpu_limiter(request, settings).take(principal.user_id)
    if wait_s > 0:
        retry = retry_after_header(wait_s)
        raise HTTPException(
            status_code=429,
            detail=f"rate limit of {settings.rate_cpu_per_min} CPU-heavy requests a minute "
            f"reached; retry in {retry} s",
            headers={"Retry-After": retry},
        )
    return principal


CpuWorkDep = Annotated[Principal, Depends(require_cpu_work)]

_LOGIN_THROTTLE_ATTR = "login_throttle"


def login_throttle(request: Request, settings: Settings) -> LoginThrottle:
    """The app's limiter of failed sign-ins (one per app, made on first use)."""
    throttle = getattr(request.app.state, _LOGIN_THROTTLE_ATTR, None)
    if throttle is None:
        throttle = LoginThrottle(
            per_name=settings.rate_login_name_per_min,
            per_address=settings.rate_login_address_per_min,
        )
        setattr(request.app.state, _LOGIN_THROTTLE_ATTR, throttle)
    return throttle


@dataclass(frozen=True)
class SignInAttempt:
    """One password check by a user name from a client address; it counts as failed until
    `succeeded` is called."""

    throttle: LoginThrottle
    name: str
    address: str

    def succeeded(self) -> None:
        """The password was right: the attempt does not count."""
        self.throttle.succeeded(self.name, self.address)


def begin_sign_in(request: Request, settings: Settings, name: str) -> SignInAttempt:
    """Start a password check for `name`: 429 with Retry-After when this name or this client
    address has used up its failed attempts (DLOLAB_RATE_LOGIN_NAME_PER_MIN,
    DLOLAB_RATE_LOGIN_ADDRESS_PER_MIN). The address is the connection's peer: behind a proxy,
    the proxy's (X-Forwarded-For is not trusted)."""
    address = request.client.host if request.client else "unknown"
    throttle = login_throttle(request, settings)
    wait_s = throttle.attempt(name, address)
    if wait_s > 0:
        retry = retry_after_header(wait_s)
        raise HTTPException(
            status_code=429,
            detail=f"too many failed sign-ins for this user name or address; retry in {retry} s",
            headers={"Retry-After": retry},
        )
    return SignInAttempt(throttle=throttle, name=name, address=address)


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
