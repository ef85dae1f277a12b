"""Job kinds. Each handler loads its inputs, calls a pure pipeline, and returns a JSON result."""

from __future__ import annotations

import time
from typing import Any

from backend.jobs.runner import JobContext, register


@register("sleep")
def run_sleep(ctx: JobContext) -> dict[str, Any]:
    """Demo job: sleep `seconds` in `steps` counted steps with progress."""
    seconds = float(ctx.params.get("seconds", 1.0))
    steps = max(int(ctx.params.get("steps", 10)), 1)
    for i in range(steps):
        time.sleep(seconds / steps)
        ctx.progress((i + 1) / steps, f"step {i + 1}/{steps}")
    return {"slept": seconds, "steps": steps, "attempt": ctx.attempt}


# Importing the modules registers their job kinds.
from backend.jobs import evaluate, label, planning  # noqa: E402,F401
