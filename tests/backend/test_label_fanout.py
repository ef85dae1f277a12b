"""Label jobs across workers: a label job's chunks, taken by any worker on the queue.

The masks are the same whatever the split; two real worker processes both take chunks of one
job; a chunk whose worker is SIGKILLed is retried alone and the job writes one set of masks;
cancelling the job cancels its chunks (SQLite + huey-SQLite, PostgreSQL + huey-Redis)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
import time
from collections import Counter
from typing import Any

import pytest
from sqlalchemy import select

from tests.conftest import stop_process

pytestmark = pytest.mark.usefixtures("shipped_weights")

API = "/api/v1"
# small views, a single thread a worker: the chunks take ~0.1-0.5 s each here
WORKER_ENV = {"DLOLAB_JOB_THREADS": "1", "DLOLAB_JOB_POOL": "threads"}


def _scene_project(runtime: Any, settings: Any, *, n_views: int, annotated: int = 0) -> int:
    """A synthetic scene's project (2 DLOs, 480x270 views), `annotated` of its images with a
    2D annotation (pass-1 work besides the refined views)."""
    from backend.demo import create_scene_project
    from backend.orm import Annotation, Image
    from workers.synth.scene import make_scene

    scene = make_scene(5, n_dlos=2, n_views=n_views, image_size=(480, 270), operator_error_m=0.002)
    with runtime.session_factory() as s:
        pid = create_scene_project(s, settings, scene, name="fanout")
    with runtime.session_factory.begin() as s:
        images = s.execute(select(Image.id).where(Image.project_id == pid).order_by(Image.id))
        for image_id in list(images.scalars())[:annotated]:
            points = [[40.0, 50.0], [120.0, 90.0], [200.0, 100.0 + image_id % 7]]
            s.add(
                Annotation(
                    project_id=pid, image_id=image_id, category="cable", width_px=6.0, points=points
                )
            )
    return pid


def _masks(runtime: Any, pid: int) -> list[tuple]:
    """Every machine mask of the project, in id order, all but its ids and job."""
    from backend.orm import Mask

    with runtime.session_factory() as s:
        rows = s.execute(select(Mask).where(Mask.project_id == pid).order_by(Mask.id)).scalars()
        return [
            (
                m.image_id,
                m.source,
                m.instance_id,
                m.annotation_id,
                m.category,
                m.rle["size"],
                m.rle["counts"],
                m.area,
                m.bbox,
                m.score,
                m.correction,
                m.info,
                m.model,
                m.weights_sha256,
            )
            for m in rows
        ]


def _chunks_of(stack: Any, parent_id: int) -> list[Any]:
    return _chunks(stack.runtime, parent_id)


def _chunks(runtime: Any, parent_id: int) -> list[Any]:
    from backend.orm import Job

    with runtime.session_factory() as s:
        return list(
            s.execute(
                select(
                    Job.id,
                    Job.status,
                    Job.attempts,
                    Job.worker,
                    Job.params["stage"].as_string().label("stage"),
                )
                .where(Job.parent_id == parent_id)
                .order_by(Job.id)
            ).all()
        )


# --- in one process: the same masks whatever the split ---------------------------------------
@pytest.fixture(scope="module")
def local(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """A runtime on SQLite with a 6-view project, 4 views annotated; jobs run here."""
    import torch

    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings

    torch.set_num_threads(1)
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("fanout"),
        job_threads=1,
        job_pool="threads",
        queue_name="fanout-local",
    )
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    pid = _scene_project(runtime, settings, n_views=6, annotated=4)
    yield runtime, pid
    runtime.engine.dispose()


@pytest.mark.parametrize(
    "params",
    [
        {"refine_views": 3},  # pass 1 (the annotations), the refinement, the polish
        {"refine": False},  # pass 1 of every view: its instances and annotations
    ],
    ids=["refine+polish", "per-view"],
)
def test_masks_are_the_same_whatever_the_split(local: Any, params: dict[str, Any]) -> None:
    from backend.jobs.runner import run_here

    runtime, pid = local
    got, chunks = {}, {}
    for size in (0, 1, 3):  # 0: never split
        runtime.settings.label_chunk_images = size
        job = run_here(runtime, pid, {"kind": "label", **params})
        assert job.status == "succeeded", job.error
        got[size] = _masks(runtime, pid)
        chunks[size] = _chunks(runtime, job.id)
        assert job.result.get("chunks", {}).get("count", 0) == len(chunks[size])
    runtime.settings.label_chunk_images = 20
    stages = {k: Counter(c.stage.split("-")[0] for c in v) for k, v in chunks.items()}
    if "refine" in params:  # 6 views: pass 1 of each
        assert stages == {0: {}, 1: {"label": 6}, 3: {"label": 2}}
    else:
        # 6 views, 4 annotated: pass 1 of the 4 in chunks of one, not of three (4 < 2 x 3);
        # the polish in 6 and 2; where the polish is split, each refinement round's 3 CNN
        # views in 3 chunks
        refine = stages[1].pop("refine")
        assert refine % 3 == 0 and refine >= 6 and stages[3].pop("refine") == refine
        assert stages == {0: {}, 1: {"label": 4, "polish": 6}, 3: {"polish": 2}}
    assert all(c.status == "succeeded" and c.attempts == 1 for c in chunks[1] + chunks[3])
    n_annotations = 4
    assert len(got[0]) == 6 * 2 + n_annotations
    assert got[1] == got[0] and got[3] == got[0]


def test_chunk_codec_is_exact() -> None:
    """Arrays travel as their bytes: dtype, shape, NaN and -0.0 kept."""
    import numpy as np

    from backend.jobs.label_chunks import pack_array, unpack_array

    for a in (
        np.array([[0.1, np.nan], [-0.0, 1e-310]]),
        np.arange(6, dtype=np.float32).reshape(3, 2, 1),
        np.array([True, False]),
        np.zeros((0, 3)),
    ):
        b = unpack_array(pack_array(a))
        assert b.dtype == a.dtype and b.shape == a.shape and b.tobytes() == a.tobytes()


# --- real workers on the shared queue --------------------------------------------------------
class Worker:
    """A consumer process whose stderr is read (so it never blocks on a full pipe)."""

    def __init__(self, stack: Any, **env: str) -> None:
        self.proc: subprocess.Popen[bytes] = stack.start_consumer(**WORKER_ENV, **env)
        self.started = threading.Event()
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for raw in self.proc.stderr:
            line = raw.decode(errors="replace")
            self.lines.append(line)
            if "worker.started" in line:
                self.started.set()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_started(self, timeout: float = 60) -> None:
        assert self.started.wait(timeout), "".join(self.lines[-30:])


def _workers(stack: Any, n: int, **env: str) -> list[Worker]:
    workers = [Worker(stack, **env) for _ in range(n)]
    for w in workers:
        w.wait_started()
    return workers


def _pid_of(worker: str | None) -> int | None:
    return int(worker.rsplit(":", 1)[1]) if worker else None


def _submit(stack: Any, pid: int, **params: Any) -> int:
    r = stack.client.post(
        f"{API}/projects/{pid}/jobs", json={"kind": "label", **params}, headers=stack.admin
    )
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _poll(stack: Any, jid: int, until: Any, timeout: float = 120) -> dict[str, Any]:
    """GET /jobs/{jid} until until(job) (or it ended); the messages seen on the way."""
    messages: set[str] = set()
    deadline = time.time() + timeout
    while True:
        job = stack.client.get(f"{API}/jobs/{jid}", headers=stack.admin).json()
        messages.add(job["message"])
        if until(job) or job["status"] in ("succeeded", "failed", "cancelled"):
            job["messages_seen"] = messages
            return job
        assert time.time() < deadline, job
        time.sleep(0.05)


@pytest.fixture(scope="module")
def scene(stack: Any) -> int:
    """12 posed views, 2 annotated: with chunks of 2, pass 1 (the 2 annotated views) runs in
    one piece and the polish in 6 chunks."""
    return _scene_project(stack.runtime, stack.settings, n_views=12, annotated=2)


def _unsplit_masks(stack: Any, pid: int, params: dict[str, Any]) -> list[tuple]:
    """The project's masks from the same job run here in one piece (one torch thread, as in
    a worker: the network's sums in other thread counts may differ in the last bit)."""
    import torch

    from backend.jobs.runner import run_here

    torch.set_num_threads(1)

    settings = stack.runtime.settings
    saved = (settings.label_chunk_images, settings.job_threads, settings.job_pool)
    settings.label_chunk_images, settings.job_threads, settings.job_pool = 0, 1, "threads"
    try:
        job = run_here(stack.runtime, pid, {"kind": "label", **params})
    finally:
        settings.label_chunk_images, settings.job_threads, settings.job_pool = saved
    assert job.status == "succeeded", job.error
    return _masks(stack.runtime, pid)


def test_two_workers_take_chunks_of_one_job(stack: Any, scene: int) -> None:
    workers = _workers(stack, 2, DLOLAB_LABEL_CHUNK_IMAGES="2")
    try:
        jid = _submit(stack, scene, refine_views=3)
        job = _poll(stack, jid, lambda j: False)
    finally:
        for w in workers:
            stop_process(w.proc)
    assert job["status"] == "succeeded", job
    chunks = _chunks(stack.runtime, jid)
    # the polish in 6 chunks (and each refinement round's 3 CNN views in 3)
    assert sum(c.stage == "polish" for c in chunks) == 6
    assert job["result"]["chunks"]["count"] == len(chunks)
    assert job["result"]["chunks"]["counted"] == 6
    assert all(c.status == "succeeded" and c.attempts == 1 for c in chunks)
    assert {_pid_of(c.worker) for c in chunks} == {w.pid for w in workers}
    assert set(job["result"]["chunks"]["workers"]) == {c.worker for c in chunks}
    # progress counted chunks; the project's job list shows the job, not its chunks
    assert any(re.fullmatch(r"chunk \d+/6", m) for m in job["messages_seen"]), job
    listing = stack.client.get(f"{API}/projects/{scene}/jobs", headers=stack.admin).json()
    assert jid in [x["id"] for x in listing["items"]]
    assert not {c.id for c in chunks} & {x["id"] for x in listing["items"]}
    fanned = _masks(stack.runtime, scene)
    assert len(fanned) == 12 * 2 + 2
    assert _unsplit_masks(stack, scene, {"refine_views": 3}) == fanned


def _stop_mid_chunk(stack: Any, jid: int, victim: Worker) -> int:
    """SIGSTOP `victim` while it runs a chunk of job jid (resumed and tried again where the
    chunk had ended meanwhile), then SIGKILL it; the chunk's id."""
    deadline = time.time() + 120
    while time.time() < deadline:
        running = [
            c
            for c in _chunks(stack.runtime, jid)
            if c.status == "running" and _pid_of(c.worker) == victim.pid
        ]
        if running:
            os.kill(victim.pid, signal.SIGSTOP)
            still = [c for c in _chunks(stack.runtime, jid) if c.id == running[0].id]
            if still and still[0].status == "running":
                os.kill(victim.pid, signal.SIGKILL)
                victim.proc.wait()
                return running[0].id
            os.kill(victim.pid, signal.SIGCONT)
        time.sleep(0.02)
    raise AssertionError(f"worker {victim.pid} ran no chunk of job {jid}")


def test_a_killed_workers_chunk_is_retried_alone(stack: Any, scene: int) -> None:
    workers = _workers(stack, 2, DLOLAB_LABEL_CHUNK_IMAGES="2")
    try:
        jid = _submit(stack, scene, refine_views=3)
        job = _poll(stack, jid, lambda j: j["status"] == "running")
        assert job["status"] == "running", job
        # the worker that does not run the job itself is killed mid-chunk
        parent_worker, victim = sorted(workers, key=lambda w: w.pid != _pid_of_job(stack, jid))
        assert parent_worker.pid == _pid_of_job(stack, jid)
        killed = _stop_mid_chunk(stack, jid, victim)
        job = _poll(stack, jid, lambda j: False, timeout=180)
    finally:
        for w in workers:
            stop_process(w.proc)
    assert job["status"] == "succeeded", job
    assert job["attempts"] == 1
    chunks = _chunks(stack.runtime, jid)
    assert sum(c.stage == "polish" for c in chunks) == 6
    assert all(c.status == "succeeded" for c in chunks)
    # the killed chunk ran again (on the live worker), the others once
    assert {c.id: c.attempts for c in chunks} == {c.id: 2 if c.id == killed else 1 for c in chunks}
    assert _pid_of(next(c.worker for c in chunks if c.id == killed)) == parent_worker.pid
    assert job["result"]["chunks"]["retried"] == [killed]
    # exactly one set of masks: every (image, instance or annotation) once, all of this job
    from backend.orm import Mask

    with stack.runtime.session_factory() as s:
        rows = list(s.execute(select(Mask).where(Mask.project_id == scene)).scalars())
    assert len(rows) == 12 * 2 + 2 and {m.job_id for m in rows} == {jid}
    assert len({(m.image_id, m.instance_id, m.annotation_id) for m in rows}) == len(rows)


def test_a_killed_parent_is_retried_and_adopts_its_chunks(stack: Any, scene: int) -> None:
    """The worker running the job itself is killed during the polish: the job's retry (on the
    other worker) adopts the chunks it had made; those that succeeded do not run again."""
    workers = _workers(stack, 2, DLOLAB_LABEL_CHUNK_IMAGES="2")
    try:
        jid = _submit(stack, scene, refine_views=3)
        deadline = time.time() + 120
        while not any(
            c.stage == "polish" and c.status == "succeeded" for c in _chunks_of(stack, jid)
        ):
            assert time.time() < deadline, _chunks(stack.runtime, jid)
            time.sleep(0.02)
        (victim,) = [w for w in workers if w.pid == _pid_of_job(stack, jid)]
        os.kill(victim.pid, signal.SIGKILL)
        victim.proc.wait()
        done_before = {c.id for c in _chunks_of(stack, jid) if c.status == "succeeded"}
        job = _poll(stack, jid, lambda j: False, timeout=180)
    finally:
        for w in workers:
            stop_process(w.proc)
    assert job["status"] == "succeeded", job
    assert job["attempts"] == 2
    chunks = _chunks(stack.runtime, jid)
    # no chunk made twice: the retry's polish chunks are the first attempt's
    assert sum(c.stage == "polish" for c in chunks) == 6
    assert all(c.status == "succeeded" for c in chunks)
    assert all(c.attempts == 1 for c in chunks if c.id in done_before)
    # at most the one the killed worker was running ran again
    assert sum(c.attempts > 1 for c in chunks) <= 1
    from backend.orm import Mask

    with stack.runtime.session_factory() as s:
        rows = list(s.execute(select(Mask).where(Mask.project_id == scene)).scalars())
    assert len(rows) == 12 * 2 + 2 and {m.job_id for m in rows} == {jid}
    assert len({(m.image_id, m.instance_id, m.annotation_id) for m in rows}) == len(rows)


def _pid_of_job(stack: Any, jid: int) -> int | None:
    from backend.orm import Job

    with stack.runtime.session_factory() as s:
        return _pid_of(s.get_one(Job, jid).worker)


def test_cancelling_the_job_cancels_its_chunks(stack: Any, scene: int) -> None:
    from backend.orm import Mask

    with stack.runtime.session_factory() as s:
        before = {m.id for m in s.execute(select(Mask).where(Mask.project_id == scene)).scalars()}
    (worker,) = _workers(stack, 1, DLOLAB_LABEL_CHUNK_IMAGES="1")
    try:
        jid = _submit(stack, scene, refine_views=3)
        deadline = time.time() + 120
        while (
            sum(c.stage == "polish" and c.status == "succeeded" for c in _chunks_of(stack, jid)) < 1
        ):
            assert time.time() < deadline, _chunks(stack.runtime, jid)
            time.sleep(0.02)
        r = stack.client.post(f"{API}/jobs/{jid}/cancel", headers=stack.admin)
        assert r.status_code == 200, r.text
        job = _poll(stack, jid, lambda j: False, timeout=60)
        deadline = time.time() + 30
        while any(c.status in ("queued", "running") for c in _chunks(stack.runtime, jid)):
            assert time.time() < deadline, _chunks(stack.runtime, jid)
            time.sleep(0.1)
    finally:
        stop_process(worker.proc)
    assert job["status"] == "cancelled", job
    chunks = _chunks(stack.runtime, jid)
    # 2 chunks of pass 1, 12 of the polish: most of those never ran
    assert sum(c.stage in ("label", "polish") for c in chunks) == 14
    assert sum(c.status == "cancelled" for c in chunks) >= 6
    # the cancelled job wrote nothing: the earlier job's masks stand
    with stack.runtime.session_factory() as s:
        after = {m.id for m in s.execute(select(Mask).where(Mask.project_id == scene)).scalars()}
    assert after == before


def test_clients_cannot_submit_chunks(stack: Any, scene: int) -> None:
    r = stack.client.post(
        f"{API}/projects/{scene}/jobs",
        json={"kind": "label-chunk", "parent_id": 1, "stage": "polish"},
        headers=stack.admin,
    )
    assert r.status_code == 422 and "label-chunk" in r.text, r.text
