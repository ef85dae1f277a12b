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

from backend.jobs.context import JobCancelled, JobContext, JobLost, mark_alive, owned_by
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


def _heartbeat(ctx: JobContext, stop: threading.Event) -> None:
    """Beat every job_heartbeat_s while this attempt owns the job; once it does not (the
    reaper took it back), flag the context lost and stop: the handler's next progress call
    or fenced write raises JobLost."""
    runtime = ctx.runtime
    while not stop.wait(runtime.settings.job_heartbeat_s):
        try:
            with runtime.session_factory.begin() as s:
                alive = mark_alive(s, ctx.job_id, ctx.attempt, ctx.worker)
        except Exception:  # noqa: BLE001 - a missed beat is retried next period
            log.exception("job.heartbeat_failed job_id=%s", ctx.job_id)
            continue
        if not alive:
            ctx.lost.set()
            log.warning(
                "job.lost job_id=%s attempt=%s worker=%s (reaped as stale; its writes are dropped)",
                ctx.job_id,
                ctx.attempt,
                ctx.worker,
            )
            return


def _finish(ctx: JobContext, **values: Any) -> bool:
    """Record how the attempt ended, only where it still owns the job; a late finish (the
    job was reaped and maybe retried meanwhile) changes nothing and is logged."""
    with ctx.runtime.session_factory.begin() as s:
        n = _updated_rows(
            s,
            update(Job)
            .where(*owned_by(ctx.job_id, ctx.attempt, ctx.worker))
            .values(finished_at=utcnow(), **values),
        )
    if not n:
        log.warning(
            "job.late_finish_ignored job_id=%s attempt=%s worker=%s status=%s (the job is no "
            "longer this attempt's)",
            ctx.job_id,
            ctx.attempt,
            ctx.worker,
            values.get("status"),
        )
    return bool(n)


def _claim(runtime: Runtime, job_id: int) -> JobContext | None:
    """Move the job from queued to running as this worker's next attempt; its context, or
    None where it was not queued (a duplicate message, a cancelled job)."""
    me = worker_id()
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
                worker=me,
            ),
        )
        job = s.get(Job, job_id)
        if not claimed or job is None:
            return None
        return JobContext(
            runtime=runtime,
            job_id=job.id,
            kind=job.kind,
            project_id=job.project_id,
            params=dict(job.params or {}),
            attempt=job.attempts,
            progress_interval_s=PROGRESS_INTERVAL_S,
            worker=me,
        )


def execute_job(runtime: Runtime, job_id: int) -> None:
    """Claim the job (only a queued one), run its handler (from the registry's HANDLERS), and
    record how it ended (only while this attempt still owns the job)."""
    ctx = _claim(runtime, job_id)
    if ctx is None:
        log.info("job.skip job_id=%s (not queued)", job_id)
        return
    handler = HANDLERS.get(ctx.kind)
    if handler is None:
        _finish(ctx, status="failed", error=f"unknown job kind {ctx.kind!r}")
        return
    stop = threading.Event()
    beat = threading.Thread(target=_heartbeat, args=(ctx, stop), daemon=True)
    beat.start()
    t0 = time.perf_counter()
    log.info("job.started job_id=%s kind=%s attempt=%s", job_id, ctx.kind, ctx.attempt)
    try:
        result = handler(ctx)
    except JobLost:
        log.warning("job.lost_dropped job_id=%s attempt=%s (nothing written)", job_id, ctx.attempt)
    except JobCancelled:
        _finish(ctx, status="cancelled", message="cancelled")
        log.info("job.cancelled job_id=%s", job_id)
    except Exception as exc:  # noqa: BLE001 - any handler failure is the job's failure
        log.exception("job.failed job_id=%s", job_id)
        _finish(ctx, status="failed", error=f"{type(exc).__name__}: {exc}")
    else:
        done = {**(result or {}), **ctx.report}
        if _finish(ctx, status="succeeded", progress=1.0, result=done):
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


def _settle_stale(s: Session, runtime: Runtime, row: Any, stale_before: Any) -> bool:
    """One running job whose heartbeat is older than job_stale_s: cancelled where that was
    asked, re-queued while attempts remain (True), else failed with the reason. The UPDATE
    repeats the staleness test and names the attempt it judged, so a job that beat or was
    taken meanwhile is left alone; the stale attempt no longer owns the job (fencing)."""
    job_id, attempts, max_attempts, worker, cancel = row
    base = (
        Job.id == job_id,
        Job.status == "running",
        Job.attempts == attempts,
        Job.heartbeat_at < stale_before,
    )
    lost = f"worker {worker} stopped (no heartbeat for {runtime.settings.job_stale_s:g} s)"
    if cancel:
        s.execute(update(Job).where(*base).values(status="cancelled", finished_at=utcnow()))
        return False
    if attempts < max_attempts:
        # enqueued_at cleared: were this reaper to die before it sends the message, the next
        # pass (of any worker) sends it
        values = dict(status="queued", message=f"retrying: {lost}", heartbeat_at=None)
        return bool(_updated_rows(s, update(Job).where(*base).values(enqueued_at=None, **values)))
    s.execute(
        update(Job)
        .where(*base)
        .values(
            status="failed",
            finished_at=utcnow(),
            error=f"{lost}; gave up after {attempts} attempts",
        )
    )
    return False


def _unsent_jobs(s: Session, runtime: Runtime) -> list[int]:
    """Queued jobs whose message may be lost: never sent (committed, then a crash or a broker
    failure before the enqueue; enqueued_at NULL) after a grace of two reaper intervals, or
    sent 4 x job_stale_s ago and still not claimed (a consumer killed after taking the message,
    a broker restarted without persistence). Duplicates are harmless: only one claim wins."""
    now = utcnow()
    settings = runtime.settings
    unsent = Job.enqueued_at.is_(None) & (
        Job.created_at < now - timedelta(seconds=2 * settings.reaper_interval_s)
    )
    long_sent = Job.enqueued_at < now - timedelta(seconds=4 * settings.job_stale_s)
    return list(
        s.execute(
            select(Job.id)
            .where(Job.status == "queued", Job.cancel_requested.is_(False), unsent | long_sent)
            .order_by(Job.id)
        ).scalars()
    )


def reap_stale_jobs(runtime: Runtime) -> list[int]:
    """Re-queue (bounded) or fail running jobs whose worker stopped beating, and send the
    queued jobs whose message was lost or never sent; returns the re-queued ids."""
    stale_before = utcnow() - timedelta(seconds=runtime.settings.job_stale_s)
    with runtime.session_factory.begin() as s:
        rows = s.execute(
            select(Job.id, Job.attempts, Job.max_attempts, Job.worker, Job.cancel_requested).where(
                Job.status == "running", Job.heartbeat_at < stale_before
            )
        ).all()
        requeued = [row[0] for row in rows if _settle_stale(s, runtime, row, stale_before)]
    with runtime.session_factory() as s:
        unsent = [j for j in _unsent_jobs(s, runtime) if j not in requeued]
    for job_id in requeued:
        log.warning("job.requeued job_id=%s", job_id)
        runtime.send(job_id)
    for job_id in unsent:
        log.warning("job.resent job_id=%s", job_id)
        runtime.send(job_id)
    return requeued
