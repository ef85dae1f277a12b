"""Users, roles and API tokens (stored as sha256 hashes), and access checks for projects."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.errors import Forbidden, NotFound
from backend.orm import ApiToken, Membership, Project, User, utcnow

ROLES = ("admin", "annotator", "viewer")
WRITE_ROLES = ("admin", "annotator")


def hash_token(token: str) -> str:
    """The stored form of a token."""
    return hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    """A fresh random API token."""
    return "dlo_" + secrets.token_urlsafe(32)


@dataclass(frozen=True)
class Principal:
    """Who is calling: a user row, or the configured admin token (user_id None)."""

    user_id: int | None
    name: str
    role: str

    @property
    def is_admin(self) -> bool:
        """Admins see and change everything."""
        return self.role == "admin"


ADMIN_TOKEN_PRINCIPAL_NAME = "admin-token"


def authenticate(session: Session, token: str, *, admin_token: str | None) -> Principal | None:
    """The principal for a bearer token, or None when it is unknown."""
    if admin_token and hmac.compare_digest(token.encode(), admin_token.encode()):
        return Principal(user_id=None, name=ADMIN_TOKEN_PRINCIPAL_NAME, role="admin")
    row = session.execute(
        select(ApiToken, User).join(User).where(ApiToken.token_hash == hash_token(token))
    ).first()
    if row is None:
        return None
    api_token, user = row
    api_token.last_used_at = utcnow()
    return Principal(user_id=user.id, name=user.name, role=user.role)


def create_user(session: Session, *, name: str, role: str) -> tuple[User, str]:
    """Create a user with a first token; the plain token is returned once."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}")
    user = User(name=name, role=role)
    session.add(user)
    session.flush()
    token = issue_token(session, user_id=user.id)
    return user, token


def issue_token(session: Session, *, user_id: int, name: str = "default") -> str:
    """Add a token for a user and return its plain text."""
    token = new_token()
    session.add(ApiToken(user_id=user_id, token_hash=hash_token(token), name=name))
    session.flush()
    return token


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
    # A viewer account never writes, whatever its membership says.
    return "viewer" if principal.role == "viewer" else member.role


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
