"""Jobs: create (row first, then the queue message), read, list, cancel."""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import Conflict, NotFound, field_error
from backend.orm import Image, Job, utcnow
from backend.runtime_core import Runtime
from backend.services.common import paginate

log = logging.getLogger("dlolab.jobs")


class QueueUnavailable(Exception):
    """The queue did not take the message (the job row is marked failed)."""


def _check_images(session: Session, project_id: int | None, image_ids: Any) -> None:
    """image_ids of a project job must all be images of that project (a 422 naming them)."""
    if not image_ids:
        return
    found = set(
        session.execute(
            select(Image.id).where(Image.project_id == project_id, Image.id.in_(set(image_ids)))
        ).scalars()
    )
    missing = sorted(set(image_ids) - found)
    if missing:
        shown = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
        raise field_error("image_ids", f"not images of project {project_id}: {shown}")


def submit_job(
    session: Session,
    runtime: Runtime,
    *,
    kind: str,
    params: dict[str, Any],
    project_id: int | None,
    created_by: int | None,
) -> Job:
    """Write the job row, commit, then enqueue its id; a lost enqueue fails the row visibly."""
    _check_images(session, project_id, params.get("image_ids"))
    if kind in ("train-segmenter", "label"):  # (usable masks; the label job's segmenter)
        from backend.services.segmenters import check_segmenter_job

        params = check_segmenter_job(session, project_id, params)
    job = Job(
        kind=kind,
        params=params,
        project_id=project_id,
        created_by=created_by,
        status="queued",
        max_attempts=runtime.settings.job_max_attempts,
    )
    session.add(job)
    session.commit()
    try:
        runtime.enqueue(job.id)
    except Exception as exc:  # noqa: BLE001 - any broker failure
        log.exception("job.enqueue_failed job_id=%s", job.id)
        job.status = "failed"
        job.error = f"queue unavailable: {exc}"
        job.finished_at = utcnow()
        session.commit()
        raise QueueUnavailable(str(exc)) from exc
    return job


def get_job_for(session: Session, principal: Principal, *, job_id: int, write: bool = False) -> Job:
    """A job the caller may see: through its project, or their own project-less job."""
    job = session.get(Job, job_id)
    if job is None:
        raise NotFound(f"job {job_id} not found")
    if job.project_id is not None:
        get_project_for(session, principal, job.project_id, write=write)
    elif not principal.is_admin and job.created_by != principal.user_id:
        raise NotFound(f"job {job_id} not found")
    return job


def list_project_jobs(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    offset: int,
    limit: int,
    kind: str | None = None,
) -> dict[str, Any]:
    """Jobs of a project, newest first (a label job's chunks are not listed: GET /jobs/{id}
    of the job shows their progress)."""
    get_project_for(session, principal, project_id)
    stmt = (
        select(Job)
        .where(Job.project_id == project_id, Job.parent_id.is_(None))
        .order_by(Job.id.desc())
    )
    if kind:
        stmt = stmt.where(Job.kind == kind)
    return paginate(session, stmt, offset=offset, limit=limit)


def cancel_job(session: Session, principal: Principal, *, job_id: int) -> Job:
    """Cancel a queued job at once; a running one stops at its next progress report. Its
    chunks (a label job's) are cancelled with it."""
    job = get_job_for(session, principal, job_id=job_id, write=True)
    if job.status in ("succeeded", "failed", "cancelled"):
        raise Conflict(f"job {job_id} already {job.status}")
    chunks = select(Job.id).where(Job.parent_id == job_id)
    for target in (Job.id == job_id, Job.id.in_(chunks)):
        session.execute(
            update(Job)
            .where(target, Job.status.in_(("queued", "running")))
            .values(cancel_requested=True)
        )
        session.execute(
            update(Job)
            .where(target, Job.status == "queued")
            .values(status="cancelled", finished_at=utcnow(), message="cancelled before start")
        )
    session.commit()
    session.refresh(job)
    return job
