"""The Runtime a process (API, worker, viewer) holds once: settings, database, sessions, queue.

It imports nothing of the jobs or services (they import it); `backend.runtime.build_runtime`
builds one and wires the job task onto its queue.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from huey import Huey
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from backend.settings import Settings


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
        """Put a message for the job on the queue and note when (the reaper resends lost ones)."""
        from sqlalchemy import update

        from backend.orm import Job, utcnow

        self.run_job_task(job_id)
        with self.session_factory.begin() as s:
            s.execute(update(Job).where(Job.id == job_id).values(enqueued_at=utcnow()))
