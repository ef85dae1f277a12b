"""Users, roles, API tokens (stored as sha256 hashes) and passwords (scrypt, backend.passwords),
and access checks for projects and for what belongs to a project or, without one, to its
creator (planning sessions)."""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import secrets
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from sqlalchemy import ColumnElement, and_, or_, select
from sqlalchemy.orm import InstrumentedAttribute, Session

from backend import passwords
from backend.errors import Forbidden, NotFound, Unauthorized
from backend.orm import ApiToken, Membership, Project, User, utcnow

ROLES = ("admin", "annotator", "viewer")
WRITE_ROLES = ("admin", "annotator")
# a token's role caps its user's: the lower of the two counts
ROLE_RANK = {"viewer": 0, "annotator": 1, "admin": 2}
# last_used_at is written only when it is older than this: a read does not queue behind writes
LAST_USED_RESOLUTION_S = 60.0
# the configured admin token off loopback: at least this long and none of the usual defaults
MIN_ADMIN_TOKEN_CHARS = 24
KNOWN_DEFAULT_TOKENS = frozenset(
    {"change-me", "changeme", "admin", "secret", "password", "token", "dlolab", "test", "default"}
)


def hash_token(token: str) -> str:
    """The stored form of a token."""
    return hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    """A fresh random API token."""
    return "dlo_" + secrets.token_urlsafe(32)


def as_utc(value: datetime | None) -> datetime | None:
    """A stored timestamp as an aware UTC datetime (SQLite hands them back naive)."""
    if value is None or value.tzinfo is not None:
        return value
    return value.replace(tzinfo=UTC)


def lower_role(a: str, b: str | None) -> str:
    """The role with fewer rights of a user's role and a token's cap (None: no cap)."""
    if b is None:
        return a
    return a if ROLE_RANK[a] <= ROLE_RANK[b] else b


@dataclass(frozen=True)
class Principal:
    """Who is calling: a user row, or the configured admin token (user_id None). `role` is the
    effective one (the user's, capped by the token's); token_id and token_expires_at name the
    token used (None for the configured admin token and for in-process callers)."""

    user_id: int | None
    name: str
    role: str
    token_id: int | None = None
    token_expires_at: datetime | None = None

    @property
    def is_admin(self) -> bool:
        """Admins see and change everything."""
        return self.role == "admin"


ADMIN_TOKEN_PRINCIPAL_NAME = "admin-token"


def authenticate(session: Session, token: str, *, admin_token: str | None) -> Principal | None:
    """The principal for a bearer token, or None when it is unknown; an expired or revoked
    token is a 401 that says so. last_used_at is refreshed at most once a minute, so that
    most requests only read."""
    if admin_token and hmac.compare_digest(token.encode(), admin_token.encode()):
        return Principal(user_id=None, name=ADMIN_TOKEN_PRINCIPAL_NAME, role="admin")
    row = session.execute(
        select(ApiToken, User).join(User).where(ApiToken.token_hash == hash_token(token))
    ).first()
    if row is None:
        return None
    api_token, user = row
    now = utcnow()
    if api_token.revoked_at is not None:
        raise Unauthorized("token revoked")
    expires_at = as_utc(api_token.expires_at)
    if expires_at is not None and expires_at <= now:
        raise Unauthorized("token expired")
    last_used = as_utc(api_token.last_used_at)
    if last_used is None or now - last_used > timedelta(seconds=LAST_USED_RESOLUTION_S):
        api_token.last_used_at = now
    return Principal(
        user_id=user.id,
        name=user.name,
        role=lower_role(user.role, api_token.role),
        token_id=api_token.id,
        token_expires_at=expires_at,
    )


def _storable(text: str) -> bool:
    """Whether a string can be compared with a stored name at all: PostgreSQL holds no NUL
    and the drivers encode no lone surrogate (such a name is no user's)."""
    if "\x00" in text:
        return False
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def principal_from_password(session: Session, name: str, password: str) -> Principal | None:
    """The principal (the user's own role, no token) whose name and password these are, or
    None. No such user, a user without a password and a wrong password all get None and cost
    the same: one scrypt verification (against DUMMY_HASH when there is nothing to check), so
    that neither the answer nor its time tells which names exist. It only reads; callers that
    face a network limit the failed attempts (the API: backend.ratelimit.LoginThrottle)."""
    user = None
    if _storable(name):
        user = session.execute(select(User).where(User.name == name)).scalar_one_or_none()
    stored = user.password_hash if user is not None else None
    matches = passwords.verify_password(password, stored or passwords.DUMMY_HASH)
    if user is None or stored is None or not matches:
        return None
    return Principal(user_id=user.id, name=user.name, role=user.role)


def create_user(
    session: Session, *, name: str, role: str, password: str | None = None
) -> tuple[User, str]:
    """Create a user with a first token (and, given one, a password: stored as its scrypt
    hash); the plain token is returned once."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}")
    password_hash = passwords.hash_password(password) if password is not None else None
    user = User(name=name, role=role, password_hash=password_hash)
    session.add(user)
    session.flush()
    _, token = issue_token(session, user_id=user.id)
    return user, token


def issue_token(
    session: Session,
    *,
    user_id: int,
    name: str = "default",
    role: str | None = None,
    expires_at: datetime | None = None,
) -> tuple[ApiToken, str]:
    """Add a token for a user (optionally capped to `role`, optionally expiring) and return
    its row and its plain text; only the hash is stored."""
    token = new_token()
    row = ApiToken(
        user_id=user_id, token_hash=hash_token(token), name=name, role=role, expires_at=expires_at
    )
    session.add(row)
    session.flush()
    return row, token


def weak_admin_token_reason(token: str | None, host: str) -> str | None:
    """Why the configured admin token is unfit for a server bound to `host`, or None: off
    loopback it must be at least MIN_ADMIN_TOKEN_CHARS long and not a known default (no token
    at all is fine: then no admin token is accepted)."""
    if token is None or _is_loopback(host):
        return None
    if token.strip().lower() in KNOWN_DEFAULT_TOKENS:
        return f"DLOLAB_ADMIN_TOKEN is a well-known default ({token!r})"
    if len(token) < MIN_ADMIN_TOKEN_CHARS:
        return (
            f"DLOLAB_ADMIN_TOKEN has {len(token)} characters; at least "
            f"{MIN_ADMIN_TOKEN_CHARS} are needed"
        )
    return None


def _is_loopback(host: str) -> bool:
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip().strip("[]")).is_loopback
    except ValueError:
        return False


def project_role(session: Session, principal: Principal, project: Project) -> str | None:
    """The caller's role in a project, or None without access."""
    if principal.is_admin:
        return "admin"
    if principal.user_id is not None and project.owner_id == principal.user_id:
        return principal.role
    if principal.user_id is None:
        return None
    member = session.get(Membership, (project.id, principal.user_id))
    if member is None:
        return None
    # A viewer account (or a viewer-capped token) never writes, whatever its membership says.
    return lower_role(principal.role, member.role)


def get_project_for(
    session: Session, principal: Principal, project_id: int, *, write: bool = False
) -> Project:
    """Load a project the caller may see (404 otherwise) and, for writes, may change (403)."""
    project = session.get(Project, project_id)
    if project is None:
        raise NotFound(f"project {project_id} not found")
    role = project_role(session, principal, project)
    if role is None:
        raise NotFound(f"project {project_id} not found")
    if write and role not in WRITE_ROLES:
        raise Forbidden(f"role {role!r} cannot change project {project_id}")
    return project


def get_project_to_manage(session: Session, principal: Principal, project_id: int) -> Project:
    """A project whose members the caller may change or which they may delete: its owner or an
    admin (404 to those who cannot see it, 403 to its other members)."""
    project = get_project_for(session, principal, project_id)
    if principal.is_admin:
        return project
    if project.owner_id != principal.user_id or principal.role not in WRITE_ROLES:
        raise Forbidden(f"only the owner of project {project_id} or an admin can do this")
    return project


def owned_or_project_role(
    session: Session, principal: Principal, *, owner_id: int | None, project_id: int | None
) -> str | None:
    """The caller's role on a thing that belongs to a project (its members', as for images:
    viewers read only) or, without a project, to its creator alone; None without access."""
    if principal.is_admin:
        return "admin"
    if project_id is not None:
        project = session.get(Project, project_id)
        return None if project is None else project_role(session, principal, project)
    if principal.user_id is not None and owner_id == principal.user_id:
        return principal.role
    return None


def owned_or_project_clause(
    principal: Principal,
    owner_col: InstrumentedAttribute[int | None],
    project_col: InstrumentedAttribute[int | None],
) -> ColumnElement[bool]:
    """The rows `owned_or_project_role` gives the (non-admin) caller a role on, as a WHERE."""
    uid = principal.user_id
    member_of = select(Membership.project_id).where(Membership.user_id == uid)
    owns = select(Project.id).where(Project.owner_id == uid)
    return or_(
        and_(project_col.is_(None), owner_col == uid),
        project_col.in_(member_of),
        project_col.in_(owns),
    )
