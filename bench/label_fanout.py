"""A label job across workers: one worker process against two on the same queue.

A ~200-image synthetic recording (3 DLOs) labelled by the default job (CNN, refinement over 8
views, polish of every view) with one single-threaded worker process, then with two (SQLite and
its huey queue by default; DLOLAB_JOB_THREADS=1 each, so two processes use two cores). The job
splits its polish into chunks of `label_chunk_images`, and each refinement round's CNN views
into up to 4, that both workers take. Reports the wall time of each, the speed-up, whether the
masks are the same, the CPU seconds each worker spent, and the machine's load average (other
work on the machine's cores stretches the wall times, and so the speed-up).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


class _Worker:
    """`python -m backend.worker` on the bench's data dir; its stderr read (never blocks)."""

    def __init__(self, env: dict[str, str]) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "backend.worker"],
            cwd=REPO,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        self.started = threading.Event()
        self.tail: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for raw in self.proc.stderr:
            self.tail = (self.tail + [raw.decode(errors="replace")])[-20:]
            if "worker.started" in self.tail[-1]:
                self.started.set()

    def wait_started(self, timeout_s: float = 120.0) -> None:
        if not self.started.wait(timeout_s):
            raise RuntimeError("worker did not start: " + "".join(self.tail))

    def cpu_s(self) -> float | None:
        """The CPU seconds (user + system) the process has used so far (Linux; None elsewhere)."""
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return None
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _worker_env(settings: Any, chunk_images: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DLOLAB_")}
    env.pop("DATABASE_URL", None)
    env.update(
        DLOLAB_DATA_DIR=str(settings.data_dir),
        DLOLAB_QUEUE_NAME=settings.queue_name,
        DLOLAB_JOB_THREADS="1",
        DLOLAB_JOB_POOL="threads",
        DLOLAB_TORCH_THREADS="1",
        DLOLAB_LABEL_CHUNK_IMAGES=str(chunk_images),
        PYTHONPATH=str(REPO),
        # single-threaded through and through: OpenCV and BLAS would otherwise use every core
        # (a "one-thread" worker then takes ~1.1 cores, which is not the comparison)
        OPENCV_FOR_THREADS_NUM="1",
        OMP_NUM_THREADS="1",
        OPENBLAS_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
    )
    return env


def _run_job(runtime: Any, project_id: int, params: dict[str, Any], timeout_s: float) -> Any:
    """Submit a label job as the API does; wait for it; (the finished row, wall seconds)."""
    from backend.orm import Job
    from backend.schemas_labeling import LabelJobParams
    from backend.services.jobs import submit_job

    full = LabelJobParams.model_validate({"kind": "label", **params}).model_dump()
    t0 = time.perf_counter()
    with runtime.session_factory() as s:
        job_id = submit_job(
            s, runtime, kind="label", params=full, project_id=project_id, created_by=None
        ).id
    deadline = t0 + timeout_s
    while True:
        with runtime.session_factory() as s:
            job = s.get_one(Job, job_id)
        if job.status in ("succeeded", "failed", "cancelled"):
            return job, time.perf_counter() - t0
        if time.perf_counter() > deadline:
            raise RuntimeError(f"label job {job_id} still {job.status} after {timeout_s:g} s")
        time.sleep(0.05)


def _masks(runtime: Any, project_id: int) -> list[tuple]:
    from sqlalchemy import select

    from backend.orm import Mask

    with runtime.session_factory() as s:
        rows = s.execute(
            select(Mask).where(Mask.project_id == project_id).order_by(Mask.id)
        ).scalars()
        return [
            (m.image_id, m.instance_id, m.annotation_id, m.rle["counts"], m.score, m.bbox)
            for m in rows
        ]


def _chunk_workers(runtime: Any, job_id: int) -> dict[str, int]:
    """How many of the job's chunks each worker ran."""
    from sqlalchemy import func, select

    from backend.orm import Job

    with runtime.session_factory() as s:
        rows = s.execute(
            select(Job.worker, func.count()).where(Job.parent_id == job_id).group_by(Job.worker)
        ).all()
    return {str(w): int(n) for w, n in rows}


class _WorkerSet:
    """n workers on their own queue of the bench's database: a set takes only its own jobs
    (their chunks go to the set's queue), so a set of one and a set of two can wait side by
    side and their runs alternate."""

    def __init__(self, settings: Any, n: int, *, chunk_images: int) -> None:
        from backend.runtime import build_runtime

        self.settings = settings.model_copy(update={"queue_name": f"{settings.queue_name}-{n}"})
        self.runtime = build_runtime(self.settings)
        self.workers = [_Worker(_worker_env(self.settings, chunk_images)) for _ in range(n)]

    def wait_started(self) -> None:
        for w in self.workers:
            w.wait_started()

    def run(self, project_id: int, timeout_s: float) -> tuple[Any, float, list[float] | None]:
        """One default label job: (the finished row, wall seconds, each worker's CPU seconds)."""
        before = [w.cpu_s() for w in self.workers]
        job, wall = _run_job(self.runtime, project_id, {}, timeout_s)
        after = [w.cpu_s() for w in self.workers]
        if None in before or None in after:
            return job, wall, None
        return (
            job,
            wall,
            [round((b or 0.0) - (a or 0.0), 1) for a, b in zip(before, after, strict=True)],
        )

    def stop(self) -> None:
        for w in self.workers:
            w.stop()
        self.runtime.engine.dispose()


def _summary(runs: list[tuple[Any, float, list[float] | None]], runtime: Any, n_views: int) -> dict:
    """A set's runs: the fastest one's figures, and every run's wall time."""
    job, wall, cpu = min(runs, key=lambda r: r[1])
    return {
        "status": job.status,
        "error": job.error,
        "wall_s": round(wall, 2),
        "wall_s_runs": [round(r[1], 2) for r in runs],
        "images_per_s": round(n_views / wall, 2),
        # the CPU seconds each worker spent on the job (the machine's other work stretches
        # wall_s; these move less: ~10 % from run to run under load)
        "workers_cpu_s": cpu,
        "stage_seconds": job.result.get("stage_seconds"),
        "chunks": (job.result.get("chunks") or {}).get("count", 0),
        "chunks_by_worker": sorted(_chunk_workers(runtime, job.id).values()),
    }


def bench_label_fanout(
    *,
    n_views: int = 200,
    image_size: tuple[int, int] = (480, 270),
    chunk_images: int | None = None,
    seed: int = 2024,
    repeats: int = 2,
    timeout_s: float = 600.0,
) -> dict[str, Any]:
    """Wall time of the default label job over `n_views` images with one worker process and
    with two (each single-threaded), on one SQLite database; chunk_images: the setting (None:
    its default). Both sets of workers wait side by side (each on its own queue) and their
    runs alternate, `repeats` each: the fastest run of each is reported (other work on the
    machine only slows a run), with every run's time. A warm-up job first (a small project of
    two chunks) loads the network in the workers."""
    from backend.demo import create_scene_project
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings
    from workers.synth.scene import make_scene

    size = Settings().label_chunk_images if chunk_images is None else chunk_images
    out: dict[str, Any] = {
        "images": n_views,
        "size": f"{image_size[0]}x{image_size[1]}",
        "dlos": 3,
        "label_chunk_images": size,
        "database": "sqlite",
        "repeats": repeats,
    }
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(data_dir=Path(tmp), queue_name=f"bench-fanout-{os.getpid()}")
        runtime = build_runtime(settings)
        upgrade(settings, engine=runtime.engine)
        sets = {n: _WorkerSet(settings, n, chunk_images=size) for n in (1, 2)}
        try:
            t0 = time.perf_counter()
            scenes = {
                "job": make_scene(
                    seed,
                    n_dlos=3,
                    n_views=n_views,
                    image_size=image_size,
                    operator_error_m=0.002,
                    calib_error=(0.6, 0.004),
                ),
                "warm-up": make_scene(
                    seed + 1, n_dlos=3, n_views=2 * max(size, 1), image_size=(320, 180)
                ),
            }
            with runtime.session_factory() as s:
                pids = {
                    k: create_scene_project(s, settings, sc, name=k) for k, sc in scenes.items()
                }
            out["scene_seconds"] = round(time.perf_counter() - t0, 1)
            for ws in sets.values():
                ws.wait_started()
                # (its two chunks load the network in both workers, most runs)
                warm, _, _ = ws.run(pids["warm-up"], timeout_s)
                out.setdefault("warm_up_chunks_by_worker", []).append(
                    sorted(_chunk_workers(runtime, warm.id).values())
                )
            runs: dict[int, list] = {1: [], 2: []}
            masks: list[list[tuple]] = []
            for _ in range(repeats):
                for n, ws in sets.items():
                    runs[n].append(ws.run(pids["job"], timeout_s))
                    masks.append(_masks(runtime, pids["job"]))
        finally:
            for ws in sets.values():
                ws.stop()
        for n in (1, 2):
            out[f"workers_{n}"] = _summary(runs[n], runtime, n_views)
        out["speedup"] = round(out["workers_1"]["wall_s"] / out["workers_2"]["wall_s"], 2)
        out["masks"] = len(masks[0])
        out["masks_identical"] = all(m == masks[0] for m in masks)
        # other processes on the machine slow the runs (the speed-up is only as good as the
        # cores were free): the 1-minute load average at the end, against the cores
        out["load_average_1min"] = round(os.getloadavg()[0], 2)
        out["cores"] = os.cpu_count()
        runtime.engine.dispose()
    return out
