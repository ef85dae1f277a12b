"""Running one job in a worker: claim, heartbeat, progress, cancel, result; and the reaper."""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from datetime import timedelta
from typing import TYPE_CHECKING, Any, cast

from sqlalchemy import CursorResult, Update, select, update
from sqlalchemy.orm import Session

from backend.jobs.context import JobCancelled, JobContext
from backend.jobs.registry import HANDLERS
from backend.orm import Job, utcnow

if TYPE_CHECKING:
    from backend.runtime_core import Runtime

__all__ = ["HANDLERS", "JobContext", "execute_job", "reap_stale_jobs", "run_here"]

log = logging.getLogger("dlolab.jobs")


def _updated_rows(s: Session, stmt: Update) -> int:
    """Run an UPDATE; the number of rows it matched (SQLAlchemy types `execute` as a plain
    Result, though an UPDATE's is a CursorResult, which has rowcount)."""
    return cast(CursorResult[Any], s.execute(stmt)).rowcount


def worker_id() -> str:
    """host:pid of this process."""
    return f"{socket.gethostname()}:{os.getpid()}"


# a job's progress is written at most this often (each write is a commit: ~3 ms on SQLite,
# 36 of them were 5 % of a label job); a cancellation is checked at every call
PROGRESS_INTERVAL_S = 0.25


def _heartbeat(runtime: Runtime, job_id: int, stop: threading.Event) -> None:
    while not stop.wait(runtime.settings.job_heartbeat_s):
        try:
            with runtime.session_factory.begin() as s:
                s.execute(
                    update(Job)
                    .where(Job.id == job_id, Job.status == "running")
                    .values(heartbeat_at=utcnow())
                )
        except Exception:  # noqa: BLE001 - a missed beat is retried next period
            log.exception("job.heartbeat_failed job_id=%s", job_id)


def _finish(runtime: Runtime, job_id: int, **values: Any) -> None:
    with runtime.session_factory.begin() as s:
        s.execute(
            update(Job)
            .where(Job.id == job_id, Job.status == "running")
            .values(finished_at=utcnow(), **values)
        )


def execute_job(runtime: Runtime, job_id: int) -> None:
    """Claim the job (only a queued one), run its handler (from the registry's HANDLERS), and
    record how it ended."""
    with runtime.session_factory.begin() as s:
        claimed = _updated_rows(
            s,
            update(Job)
            .where(Job.id == job_id, Job.status == "queued", Job.cancel_requested.is_(False))
            .values(
                status="running",
                attempts=Job.attempts + 1,
                started_at=utcnow(),
                heartbeat_at=utcnow(),
                worker=worker_id(),
            ),
        )
        job = s.get(Job, job_id)
        if not claimed or job is None:
            log.info("job.skip job_id=%s (not queued)", job_id)
            return
        ctx = JobContext(
            runtime=runtime,
            job_id=job.id,
            kind=job.kind,
            project_id=job.project_id,
            params=dict(job.params or {}),
            attempt=job.attempts,
            progress_interval_s=PROGRESS_INTERVAL_S,
        )
    handler = HANDLERS.get(ctx.kind)
    if handler is None:
        _finish(runtime, job_id, status="failed", error=f"unknown job kind {ctx.kind!r}")
        return
    stop = threading.Event()
    beat = threading.Thread(target=_heartbeat, args=(runtime, job_id, stop), daemon=True)
    beat.start()
    t0 = time.perf_counter()
    log.info("job.started job_id=%s kind=%s attempt=%s", job_id, ctx.kind, ctx.attempt)
    try:
        result = handler(ctx)
    except JobCancelled:
        _finish(runtime, job_id, status="cancelled", message="cancelled")
        log.info("job.cancelled job_id=%s", job_id)
    except Exception as exc:  # noqa: BLE001 - any handler failure is the job's failure
        log.exception("job.failed job_id=%s", job_id)
        _finish(runtime, job_id, status="failed", error=f"{type(exc).__name__}: {exc}")
    else:
        _finish(runtime, job_id, status="succeeded", progress=1.0, result=result or {})
        log.info("job.finished job_id=%s seconds=%.2f", job_id, time.perf_counter() - t0)
    finally:
        stop.set()


def run_here(runtime: Runtime, project_id: int, params: dict[str, Any]) -> Job:
    """Create a job from `params` (its "kind" included) and run it in this process, now (the
    bench, tests); returns the finished row (detached)."""
    with runtime.session_factory.begin() as s:
        job = Job(kind=params["kind"], project_id=project_id, status="queued", params=params)
        s.add(job)
        s.flush()
        job_id = job.id
    execute_job(runtime, job_id)
    with runtime.session_factory() as s:
        return s.get_one(Job, job_id)


def reap_stale_jobs(runtime: Runtime) -> list[int]:
    """Re-queue (bounded) or fail running jobs whose worker stopped beating; returns their ids."""
    stale_before = utcnow() - timedelta(seconds=runtime.settings.job_stale_s)
    requeued: list[int] = []
    with runtime.session_factory.begin() as s:
        rows = s.execute(
            select(Job.id, Job.attempts, Job.max_attempts, Job.worker, Job.cancel_requested).where(
                Job.status == "running", Job.heartbeat_at < stale_before
            )
        ).all()
        for job_id, attempts, max_attempts, worker, cancel in rows:
            base = (Job.id == job_id, Job.status == "running", Job.heartbeat_at < stale_before)
            lost = f"worker {worker} stopped (no heartbeat for {runtime.settings.job_stale_s:g} s)"
            if cancel:
                s.execute(update(Job).where(*base).values(status="cancelled", finished_at=utcnow()))
            elif attempts < max_attempts:
                n = _updated_rows(
                    s,
                    update(Job)
                    .where(*base)
                    .values(status="queued", message=f"retrying: {lost}", heartbeat_at=None),
                )
                if n:
                    requeued.append(job_id)
            else:
                s.execute(
                    update(Job)
                    .where(*base)
                    .values(
                        status="failed",
                        finished_at=utcnow(),
                        error=f"{lost}; gave up after {attempts} attempts",
                    )
                )
        # A consumer killed after taking a message but before claiming its job loses the
        # message; resend for jobs queued that long. Duplicates are harmless: only one claim wins.
        resend_before = utcnow() - timedelta(seconds=4 * runtime.settings.job_stale_s)
        lost_messages = list(
            s.execute(
                select(Job.id).where(Job.status == "queued", Job.enqueued_at < resend_before)
            ).scalars()
        )
    for job_id in requeued:
        log.warning("job.requeued job_id=%s", job_id)
        runtime.enqueue(job_id)
    for job_id in lost_messages:
        log.warning("job.resent job_id=%s", job_id)
        runtime.enqueue(job_id)
    return requeued
