"""Users and their API tokens: admins manage everyone's, a user their own.

A token may carry a role cap and an expiry. A token never mints one with more rights than it
has: not a higher role (403), and not a longer life than its own expiry (403); a token minted
by a capped or expiring token inherits that cap and expiry unless it asks for less.
"""

from __future__ import annotations

import logging
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import passwords
from backend.auth import (
    ROLE_RANK,
    Principal,
    as_utc,
    create_user,
    issue_token,
    lower_role,
    principal_from_password,
)
from backend.errors import BadRequest, Conflict, Forbidden, NotFound, field_error
from backend.orm import ApiToken, User, utcnow
from backend.schemas_tokens import TokenCreate
from backend.services.common import paginate

log = logging.getLogger("dlolab.users")


def add_user(
    session: Session, *, name: str, role: str, password: str | None = None
) -> tuple[User, str]:
    """Create a user (with a password, optionally: only its scrypt hash is stored); the token
    is returned once and only its hash is stored."""
    if password is not None and (problem := passwords.password_problem(password)) is not None:
        raise field_error("password", problem)
    if session.execute(select(User.id).where(User.name == name)).first():
        raise Conflict(f"user name {name!r} is taken")
    user, token = create_user(session, name=name, role=role, password=password)
    session.commit()
    return user, token


def describe_user(user: User) -> dict[str, Any]:
    """A user as the API lists them: never their password's hash, only whether there is one."""
    return {
        "id": user.id,
        "name": user.name,
        "role": user.role,
        "created_at": as_utc(user.created_at),
        "has_password": user.password_hash is not None,
    }


def list_users(session: Session, *, offset: int, limit: int) -> dict[str, Any]:
    """All users, oldest first."""
    page = paginate(session, select(User).order_by(User.id), offset=offset, limit=limit)
    return {**page, "items": [describe_user(u) for u in page["items"]]}


# --- passwords -----------------------------------------------------------------------------
WRONG_CREDENTIALS = "wrong user name or password"


class WrongPassword(Forbidden):
    """A wrong current password on a password change: the one failure of that route that
    counts against the sign-in rate limit (a guess), unlike a malformed or refused request."""


def login(
    session: Session, *, name: str, password: str, token_name: str, expires_in_s: int
) -> tuple[Principal, ApiToken, str] | None:
    """Sign in by name and password: a new token of the user (their own role, expiring after
    `expires_in_s`), or None for a wrong name or password alike (principal_from_password).
    A hash made with older scrypt parameters is replaced by one with the current ones."""
    principal = principal_from_password(session, name, password)
    if principal is None or principal.user_id is None:
        return None
    user = session.get(User, principal.user_id)
    if user is not None and user.password_hash and passwords.needs_rehash(user.password_hash):
        user.password_hash = passwords.hash_password(password)
    expires_at = utcnow() + timedelta(seconds=expires_in_s)
    row, token = issue_token(
        session, user_id=principal.user_id, name=token_name, expires_at=expires_at
    )
    session.commit()
    log.info("auth.login user_id=%s token_id=%s", principal.user_id, row.id)
    return principal, row, token


def set_password(session: Session, *, user_id: int, password: str, by: str) -> None:
    """Set (or replace) a user's password, as an admin or the CLI (`by` names who, for the
    log). The caller's tokens stay valid."""
    user = session.get(User, user_id)
    if user is None:
        raise NotFound(f"user {user_id} not found")
    _store_password(session, user, password, by=by)


def change_own_password(
    session: Session, principal: Principal, *, current_password: str | None, password: str
) -> None:
    """The caller sets their own password. Once they have one, `current_password` must match
    (422 when missing, 403 when wrong). A first password can only be set with a token that has
    the user's full rights and no expiry: a password signs in with the user's own role, again
    and again, so a capped or expiring token must not make one (403)."""
    user_id = own_user_id(principal)
    user = session.get(User, user_id)
    if user is None:
        raise NotFound(f"user {user_id} not found")
    if user.password_hash is not None:
        if current_password is None:
            raise field_error("current_password", "required: this user has a password")
        if not passwords.verify_password(current_password, user.password_hash):
            raise WrongPassword("the current password is wrong")
    elif principal.role != user.role or principal.token_expires_at is not None:
        raise Forbidden(
            "a token with a role cap or an expiry cannot set a first password: use a token "
            "with the user's full rights and no expiry, or ask an admin"
        )
    _store_password(session, user, password, by=f"user:{user_id}")


def _store_password(session: Session, user: User, password: str, *, by: str) -> None:
    """Store the hash of a new password that meets the policy (422 naming `password` else)."""
    problem = passwords.password_problem(password)
    if problem is not None:
        raise field_error("password", problem)
    user.password_hash = passwords.hash_password(password)
    session.commit()
    log.info("users.password_set user_id=%s by=%s", user.id, by)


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
