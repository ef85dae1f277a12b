"""Users and their API tokens (docs/ACCESS.md)."""

from __future__ import annotations

from typing import Annotated, cast

from fastapi import APIRouter, Body, Request, status
from sqlalchemy.orm import Session

from backend.auth import Principal
from backend.deps import AdminDep, PagingDep, PrincipalDep, SessionDep, SettingsDep, begin_sign_in
from backend.schemas import IdPath, Me, Page, Role, UserCreate, UserCreated, UserPublic
from backend.schemas_tokens import (
    PasswordChange,
    PasswordSet,
    TokenCreate,
    TokenIssued,
    TokenPublic,
)
from backend.services import users as svc

router = APIRouter(tags=["users"])

OptionalTokenBody = Annotated[TokenCreate | None, Body()]


@router.post("/users", status_code=status.HTTP_201_CREATED, response_model=UserCreated)
def create_user(body: UserCreate, session: SessionDep, _: AdminDep) -> UserCreated:
    """Create a user, optionally with a password to sign in by name; the token is shown once."""
    user, token = svc.add_user(session, name=body.name, role=body.role, password=body.password)
    return UserCreated(id=user.id, name=user.name, role=cast(Role, user.role), token=token)


@router.get("/users", response_model=Page[UserPublic])
def list_users(session: SessionDep, _: AdminDep, paging: PagingDep) -> dict:
    """All users (admin), with whether each has a password."""
    return svc.list_users(session, offset=paging.offset, limit=paging.limit)


@router.get("/users/me", response_model=Me)
def me(principal: PrincipalDep) -> Me:
    """Who the token belongs to, with the role it acts with (a token's cap applied)."""
    return Me(id=principal.user_id, name=principal.name, role=cast(Role, principal.role))


# the caller's own tokens (declared before /users/{user_id}/...: "me" is no id)
@router.post("/users/me/tokens", status_code=status.HTTP_201_CREATED, response_model=TokenIssued)
def create_my_token(
    session: SessionDep, principal: PrincipalDep, body: OptionalTokenBody = None
) -> dict:
    """Another token for the caller: optional name, role cap and expiry; shown once."""
    return _issued(session, principal, svc.own_user_id(principal), body)


@router.get("/users/me/tokens", response_model=Page[TokenPublic])
def list_my_tokens(session: SessionDep, principal: PrincipalDep, paging: PagingDep) -> dict:
    """The caller's tokens, without their secrets."""
    return svc.list_tokens(
        session,
        principal,
        user_id=svc.own_user_id(principal),
        offset=paging.offset,
        limit=paging.limit,
    )


@router.delete("/users/me/tokens/{token_id}", status_code=status.HTTP_204_NO_CONTENT)
def revoke_my_token(token_id: IdPath, session: SessionDep, principal: PrincipalDep) -> None:
    """Revoke one of the caller's tokens (the one in use too)."""
    svc.revoke_token(session, principal, user_id=svc.own_user_id(principal), token_id=token_id)


@router.put("/users/me/password", status_code=status.HTTP_204_NO_CONTENT)
def change_my_password(
    body: PasswordChange,
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    principal: PrincipalDep,
) -> None:
    """Set the caller's own password: `current_password` is required once they have one (a
    wrong one is a 403, and counts as a failed sign-in for the rate limit, as a guess; other
    refusals do not)."""
    attempt = begin_sign_in(request, settings, principal.name)
    try:
        svc.change_own_password(
            session, principal, current_password=body.current_password, password=body.password
        )
    except svc.WrongPassword:
        raise
    except Exception:
        attempt.succeeded()
        raise
    attempt.succeeded()


@router.put("/users/{user_id}/password", status_code=status.HTTP_204_NO_CONTENT)
def set_password(user_id: IdPath, body: PasswordSet, session: SessionDep, admin: AdminDep) -> None:
    """Set or replace a user's password (admin only); the user's tokens stay valid."""
    svc.set_password(session, user_id=user_id, password=body.password, by=admin.name)


# any user's tokens: admins, or the user themself
@router.post(
    "/users/{user_id}/tokens", status_code=status.HTTP_201_CREATED, response_model=TokenIssued
)
def create_token(
    user_id: IdPath, session: SessionDep, principal: PrincipalDep, body: OptionalTokenBody = None
) -> dict:
    """Another token for a user (admin, or the user themself); shown once."""
    return _issued(session, principal, user_id, body)


@router.get("/users/{user_id}/tokens", response_model=Page[TokenPublic])
def list_tokens(
    user_id: IdPath, session: SessionDep, principal: PrincipalDep, paging: PagingDep
) -> dict:
    """A user's tokens without their secrets (admin, or the user themself)."""
    return svc.list_tokens(
        session, principal, user_id=user_id, offset=paging.offset, limit=paging.limit
    )


@router.delete("/users/{user_id}/tokens/{token_id}", status_code=status.HTTP_204_NO_CONTENT)
def revoke_token(
    user_id: IdPath, token_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> None:
    """Revoke one of a user's tokens (admin, or the user themself)."""
    svc.revoke_token(session, principal, user_id=user_id, token_id=token_id)


@router.delete("/users/{user_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_user(user_id: IdPath, session: SessionDep, _: AdminDep) -> None:
    """Delete a user and their tokens."""
    svc.delete_user(session, user_id=user_id)


def _issued(session: Session, principal: Principal, user_id: int, body: TokenCreate | None) -> dict:
    """The new token's row as shown, with its plain text (this once)."""
    row, token = svc.add_token(session, principal, user_id=user_id, body=body)
    return {**svc.describe_token(row), "token": token}
