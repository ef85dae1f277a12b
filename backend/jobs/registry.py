"""The job registry: which handler runs each job kind. The runner looks kinds up here."""

from __future__ import annotations

from backend.jobs.context import Handler
from backend.jobs.evaluate import run_evaluate
from backend.jobs.label import run_label, run_label_chunk
from backend.jobs.planning import run_dataset, run_experiment_job
from backend.jobs.segmenter import run_train_segmenter
from backend.jobs.sleep import run_sleep

HANDLERS: dict[str, Handler] = {
    "sleep": run_sleep,
    "label": run_label,
    "label-chunk": run_label_chunk,  # a chunk of a label job (label_chunks)
    "evaluate": run_evaluate,
    "dataset": run_dataset,
    "experiment": run_experiment_job,
    "train-segmenter": run_train_segmenter,
}
