"""Projects: create, list (paginated), get, update, delete; members."""

from __future__ import annotations

from fastapi import APIRouter, status

from backend.auth import get_project_for
from backend.deps import PagingDep, PrincipalDep, SessionDep, SettingsDep
from backend.schemas import (
    IdPath,
    MemberCreate,
    MemberPublic,
    Page,
    ProjectCreate,
    ProjectPublic,
    ProjectUpdate,
)
from backend.services import projects as svc

router = APIRouter(tags=["projects"])


@router.post("/projects", status_code=status.HTTP_201_CREATED, response_model=ProjectPublic)
def create_project(body: ProjectCreate, session: SessionDep, principal: PrincipalDep) -> object:
    """A new project owned by the caller."""
    return svc.create_project(
        session, principal, name=body.name, categories=body.categories, description=body.description
    )


@router.get("/projects", response_model=Page[ProjectPublic])
def list_projects(session: SessionDep, principal: PrincipalDep, paging: PagingDep) -> dict:
    """The projects the caller may see."""
    return svc.list_projects(session, principal, offset=paging.offset, limit=paging.limit)


@router.get("/projects/{project_id}", response_model=ProjectPublic)
def get_project(project_id: IdPath, session: SessionDep, principal: PrincipalDep) -> object:
    """One project."""
    return get_project_for(session, principal, project_id)


@router.patch("/projects/{project_id}", response_model=ProjectPublic)
def update_project(
    project_id: IdPath, body: ProjectUpdate, session: SessionDep, principal: PrincipalDep
) -> object:
    """Change name, description or categories."""
    return svc.update_project(
        session,
        principal,
        project_id=project_id,
        changes=body.model_dump(exclude_unset=True, exclude_none=True),
    )


@router.delete("/projects/{project_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_project(
    project_id: IdPath, session: SessionDep, principal: PrincipalDep, settings: SettingsDep
) -> None:
    """Delete a project and everything in it."""
    svc.delete_project(session, principal, project_id=project_id, images_dir=settings.images_dir)


@router.post(
    "/projects/{project_id}/members",
    status_code=status.HTTP_201_CREATED,
    response_model=MemberPublic,
)
def add_member(
    project_id: IdPath, body: MemberCreate, session: SessionDep, principal: PrincipalDep
) -> object:
    """Give a user access to the project."""
    return svc.add_member(
        session, principal, project_id=project_id, user_id=body.user_id, role=body.role
    )


@router.get("/projects/{project_id}/members", response_model=list[MemberPublic])
def list_members(project_id: IdPath, session: SessionDep, principal: PrincipalDep) -> object:
    """Members of the project."""
    return svc.list_members(session, principal, project_id=project_id)


@router.delete("/projects/{project_id}/members/{user_id}", status_code=status.HTTP_204_NO_CONTENT)
def remove_member(
    project_id: IdPath, user_id: IdPath, session: SessionDep, principal: PrincipalDep
) -> None:
    """Take a user's access away."""
    svc.remove_member(session, principal, project_id=project_id, user_id=user_id)
