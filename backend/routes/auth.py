"""Signing in by user name and password (docs/ACCESS.md#signing-in): the one route that needs
no token."""

from __future__ import annotations

import logging
from datetime import datetime
from typing import cast

from fastapi import APIRouter, Request

from backend.auth import as_utc
from backend.deps import SessionDep, SettingsDep, begin_sign_in
from backend.errors import Unauthorized
from backend.schemas import Role
from backend.schemas_tokens import LoginIssued, LoginRequest, LoginUser
from backend.services import users as svc

router = APIRouter(tags=["auth"])
log = logging.getLogger("dlolab.auth")


@router.post(
    "/auth/login",
    response_model=LoginIssued,
    responses={401: {"description": svc.WRONG_CREDENTIALS}, 429: {"description": "too many"}},
)
def login(
    body: LoginRequest, request: Request, session: SessionDep, settings: SettingsDep
) -> LoginIssued:
    """A new token for the user whose name and password these are (no Authorization header
    needed): 401 "wrong user name or password" for any wrong name or password; failed attempts
    are limited per name and per client address (429 with Retry-After)."""
    attempt = begin_sign_in(request, settings, body.name)
    issued = svc.login(
        session,
        name=body.name,
        password=body.password,
        token_name=body.token_name,
        expires_in_s=body.expires_in_s,
    )
    if issued is None:
        log.info("auth.login_failed address=%s", attempt.address)
        raise Unauthorized(svc.WRONG_CREDENTIALS)
    attempt.succeeded()
    principal, row, token = issued
    return LoginIssued(
        token=token,
        token_id=row.id,
        expires_at=cast(datetime, as_utc(row.expires_at)),
        user=LoginUser(
            id=cast(int, principal.user_id), name=principal.name, role=cast(Role, principal.role)
        ),
    )
