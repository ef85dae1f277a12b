"""Per-process wiring: build the Runtime (settings, database engine, sessions, queue) and
register the one huey task, which runs a job by id."""

from __future__ import annotations

import logging

from backend.db import make_engine, make_session_factory
from backend.jobs.runner import execute_job
from backend.queue import make_huey
from backend.runtime_core import Runtime
from backend.settings import Settings

__all__ = ["Runtime", "build_runtime"]

log = logging.getLogger("dlolab")


def build_runtime(settings: Settings) -> Runtime:
    """Build the process runtime and register the job task on its queue."""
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
