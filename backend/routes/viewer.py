"""The 3D view's sign-in tickets (docs/VIEWER.md): a short-lived, single-use link that opens
the view already signed in, never carrying the token itself."""

from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter, status
from pydantic import BaseModel, ConfigDict, Field

from backend.auth import as_utc
from backend.deps import PrincipalDep, SessionDep, SettingsDep
from backend.schemas import Id
from backend.viewer.tickets import TICKET_TTL_S, mint_ticket, ticket_url

router = APIRouter(tags=["viewer"])


class ViewerTicketCreate(BaseModel):
    """What the link opens: a project, a planning session, or (neither) the view signed in."""

    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"project_id": 1}, {}]}
    )
    project_id: Id | None = None
    session_id: Id | None = None


class ViewerTicketPublic(BaseModel):
    """The link (shown once) and when its ticket expires."""

    url: str = Field(description="opens the 3D view signed in; single use")
    expires_at: datetime
    ttl_s: float = TICKET_TTL_S


@router.post(
    "/viewer/tickets",
    status_code=status.HTTP_201_CREATED,
    response_model=ViewerTicketPublic,
)
def create_viewer_ticket(
    session: SessionDep,
    principal: PrincipalDep,
    settings: SettingsDep,
    body: ViewerTicketCreate | None = None,
) -> object:
    """A single-use link to the 3D view, signed in as the caller (with the caller's role cap)
    on that project or session; 404 for one the caller may not see."""
    body = body or ViewerTicketCreate()
    plain, row = mint_ticket(
        session, principal, project_id=body.project_id, session_id=body.session_id
    )
    return ViewerTicketPublic(
        url=ticket_url(settings.public_viewer_url, plain),
        expires_at=as_utc(row.expires_at) or row.expires_at,
    )
