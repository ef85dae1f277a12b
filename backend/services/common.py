"""Helpers shared by services: pagination, a project's rows (get, list, update, delete), and
their versions (optimistic locking: If-Match, 409 when stale; docs/CONCURRENCY.md)."""

from __future__ import annotations

from typing import Any, TypeVar

from sqlalchemy import ColumnElement, Select, delete, func, select, update
from sqlalchemy.orm import Session
from sqlalchemy.orm.exc import StaleDataError

from backend.auth import Principal, get_project_for
from backend.errors import Conflict, NotFound, Unprocessable, field_error
from backend.orm import Annotation, Camera, Image, Instance, Recording
from backend.schemas import MAX_ID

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


def checked_recording(
    session: Session, project_id: int, recording_id: Any, field: str
) -> int | None:
    """`recording_id` when it is one of this project's recordings (None: the default one);
    422 naming `field` otherwise (a zip's poses.json is JSON as sent: the type is checked)."""
    if recording_id is None:
        return None
    if (
        isinstance(recording_id, bool)
        or not isinstance(recording_id, int)
        or not 1 <= recording_id <= MAX_ID
    ):
        raise field_error(field, "expected a recording id: an integer in 1 .. 2^63-1")
    row = session.get(Recording, recording_id)
    if row is None or row.project_id != project_id:
        raise field_error(field, f"recording {recording_id} is not a recording of this project")
    return recording_id


def recording_filter(
    model: type[Image] | type[Instance], recording_id: int | None
) -> tuple[ColumnElement[bool], ...]:
    """The WHERE of a list filtered by `?recording_id=`: None no filter, 0 the project's
    default recording (rows without one), else that recording's rows."""
    if recording_id is None:
        return ()
    if recording_id == 0:
        return (model.recording_id.is_(None),)
    return (model.recording_id == recording_id,)


MAX_VERSION = 2**63 - 1


def _label(row: Any) -> str:
    """What a row is called in a detail: "annotation 5"."""
    return f"{type(row).__tablename__.rstrip('s')} {row.id}"


def expected_version(if_match: str | None, body_version: int | None) -> int | None:
    """The version a write expects: the If-Match header's (`3`, `"3"`, `W/"3"`; `*`: any) or
    the body's `version`; None when neither is given (the write applies to whatever is
    current). 422 when the header is not a version or disagrees with the body's."""
    header: int | None = None
    text = (if_match or "").strip()
    if text and text != "*":
        tag = text.removeprefix("W/").strip().strip('"')
        if not tag.isdigit() or not 1 <= int(tag) <= MAX_VERSION:
            raise Unprocessable(
                [
                    {
                        "loc": ["header", "if-match"],
                        "msg": f"expected a row version (an integer from 1, as the ETag "
                        f"gives it), got {text[:40]!r}",
                        "type": "value_error",
                    }
                ]
            )
        header = int(tag)
    if header is not None and body_version is not None and header != body_version:
        raise field_error("version", f"is {body_version} but If-Match names {header}")
    return header if header is not None else body_version


def etag(version: int) -> str:
    """The ETag header of a row version (a strong tag: the version is the row's state)."""
    return f'"{version}"'


def check_version(row: Any, expected: int | None) -> None:
    """409 naming the current version when the caller expected another one."""
    if expected is not None and row.version != expected:
        raise Conflict(
            f"{_label(row)} is at version {row.version}, not {expected}: it changed since it "
            f"was read; read it again and repeat the change on version {row.version}"
        )


def _stale(session: Session, row: Any, row_id: int) -> NotFound | Conflict:
    """After a StaleDataError (rolled back): 409 naming the version that won, or 404 when
    another request deleted the row."""
    model = type(row)
    current = session.execute(select(model.version).where(model.id == row_id)).scalar()
    label = f"{model.__tablename__.rstrip('s')} {row_id}"
    if current is None:
        return NotFound(f"{label} was deleted by another request")
    return Conflict(
        f"{label} changed while this request wrote it (now version {current}): read it "
        f"again and repeat the change on version {current}"
    )


def commit_versioned(session: Session, row: Any) -> None:
    """Commit a change to a versioned row: a concurrent writer that committed first makes the
    ORM's version check fail (StaleDataError), which is a 409 (or a 404), never a lost update."""
    row_id = row.id
    try:
        session.commit()
    except StaleDataError as exc:
        session.rollback()
        raise _stale(session, row, row_id) from exc


def lock_row(session: Session, model: Any, row_id: int) -> None:
    """Hold a row against other writers until this transaction ends, so that a read-then-write
    (the next index of a session's steps, the one person's mask of a DLO) is not raced. On
    PostgreSQL a row lock (SELECT ... FOR UPDATE; other rows stay free); SQLite has no row
    locks, so a no-op write takes its database write lock (other writers wait, up to the busy
    timeout; readers do not). Keep what runs under it short."""
    if session.get_bind().dialect.name == "sqlite":
        table = model.__table__
        session.execute(update(table).where(table.c.id == row_id).values(id=table.c.id))
    else:
        session.execute(select(model.id).where(model.id == row_id).with_for_update())


def update_row(
    session: Session, row: Row, changes: dict[str, Any], *, expected: int | None = None
) -> Row:
    """Set the (checked) changed columns of a row and commit; with `expected`, only when the
    row is still at that version (409 otherwise). Versioned rows (a `version` column) also
    get 409 when another request changed them between this one's read and write."""
    if hasattr(row, "version"):
        check_version(row, expected)
    for key, value in changes.items():
        setattr(row, key, value)
    if hasattr(row, "version"):
        commit_versioned(session, row)
    else:
        session.commit()
    return row


def delete_row(session: Session, row: Any) -> None:
    """Delete a row and commit (what depends on it follows the schema's foreign keys). A
    versioned row changed meanwhile by another request is deleted all the same (a delete
    names no version); one deleted meanwhile is a 404."""
    model, row_id = type(row), row.id
    session.delete(row)
    try:
        session.commit()
    except StaleDataError:
        session.rollback()
        gone = session.execute(delete(model).where(model.id == row_id))
        session.commit()
        if not getattr(gone, "rowcount", 0):
            raise NotFound(
                f"{model.__tablename__.rstrip('s')} {row_id} was deleted by another request"
            ) from None
