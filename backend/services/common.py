"""Helpers shared by services: pagination."""

from __future__ import annotations

from typing import Any

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session


def paginate(session: Session, stmt: Select[Any], *, offset: int, limit: int) -> dict[str, Any]:
    """Run a select for one page and count the whole result."""
    total = session.execute(
        select(func.count()).select_from(stmt.order_by(None).subquery())
    ).scalar_one()
    items = list(session.execute(stmt.offset(offset).limit(limit)).scalars())
    return {"items": items, "total": total, "offset": offset, "limit": limit}
