"""What a job handler gets and may raise: JobContext, JobCancelled, JobInputError.

Both the runner and the handler modules import this; neither imports the other.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sqlalchemy import select, update

from backend.orm import Job, utcnow

if TYPE_CHECKING:
    from backend.runtime_core import Runtime


class JobCancelled(Exception):
    """Raised inside a handler when someone cancelled its job."""


class JobInputError(Exception):
    """A job whose inputs are unusable: fails at once, without retries."""


@dataclass
class JobContext:
    """What a handler gets: its job's parameters and a way to report progress (written to the
    job row at most every `progress_interval_s` seconds)."""

    runtime: Runtime
    job_id: int
    kind: str
    project_id: int | None
    params: dict[str, Any]
    attempt: int
    progress_interval_s: float
    _written_at: float = field(default=-math.inf, init=False, repr=False)

    def progress(self, fraction: float, message: str = "") -> None:
        """Store progress (0..1) on the job row (at most every progress_interval_s, and at
        1.0); raises JobCancelled if it was cancelled."""
        fraction = float(min(max(fraction, 0.0), 1.0))
        now = time.monotonic()
        if fraction < 1.0 and now - self._written_at < self.progress_interval_s:
            self.check_cancelled()
            return
        self._written_at = now
        with self.runtime.session_factory.begin() as s:
            s.execute(
                update(Job)
                .where(Job.id == self.job_id)
                .values(progress=fraction, message=message, heartbeat_at=utcnow())
            )
            cancelled = s.execute(
                select(Job.cancel_requested).where(Job.id == self.job_id)
            ).scalar_one()
        if cancelled:
            raise JobCancelled()

    def check_cancelled(self) -> None:
        """Raise JobCancelled when the job was cancelled."""
        with self.runtime.session_factory() as s:
            if s.execute(select(Job.cancel_requested).where(Job.id == self.job_id)).scalar_one():
                raise JobCancelled()


Handler = Callable[[JobContext], dict[str, Any]]
