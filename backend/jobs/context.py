"""What a job handler gets and may raise: JobContext, JobCancelled, JobInputError, JobLost.

Both the runner and the handler modules import this; neither imports the other.

Fencing: an attempt owns its job while the row is `running` with this attempt's number and
this worker's id. A worker reaped as stale (it stopped beating, then came back) no longer
matches, so its heartbeats, progress, final writes and finish change nothing.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NoReturn, cast

from sqlalchemy import ColumnElement, CursorResult, select, update
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session

from backend.errors import database_unavailable
from backend.orm import Job, utcnow

if TYPE_CHECKING:
    from backend.runtime_core import Runtime

log = logging.getLogger("dlolab.jobs")


class JobCancelled(Exception):
    """Raised inside a handler when someone cancelled its job."""


class JobInputError(Exception):
    """A job whose inputs are unusable: fails at once, without retries."""


class JobLost(Exception):
    """This attempt no longer owns its job (the reaper took it back, a retry may hold it):
    whatever it was about to write must not be written."""


def owned_by(job_id: int, attempt: int, worker: str) -> tuple[ColumnElement[bool], ...]:
    """The WHERE of a write only the owning attempt may make: the job is running, on this
    attempt, by this worker."""
    return (
        Job.id == job_id,
        Job.status == "running",
        Job.attempts == attempt,
        Job.worker == worker,
    )


def mark_alive(session: Session, job_id: int, attempt: int, worker: str, **values: Any) -> bool:
    """UPDATE the job's heartbeat (and `values`) where this attempt owns it; whether it did.
    On PostgreSQL the row stays locked until the session commits, so the reaper cannot take
    the job back in between; on SQLite the UPDATE takes the database's write lock."""
    stmt = (
        update(Job)
        .where(*owned_by(job_id, attempt, worker))
        .values(heartbeat_at=utcnow(), **values)
    )
    return cast(CursorResult[Any], session.execute(stmt)).rowcount > 0


def keep_present(
    session: Session, rows: list[dict[str, Any]], refs: dict[str, Any]
) -> tuple[list[dict[str, Any]], dict[str, list[int]]]:
    """The `rows` (column values of rows to insert) whose references all still exist, and the
    ids found gone by table ({"instances": [7]}). `refs`: column -> the ORM class it
    references, e.g. {"instance_id": Instance}. The rows found are locked against deletion
    until the transaction ends (PostgreSQL: FOR KEY SHARE; SQLite: the write lock the
    transaction's first write took; call it after `fenced`, before deleting or inserting): an
    instance or annotation deleted while a job ran is skipped, not a foreign-key failure."""
    gone: dict[str, list[int]] = {}
    drop: dict[str, set[int]] = {}
    for column, model in refs.items():
        wanted = sorted({r[column] for r in rows if r.get(column) is not None})
        present: set[int] = set()
        for i in range(0, len(wanted), 500):
            stmt = select(model.id).where(model.id.in_(wanted[i : i + 500]))
            present.update(
                session.execute(stmt.with_for_update(read=True, key_share=True)).scalars()
            )
        if missing := [i for i in wanted if i not in present]:
            gone[model.__tablename__] = missing
            drop[column] = set(missing)
    if not drop:
        return rows, {}
    return [r for r in rows if not any(r.get(c) in ids for c, ids in drop.items())], gone


@dataclass
class JobContext:
    """What a handler gets: its job's parameters, a way to report progress (written to the
    job row at most every `progress_interval_s` seconds) and `fenced`, the check its final
    writes go through."""

    runtime: Runtime
    job_id: int
    kind: str
    project_id: int | None
    params: dict[str, Any]
    attempt: int
    progress_interval_s: float
    worker: str = ""
    # set (by the heartbeat or any write that found the job gone) once this attempt lost it
    lost: threading.Event = field(default_factory=threading.Event, repr=False)
    # what a handler's writes add to its result (the runner merges it in), e.g. "skipped"
    report: dict[str, Any] = field(default_factory=dict)
    _written_at: float = field(default=-math.inf, init=False, repr=False)

    def progress(self, fraction: float, message: str = "") -> None:
        """Store progress (0..1) on the job row (at most every progress_interval_s, and at
        1.0); raises JobCancelled if it was cancelled, JobLost if this attempt lost the job."""
        fraction = float(min(max(fraction, 0.0), 1.0))
        now = time.monotonic()
        if fraction < 1.0 and now - self._written_at < self.progress_interval_s:
            self.check_cancelled()
            return
        self._written_at = now
        try:
            with self.runtime.session_factory.begin() as s:
                owned = mark_alive(
                    s, self.job_id, self.attempt, self.worker, progress=fraction, message=message
                )
                cancelled = (
                    owned
                    and s.execute(
                        select(Job.cancel_requested).where(Job.id == self.job_id)
                    ).scalar_one()
                )
        except DBAPIError as exc:
            # the database away for a moment (a restart, a lock held past the busy timeout):
            # progress is best effort, the job goes on (its heartbeat keeps trying)
            if database_unavailable(exc) is None:
                raise
            log.warning("job.progress_not_written job_id=%s: %s", self.job_id, exc.orig)
            return
        if not owned:
            self._lose()
        if cancelled:
            raise JobCancelled()

    def check_cancelled(self) -> None:
        """Raise JobCancelled when the job was cancelled, JobLost when this attempt lost it."""
        if self.lost.is_set():
            raise JobLost(self._lost_reason())
        try:
            with self.runtime.session_factory() as s:
                row = s.execute(
                    select(Job.cancel_requested, Job.status, Job.attempts, Job.worker).where(
                        Job.id == self.job_id
                    )
                ).one_or_none()
        except DBAPIError as exc:
            if database_unavailable(exc) is None:
                raise
            return  # (checked again at the next call)
        if row is None or (row.status, row.attempts, row.worker) != (
            "running",
            self.attempt,
            self.worker,
        ):
            self._lose()
        if row.cancel_requested:
            raise JobCancelled()

    def still_owner(self, session: Session) -> bool:
        """In the caller's transaction: whether this attempt still owns the job (and, where it
        does, a heartbeat that holds the job's row until the transaction ends)."""
        if self.lost.is_set():
            return False
        if mark_alive(session, self.job_id, self.attempt, self.worker):
            return True
        self.lost.set()
        return False

    def fenced(self, session: Session) -> None:
        """Call first in the transaction of a handler's final writes (its masks, its result
        rows): raises JobLost, so that the transaction rolls back, where this attempt no longer
        owns the job. The writes then commit only while the job is this attempt's: the reaper
        cannot take it back before they commit (PostgreSQL: the job row stays locked; SQLite:
        the write lock is held), and a retry that took it over is never overwritten."""
        if not self.still_owner(session):
            raise JobLost(self._lost_reason())

    def _lose(self) -> NoReturn:
        self.lost.set()
        raise JobLost(self._lost_reason())

    def _lost_reason(self) -> str:
        return f"job {self.job_id} attempt {self.attempt} on {self.worker} no longer owns it"


Handler = Callable[[JobContext], dict[str, Any]]
