"""Users and their API tokens: admins manage everyone's, a user their own.

A token may carry a role cap and an expiry. A token never mints one with more rights than it
has: not a higher role (403), and not a longer life than its own expiry (403); a token minted
by a capped or expiring token inherits that cap and expiry unless it asks for less.
"""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.auth import ROLE_RANK, Principal, as_utc, create_user, issue_token, lower_role
from backend.errors import BadRequest, Conflict, Forbidden, NotFound, field_error
from backend.orm import ApiToken, User, utcnow
from backend.schemas_tokens import TokenCreate
from backend.services.common import paginate


def add_user(session: Session, *, name: str, role: str) -> tuple[User, str]:
    """Create a user; the token is returned once and only its hash is stored."""
    if session.execute(select(User.id).where(User.name == name)).first():
        raise Conflict(f"user name {name!r} is taken")
    user, token = create_user(session, name=name, role=role)
    session.commit()
    return user, token


def own_user_id(principal: Principal) -> int:
    """The caller's user id for the /users/me routes (the configured admin token has none)."""
    if principal.user_id is None:
        raise BadRequest(
            "the configured admin token (DLOLAB_ADMIN_TOKEN) is no user and has no tokens: "
            "use /users/{user_id}/tokens"
        )
    return principal.user_id


def _user_for(session: Session, principal: Principal, user_id: int) -> User:
    """A user whose tokens the caller may manage: themself, or anyone for an admin."""
    if not principal.is_admin and principal.user_id != user_id:
        raise Forbidden("only admins can manage other users' tokens")
    user = session.get(User, user_id)
    if user is None:
        raise NotFound(f"user {user_id} not found")
    return user


def _new_role(principal: Principal, user: User, asked: str | None) -> str | None:
    """The new token's role cap: at most the caller's rights (403) and the user's role (422);
    by default the caller's own cap when it mints for itself."""
    if asked is not None and ROLE_RANK[asked] > ROLE_RANK[principal.role]:
        raise Forbidden(f"a token with role {principal.role!r} cannot mint a {asked!r} token")
    if asked is not None and ROLE_RANK[asked] > ROLE_RANK[user.role]:
        raise field_error("role", f"at most the user's role {user.role!r}")
    if asked is None and principal.user_id == user.id:
        capped = lower_role(user.role, principal.role)
        return None if capped == user.role else capped
    return asked


def _new_expiry(principal: Principal, body: TokenCreate) -> datetime | None:
    """When the new token expires: as asked (in the future), never after the caller's token;
    by default when the caller's token does."""
    now = utcnow()
    if body.expires_in_s is not None:
        expires_at: datetime | None = now + timedelta(seconds=body.expires_in_s)
    else:
        expires_at = as_utc(body.expires_at)
        if expires_at is not None and expires_at <= now:
            raise field_error("expires_at", "must be in the future")
    limit = principal.token_expires_at
    if limit is not None:
        if expires_at is None:
            return limit
        if expires_at > limit:
            raise Forbidden(
                f"a token that expires at {limit.isoformat()} cannot mint one that outlives it"
            )
    return expires_at


def add_token(
    session: Session, principal: Principal, *, user_id: int, body: TokenCreate | None = None
) -> tuple[ApiToken, str]:
    """A new token for a user (admins for anyone, users for themselves); the plain token is
    returned once."""
    body = body or TokenCreate()
    user = _user_for(session, principal, user_id)
    role = _new_role(principal, user, body.role)
    expires_at = _new_expiry(principal, body)
    row, token = issue_token(
        session, user_id=user.id, name=body.name, role=role, expires_at=expires_at
    )
    session.commit()
    return row, token


def describe_token(row: ApiToken) -> dict[str, Any]:
    """A token as the API shows it: never its secret or hash."""
    return {
        "id": row.id,
        "user_id": row.user_id,
        "name": row.name,
        "role": row.role,
        "created_at": as_utc(row.created_at),
        "last_used_at": as_utc(row.last_used_at),
        "expires_at": as_utc(row.expires_at),
        "revoked": row.revoked_at is not None,
        "revoked_at": as_utc(row.revoked_at),
    }


def list_tokens(
    session: Session, principal: Principal, *, user_id: int, offset: int, limit: int
) -> dict[str, Any]:
    """A user's tokens, oldest first, without their secrets."""
    _user_for(session, principal, user_id)
    stmt = select(ApiToken).where(ApiToken.user_id == user_id).order_by(ApiToken.id)
    page = paginate(session, stmt, offset=offset, limit=limit)
    return {**page, "items": [describe_token(t) for t in page["items"]]}


def revoke_token(session: Session, principal: Principal, *, user_id: int, token_id: int) -> None:
    """Revoke one of a user's tokens: it authenticates no one from now on (401 "token revoked").
    Revoking a revoked token changes nothing."""
    _user_for(session, principal, user_id)
    row = session.get(ApiToken, token_id)
    if row is None or row.user_id != user_id:
        raise NotFound(f"token {token_id} of user {user_id} not found")
    if row.revoked_at is None:
        row.revoked_at = utcnow()
        session.commit()


def delete_user(session: Session, *, user_id: int) -> None:
    """Remove a user and their tokens (their projects stay, without owner)."""
    user = session.get(User, user_id)
    if user is None:
        raise NotFound(f"user {user_id} not found")
    session.delete(user)
    session.commit()
