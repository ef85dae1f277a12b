"""Per-process wiring: settings, database engine, sessions, queue, and the one huey task."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

from huey import Huey
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from backend.db import make_engine, make_session_factory
from backend.queue import make_huey
from backend.settings import Settings

log = logging.getLogger("dlolab")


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


def build_runtime(settings: Settings) -> Runtime:
    """Build the process runtime and register the job task on its queue."""
    from backend.jobs.runner import execute_job

    engine = make_engine(settings)
    runtime = Runtime(
        settings=settings,
        engine=engine,
        session_factory=make_session_factory(engine),
        huey=make_huey(settings),
    )

    def run_job(job_id: int) -> None:
        execute_job(runtime, job_id)

    runtime.run_job_task = runtime.huey.task(name="dlolab.run_job", retries=0)(run_job)
    return runtime
