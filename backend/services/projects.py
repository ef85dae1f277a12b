"""Projects and their members: the pattern every project resource follows."""

from __future__ import annotations

from typing import Any

from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for, get_project_to_manage
from backend.errors import Forbidden, NotFound
from backend.orm import Image, Membership, Project, User
from backend.services.common import paginate
from backend.storage import delete_project_files


def create_project(
    session: Session,
    principal: Principal,
    *,
    name: str,
    categories: list[str],
    description: str = "",
) -> Project:
    """A new project owned by the caller (viewers cannot create)."""
    if principal.role == "viewer":
        raise Forbidden("viewers cannot create projects")
    project = Project(
        name=name, categories=categories, description=description, owner_id=principal.user_id
    )
    session.add(project)
    session.commit()
    return project


def list_projects(
    session: Session, principal: Principal, *, offset: int, limit: int
) -> dict[str, Any]:
    """The projects the caller may see."""
    stmt = select(Project).order_by(Project.id)
    if not principal.is_admin:
        member_of = select(Membership.project_id).where(Membership.user_id == principal.user_id)
        stmt = stmt.where(or_(Project.owner_id == principal.user_id, Project.id.in_(member_of)))
    return paginate(session, stmt, offset=offset, limit=limit)


def update_project(
    session: Session, principal: Principal, *, project_id: int, changes: dict[str, Any]
) -> Project:
    """Change a project's name, description or categories."""
    project = get_project_for(session, principal, project_id, write=True)
    for key, value in changes.items():
        setattr(project, key, value)
    session.commit()
    return project


def delete_project(
    session: Session, principal: Principal, *, project_id: int, images_dir: Any
) -> None:
    """Delete a project with everything in it (rows cascade; image files after commit): its
    owner or an admin only."""
    project = get_project_to_manage(session, principal, project_id)

    keys = list(
        session.execute(select(Image.storage_key).where(Image.project_id == project_id)).scalars()
    )
    session.delete(project)
    session.commit()
    delete_project_files(images_dir, keys, session=session)


def add_member(
    session: Session, principal: Principal, *, project_id: int, user_id: int, role: str
) -> Membership:
    """Give a user access to a project, or change their role in it (owner or admin)."""
    get_project_to_manage(session, principal, project_id)
    if session.get(User, user_id) is None:
        raise NotFound(f"user {user_id} not found")
    member = session.get(Membership, (project_id, user_id))
    if member is None:
        member = Membership(project_id=project_id, user_id=user_id, role=role)
        session.add(member)
    else:
        member.role = role
    session.commit()
    return member


def list_members(session: Session, principal: Principal, *, project_id: int) -> list[Membership]:
    """Members of a project."""
    get_project_for(session, principal, project_id)
    return list(
        session.execute(
            select(Membership)
            .where(Membership.project_id == project_id)
            .order_by(Membership.user_id)
        ).scalars()
    )


def remove_member(session: Session, principal: Principal, *, project_id: int, user_id: int) -> None:
    """Take a user's access away (owner or admin)."""
    get_project_to_manage(session, principal, project_id)
    member = session.get(Membership, (project_id, user_id))
    if member is None:
        raise NotFound(f"user {user_id} is not a member of project {project_id}")
    session.delete(member)
    session.commit()
