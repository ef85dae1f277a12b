"""The `evaluate` job: IoU per image and instance against imported ground truth."""

from __future__ import annotations

from typing import Any

from backend.jobs.context import JobContext, JobInputError
from backend.services.evaluation import evaluate_project


def run_evaluate(ctx: JobContext) -> dict[str, Any]:
    """Score the current masks of the job's project."""
    if ctx.project_id is None:
        raise JobInputError("an evaluate job needs a project")
    ctx.progress(0.05, "loading masks")
    with ctx.runtime.session_factory() as s:
        return evaluate_project(s, ctx.project_id)
