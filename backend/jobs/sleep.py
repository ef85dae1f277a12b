"""The `sleep` job, test-only (DLOLAB_TEST_JOB_KINDS=1): sleeps in counted steps, reporting
progress. The job tests use it to hold a worker busy for a known time."""

from __future__ import annotations

import time
from typing import Any

from backend.jobs.context import JobContext


def run_sleep(ctx: JobContext) -> dict[str, Any]:
    """Sleep `seconds` in `steps` counted steps with progress."""
    seconds = float(ctx.params.get("seconds", 1.0))
    steps = max(int(ctx.params.get("steps", 10)), 1)
    for i in range(steps):
        time.sleep(seconds / steps)
        ctx.progress((i + 1) / steps, f"step {i + 1}/{steps}")
    return {"slept": seconds, "steps": steps, "attempt": ctx.attempt}
