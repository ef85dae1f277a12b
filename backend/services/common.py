"""Helpers shared by services: pagination, and a project's rows (get, list, update, delete)."""

from __future__ import annotations

from typing import Any, TypeVar

from sqlalchemy import ColumnElement, Select, func, select
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import NotFound, Unprocessable, field_error
from backend.orm import Annotation, Camera, Image, Instance

Row = TypeVar("Row")
# The tables list_in_project pages: each has an integer id and a project_id column.
ProjectTable = type[Camera] | type[Image] | type[Instance] | type[Annotation]


def paginate(session: Session, stmt: Select[Any], *, offset: int, limit: int) -> dict[str, Any]:
    """Run a select for one page and count the whole result."""
    total = session.execute(
        select(func.count()).select_from(stmt.order_by(None).subquery())
    ).scalar_one()
    items = list(session.execute(stmt.offset(offset).limit(limit)).scalars())
    return {"items": items, "total": total, "offset": offset, "limit": limit}


def value_error(exc: ValueError, *, prefix: str = "") -> Unprocessable:
    """A pipeline ValueError ("field.path: message") as a 422 naming that field."""
    text = str(exc)
    field, sep, message = text.partition(": ")
    if not sep or " " in field:
        field, message = prefix or "body", text
    elif prefix:
        field = f"{prefix}.{field}"
    return field_error(field, message)


def get_in_project(
    session: Session,
    principal: Principal,
    model: type[Row],
    obj_id: int,
    *,
    project_id: int,
    write: bool = False,
) -> Row:
    """A row of `model` that belongs to a project the caller may see (404 otherwise)."""
    get_project_for(session, principal, project_id, write=write)
    row = session.get(model, obj_id)
    if row is None or row.project_id != project_id:  # type: ignore[attr-defined]
        label = model.__tablename__.rstrip("s")  # type: ignore[attr-defined]
        raise NotFound(f"{label} {obj_id} not found in project {project_id}")
    return row


def list_in_project(
    session: Session,
    principal: Principal,
    model: ProjectTable,
    *,
    project_id: int,
    offset: int,
    limit: int,
    where: tuple[ColumnElement[bool], ...] = (),
) -> dict[str, Any]:
    """One page of a project's rows of `model` (in id order), filtered by `where`."""
    get_project_for(session, principal, project_id)
    stmt = select(model).where(model.project_id == project_id, *where).order_by(model.id)
    return paginate(session, stmt, offset=offset, limit=limit)


def update_row(session: Session, row: Row, changes: dict[str, Any]) -> Row:
    """Set the (checked) changed columns of a row and commit."""
    for key, value in changes.items():
        setattr(row, key, value)
    session.commit()
    return row


def delete_row(session: Session, row: Any) -> None:
    """Delete a row and commit (what depends on it follows the schema's foreign keys)."""
    session.delete(row)
    session.commit()
