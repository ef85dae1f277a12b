"""The worker process: a huey consumer plus the reaper of jobs whose worker died."""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import os
import sys
import threading

from backend.jobs.runner import reap_stale_jobs
from backend.runtime import Runtime, build_runtime
from backend.settings import Settings

log = logging.getLogger("dlolab.worker")


def _reaper_loop(runtime: Runtime, stop: threading.Event) -> None:
    while True:
        try:
            reap_stale_jobs(runtime)
        except Exception:  # noqa: BLE001 - the reaper must outlive a database hiccup
            log.exception("reaper.failed")
        if stop.wait(runtime.settings.reaper_interval_s):
            return


def _start_label_processes(runtime: Runtime) -> None:
    from backend.jobs.label import start_label_processes

    try:
        start_label_processes(runtime)
    except Exception:  # noqa: BLE001 - a job starts them itself when it needs them
        log.exception("worker.label_processes_failed")


def run_worker(settings: Settings, *, workers: int = 1) -> None:
    """Consume jobs until interrupted (SIGINT/SIGTERM stop it gracefully)."""
    import torch

    torch.set_num_threads(settings.torch_threads)
    runtime = build_runtime(settings)
    stop = threading.Event()
    threading.Thread(target=_reaper_loop, args=(runtime, stop), daemon=True).start()
    threading.Thread(target=_start_label_processes, args=(runtime,), daemon=True).start()
    consumer = runtime.huey.create_consumer(
        workers=workers,
        worker_type="thread",
        periodic=False,
        initial_delay=0.05,
        backoff=1.2,
        max_delay=0.5,
    )
    log.info("worker.started queue=%s storage=%s", settings.queue_name, type(runtime.huey).__name__)
    try:
        consumer.run()
    finally:
        stop.set()


def exit_now(code: int = 0) -> None:
    """End the worker process at once, once its consumer has stopped: a job still running in
    a thread or in the label processes would hold a normal exit until it ends (the label
    processes go with it, killed, once none is being launched: one cut off in its launch
    prints the traceback of its truncated start-up data; the reaper settles the interrupted
    job)."""
    from workers.labeling.processes import wait_for_launches

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    wait_for_launches(timeout_s=2.0)
    for child in multiprocessing.active_children():
        child.kill()
    os._exit(code)


def main(argv: list[str] | None = None) -> None:
    """CLI entry: python -m backend.worker [--workers N]."""
    parser = argparse.ArgumentParser(description="dlolab job worker")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    run_worker(Settings(), workers=args.workers)
    exit_now()


if __name__ == "__main__":
    main()
