"""Jobs: submit to a project, read, list, cancel."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status

from backend.auth import get_project_for
from backend.deps import CpuWorkDep, PagingDep, PrincipalDep, RuntimeDep, SessionDep
from backend.errors import ServiceError
from backend.jobs.kinds import parse_job_params, project_job_kinds
from backend.schemas import IdPath, JobCreate, JobPublic, Page
from backend.services import jobs as svc

router = APIRouter(tags=["jobs"])


class ServiceUnavailable(ServiceError):
    status_code = 503


@router.post(
    "/projects/{project_id}/jobs", status_code=status.HTTP_202_ACCEPTED, response_model=JobPublic
)
def submit_job(
    project_id: IdPath,
    body: JobCreate,
    session: SessionDep,
    principal: CpuWorkDep,
    runtime: RuntimeDep,
) -> object:
    """Queue a job of the project (CPU-heavy: rate-limited); progress and result on
    GET /jobs/{id}."""
    get_project_for(session, principal, project_id, write=True)
    params = parse_job_params(body.model_dump(), project_job_kinds(runtime.settings))
    try:
        return svc.submit_job(
            session,
            runtime,
            kind=params["kind"],
            params=params,
            project_id=project_id,
            created_by=principal.user_id,
        )
    except svc.QueueUnavailable as exc:
        raise ServiceUnavailable(f"the job queue is unavailable: {exc}") from exc


@router.get("/projects/{project_id}/jobs", response_model=Page[JobPublic])
def list_jobs(
    project_id: IdPath,
    session: SessionDep,
    principal: PrincipalDep,
    paging: PagingDep,
    kind: Annotated[str | None, Query(max_length=50)] = None,
) -> dict:
    """Jobs of the project, newest first."""
    return svc.list_project_jobs(
        session,
        principal,
        project_id=project_id,
        offset=paging.offset,
        limit=paging.limit,
        kind=kind,
    )


@router.get("/jobs/{job_id}", response_model=JobPublic)
def get_job(job_id: IdPath, session: SessionDep, principal: PrincipalDep) -> object:
    """One job: status, progress, message, result, error."""
    return svc.get_job_for(session, principal, job_id=job_id)


@router.post("/jobs/{job_id}/cancel", response_model=JobPublic)
def cancel_job(job_id: IdPath, session: SessionDep, principal: PrincipalDep) -> object:
    """Cancel a job."""
    return svc.cancel_job(session, principal, job_id=job_id)
