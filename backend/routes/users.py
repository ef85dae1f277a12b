"""Users and tokens."""

from __future__ import annotations

from typing import cast

from fastapi import APIRouter, status
from sqlalchemy import select

from backend.deps import AdminDep, PagingDep, PrincipalDep, SessionDep
from backend.orm import User
from backend.schemas import Me, Page, Role, TokenCreated, UserCreate, UserCreated, UserPublic
from backend.services import users as svc
from backend.services.common import paginate

router = APIRouter(tags=["users"])


@router.post("/users", status_code=status.HTTP_201_CREATED, response_model=UserCreated)
def create_user(body: UserCreate, session: SessionDep, _: AdminDep) -> UserCreated:
    """Create a user; the token is shown once."""
    user, token = svc.add_user(session, name=body.name, role=body.role)
    return UserCreated(id=user.id, name=user.name, role=cast(Role, user.role), token=token)


@router.get("/users", response_model=Page[UserPublic])
def list_users(session: SessionDep, _: AdminDep, paging: PagingDep) -> dict:
    """All users (admin)."""
    return paginate(
        session, select(User).order_by(User.id), offset=paging.offset, limit=paging.limit
    )


@router.get("/users/me", response_model=Me)
def me(principal: PrincipalDep) -> Me:
    """Who the token belongs to."""
    return Me(id=principal.user_id, name=principal.name, role=cast(Role, principal.role))


@router.post(
    "/users/{user_id}/tokens", status_code=status.HTTP_201_CREATED, response_model=TokenCreated
)
def create_token(user_id: int, session: SessionDep, principal: PrincipalDep) -> TokenCreated:
    """Another token for a user."""
    return TokenCreated(user_id=user_id, token=svc.add_token(session, principal, user_id=user_id))


@router.delete("/users/{user_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_user(user_id: int, session: SessionDep, _: AdminDep) -> None:
    """Delete a user and their tokens."""
    svc.delete_user(session, user_id=user_id)
