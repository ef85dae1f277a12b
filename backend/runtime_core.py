"""The Runtime a process (API, worker, viewer) holds once: settings, database, sessions, queue.

It imports nothing of the jobs or services (they import it); `backend.runtime.build_runtime`
builds one and wires the job task onto its queue.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

from huey import Huey
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from backend.settings import Settings

log = logging.getLogger("dlolab.jobs")


@dataclass
class Runtime:
    """What a process (API, worker, viewer) holds once: built at the edge, passed down."""

    settings: Settings
    engine: Engine
    session_factory: sessionmaker[Session]
    huey: Huey
    run_job_task: Any = None
    cache: dict[str, Any] = field(default_factory=dict)

    def enqueue(self, job_id: int) -> None:
        """Put a message for the committed job on the queue and note when (`enqueued_at`:
        the reaper sends the jobs never sent and resends the long unclaimed); raises where the
        broker does not take it."""
        from sqlalchemy import update

        from backend.orm import Job, utcnow

        self.run_job_task(job_id)
        with self.session_factory.begin() as s:
            s.execute(update(Job).where(Job.id == job_id).values(enqueued_at=utcnow()))

    def send(self, job_id: int) -> bool:
        """`enqueue`, where a broker failure is only logged (False): the job row stays queued
        and a reaper sends it once the broker answers. For jobs enqueued from a worker (the
        reaper, a job's chunks), which have no client to tell."""
        try:
            self.enqueue(job_id)
        except Exception:  # noqa: BLE001 - any broker or database failure; the reaper retries
            log.exception("job.send_failed job_id=%s (the reaper sends it later)", job_id)
            return False
        return True
