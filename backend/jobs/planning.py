"""Planning jobs: simulated dataset chunks, and the deliverable's experiment."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from backend.jobs.context import JobContext
from backend.services.planning import planning_model


def run_dataset(ctx: JobContext) -> dict[str, Any]:
    """Write this chunk's shards (seeded per shard, so chunks run anywhere independently)."""
    from workers.synth.dlo_data import write_shards

    p = ctx.params
    out = ctx.runtime.settings.data_dir / "datasets" / f"dataset_{p['dataset_id']:05d}"
    manifest = write_shards(
        out,
        p["n"],
        seed=p["seed"],
        shard_size=p["shard_size"],
        shard_indices=p["shard_indices"],
        progress=lambda f: ctx.progress(f, "generating"),
    )
    return {
        "path": str(out),
        "shards": p["shard_indices"],
        "complete": manifest["complete"],
        "seconds": manifest.get("seconds"),
    }


def run_experiment_job(ctx: JobContext) -> dict[str, Any]:
    """Run the experiment with the process's planning model on a rope simulated and seen apart
    from it (`workers.planning.simsystem.APART`); JSON and PNG in the data dir."""
    from workers.planning.experiment import plot_experiment, run_experiment

    p = ctx.params
    model, info = planning_model(ctx.runtime)
    result = run_experiment(
        lengths=tuple(p["lengths"]),
        shapes=p["shapes"],
        steps=p["steps"],
        seed=p["seed"],
        model=model,
        planner={"horizon": p.get("horizon", 1)} if info["kind"] == "neural" else None,
        progress=lambda f, m: ctx.progress(f, m),
    )
    out = ctx.runtime.settings.data_dir / "experiments" / f"job_{ctx.job_id:06d}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "experiment.json").write_text(json.dumps(result, indent=1, default=float))
    plot_experiment(result, Path(out / "experiment.png"))
    return {
        "summary": result["summary"],
        "rope": result["rope"],
        "perception_error_mm": result["perception_error_mm"],
        "model": info,
        "json": str(out / "experiment.json"),
        "plot": str(out / "experiment.png"),
        "final_errors": [
            {k: r[k] for k in ("length", "shape", "params", "final_error")} for r in result["runs"]
        ],
    }
