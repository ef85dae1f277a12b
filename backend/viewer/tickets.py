"""Viewer tickets: a random, single-use secret valid TICKET_TTL_S that opens the 3D view
signed in on one project or session (docs/VIEWER.md). Only its sha256 is stored; it carries
the minting caller's role cap, so a viewer-capped token's ticket reads only."""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, cast
from urllib.parse import quote

from sqlalchemy import CursorResult, update
from sqlalchemy.orm import Session

from backend.auth import Principal, as_utc, get_project_for, hash_token, lower_role
from backend.errors import NotFound
from backend.orm import User, ViewerTicket, utcnow

TICKET_TTL_S = 60.0
TICKET_PREFIX = "/ticket/"


@dataclass(frozen=True)
class Ticketed:
    """What a consumed ticket signs in: who, and on which project or session."""

    principal: Principal
    project_id: int | None
    session_id: int | None


def ticket_url(public_viewer_url: str, ticket: str) -> str:
    """The view's address that connects its websocket to /ticket/<ticket> (same host)."""
    base = public_viewer_url.rstrip("/")
    ws = (
        "wss://" + base[8:]
        if base.startswith("https://")
        else "ws://" + base.removeprefix("http://")
    )
    return f"{base}/?websocket={quote(ws + TICKET_PREFIX + ticket, safe='')}"


def mint_ticket(
    session: Session,
    principal: Principal,
    *,
    project_id: int | None = None,
    session_id: int | None = None,
    ttl_s: float = TICKET_TTL_S,
) -> tuple[str, ViewerTicket]:
    """A new ticket for a project or session the caller may see (404 otherwise); returns its
    plain text (shown once) and its row. The configured admin token is no user: 404 too, as
    there is nobody to sign in."""
    from backend.services import planning

    if principal.user_id is None:
        raise NotFound("the configured admin token has no user to sign in as; use a user's token")
    if project_id is not None:
        get_project_for(session, principal, project_id)
    if session_id is not None:
        row = planning.get_session(session, principal, session_id=session_id)
        if project_id is not None and row.project_id != project_id:
            raise NotFound(f"planning session {session_id} not found in project {project_id}")
    plain = "vt_" + secrets.token_urlsafe(24)
    row_t = ViewerTicket(
        ticket_hash=hash_token(plain),
        user_id=principal.user_id,
        role=principal.role,
        project_id=project_id,
        session_id=session_id,
        expires_at=utcnow() + timedelta(seconds=ttl_s),
    )
    session.add(row_t)
    session.commit()
    return plain, row_t


def consume_ticket(session: Session, plain: str, *, now: datetime | None = None) -> Ticketed | None:
    """Use a ticket once: the principal (the user's role capped by the ticket's) and its
    project / session, or None when it is unknown, used or expired. The use is one
    conditional UPDATE, so two connections racing for a ticket get it once."""
    now = now or utcnow()
    if not plain or len(plain) > 200:
        return None
    h = hash_token(plain)
    ticket = session.query(ViewerTicket).filter(ViewerTicket.ticket_hash == h).one_or_none()
    if ticket is None or ticket.used_at is not None:
        return None
    expires = as_utc(ticket.expires_at)
    if expires is None or expires <= now:
        return None
    result = session.execute(
        update(ViewerTicket)
        .where(ViewerTicket.id == ticket.id, ViewerTicket.used_at.is_(None))
        .values(used_at=now)
    )
    taken = cast(CursorResult[Any], result).rowcount
    session.commit()
    if taken != 1:
        return None
    user = session.get(User, ticket.user_id)
    if user is None:
        return None
    principal = Principal(user_id=user.id, name=user.name, role=lower_role(user.role, ticket.role))
    return Ticketed(principal=principal, project_id=ticket.project_id, session_id=ticket.session_id)
