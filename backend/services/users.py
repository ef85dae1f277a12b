"""Users and tokens (admin only, except a user's own tokens)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.auth import Principal, create_user, issue_token
from backend.errors import Conflict, Forbidden, NotFound
from backend.orm import User


def add_user(session: Session, *, name: str, role: str) -> tuple[User, str]:
    """Create a user; the token is returned once and only its hash is stored."""
    if session.execute(select(User.id).where(User.name == name)).first():
        raise Conflict(f"user name {name!r} is taken")
    user, token = create_user(session, name=name, role=role)
    session.commit()
    return user, token


def add_token(session: Session, principal: Principal, *, user_id: int) -> str:
    """A new token for a user (admins for anyone, users for themselves)."""
    if not principal.is_admin and principal.user_id != user_id:
        raise Forbidden("only admins can create tokens for other users")
    if session.get(User, user_id) is None:
        raise NotFound(f"user {user_id} not found")
    token = issue_token(session, user_id=user_id)
    session.commit()
    return token


def delete_user(session: Session, *, user_id: int) -> None:
    """Remove a user and their tokens (their projects stay, without owner)."""
    user = session.get(User, user_id)
    if user is None:
        raise NotFound(f"user {user_id} not found")
    session.delete(user)
    session.commit()
