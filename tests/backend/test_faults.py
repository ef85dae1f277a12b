"""Fault tests with real worker processes, real PostgreSQL and a real Redis of the test's own:
a worker killed or stopped mid label job, Redis restarted under a running job, PostgreSQL away
for 5 s, SQLite locked past its busy timeout, and an instance deleted while a job runs.

Jobs use short timings (heartbeat 0.3 s, stale after 3 s) and a small synthetic scene labelled
with the CNN (a few seconds a job), one thread per worker, so that a fault lands mid-job.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sqlite3
import subprocess
import threading
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select

from tests.conftest import ADMIN, Stack, _pg_create, _pg_drop, _stack_env, stop_process

pytestmark = pytest.mark.usefixtures("shipped_weights")

API = "/api/v1"
FAST = dict(
    job_heartbeat_s=0.3,
    db_busy_timeout_s=2.0,
    job_stale_s=3.0,
    reaper_interval_s=0.3,
    job_threads=1,
    job_pool="threads",
    test_job_kinds=True,
)
# what the worker processes get besides the stack's env (FAST's worker-side settings)
WORKER_ENV = {"DLOLAB_JOB_THREADS": "1", "DLOLAB_JOB_POOL": "threads"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RedisServer:
    """A redis-server of this test module's own on a free port (the shared one on 6379 serves
    other tests and is never restarted): started with or without persistence, killed as a
    crash would (nothing saved on the way out)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.port = _free_port()
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self, *, persist: bool) -> None:
        args = ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1"]
        args += ["--dir", str(self.folder), "--save", "", "--protected-mode", "no"]
        args += ["--appendonly", "yes", "--appendfsync", "always"] if persist else []
        args += [] if persist else ["--appendonly", "no"]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        import redis

        deadline = time.time() + 20
        while True:
            try:
                redis.Redis(port=self.port, socket_timeout=1).ping()
                return
            except redis.ConnectionError:
                assert time.time() < deadline, "redis-server did not start"
                time.sleep(0.05)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def restart(self, *, persist: bool) -> None:
        self.kill()
        self.start(persist=persist)


class TcpProxy:
    """127.0.0.1:port -> 127.0.0.1:target, in threads. stop() closes the listener and every
    live connection (the server seems gone: connections drop, new ones are refused); start()
    serves again on the same port."""

    def __init__(self, target: int) -> None:
        self.target = target
        self.port = _free_port()
        self._open: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        srv = socket.socket()
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", self.port))
        srv.listen(64)
        srv.settimeout(0.05)
        self._stop.clear()
        self._thread = threading.Thread(target=self._accept, args=(srv,), daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            socks, self._open = list(self._open), set()
        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def _accept(self, srv: socket.socket) -> None:
        with srv:
            while not self._stop.is_set():
                try:
                    client, _ = srv.accept()
                except TimeoutError:
                    continue
                client.settimeout(None)
                try:
                    upstream = socket.create_connection(("127.0.0.1", self.target))
                except OSError:
                    client.close()
                    continue
                with self._lock:
                    self._open |= {client, upstream}
                for a, b in ((client, upstream), (upstream, client)):
                    threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(a: socket.socket, b: socket.socket) -> None:
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        with contextlib.suppress(OSError):
            b.shutdown(socket.SHUT_WR)


@contextlib.contextmanager
def _open_stack(kind: str, data_dir: Path, *, broker_url: str | None = None) -> Iterator[Stack]:
    """A migrated stack (as conftest's `stack`) with FAST's job timings, on SQLite + huey-SQLite
    or PostgreSQL + the given Redis."""
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings

    pg = _pg_create() if kind == "postgres" else None
    settings = Settings(
        data_dir=data_dir,
        admin_token=ADMIN,
        queue_name=f"dlolab-faults-{uuid.uuid4().hex[:8]}",
        database_url=f"postgresql+psycopg2://postgres@127.0.0.1:5432/{pg}" if pg else None,
        broker_url=broker_url if pg else None,
        **FAST,
    )
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    try:
        with TestClient(create_app(settings, runtime=runtime)) as client:
            env = _stack_env(settings) | WORKER_ENV | {"DLOLAB_TEST_JOB_KINDS": "1"}
            yield Stack(kind=kind, settings=settings, runtime=runtime, client=client, env=env)
    finally:
        runtime.engine.dispose()
        if pg:
            _pg_drop(pg)


@pytest.fixture(scope="module")
def redis_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RedisServer]:
    server = RedisServer(tmp_path_factory.mktemp("redis"))
    server.start(persist=False)
    yield server
    server.kill()


@pytest.fixture(scope="module", params=["sqlite", "postgres"])
def fstack(
    request: pytest.FixtureRequest,
    tmp_path_factory: pytest.TempPathFactory,
    redis_server: RedisServer,
) -> Iterator[Stack]:
    with _open_stack(
        request.param,
        tmp_path_factory.mktemp(f"faults-{request.param}"),
        broker_url=redis_server.url,
    ) as stack:
        yield stack


@pytest.fixture(scope="module")
def pg_stack(
    tmp_path_factory: pytest.TempPathFactory, redis_server: RedisServer
) -> Iterator[Stack]:
    with _open_stack(
        "postgres", tmp_path_factory.mktemp("faults-redis"), broker_url=redis_server.url
    ) as stack:
        yield stack


class Logs:
    """A worker's stderr, read as it comes (a full pipe would stall the worker)."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stderr is not None
        for raw in proc.stderr:
            self.lines.append(raw.decode(errors="replace").rstrip())

    def wait_for(self, *needles: str, timeout: float = 60.0) -> str:
        deadline = time.time() + timeout
        while time.time() < deadline:
            for line in list(self.lines):
                if all(n in line for n in needles):
                    return line
            time.sleep(0.1)
        raise AssertionError(f"no log line with {needles}: {self.lines[-20:]}")


def _worker(stack: Stack, **env: str) -> tuple[subprocess.Popen[bytes], Logs]:
    proc = stack.start_consumer(**env)
    return proc, Logs(proc)


def _scene_project(stack: Stack, name: str) -> int:
    from backend.demo import create_scene_project
    from workers.synth.scene import make_scene

    scene = make_scene(5, n_dlos=2, n_views=8, image_size=(480, 270), operator_error_m=0.002)
    with stack.runtime.session_factory() as s:
        return create_scene_project(s, stack.settings, scene, name=name)


def _masks(stack: Stack, pid: int) -> list[tuple[Any, ...]]:
    """The project's masks as (image, instance, annotation, RLE counts, job) rows."""
    from backend.orm import Mask

    with stack.runtime.session_factory() as s:
        return sorted(
            (m.image_id, m.instance_id, m.annotation_id, str(m.rle["counts"]), m.job_id)
            for m in s.execute(select(Mask).where(Mask.project_id == pid)).scalars()
        )


def _reference_masks(stack: Stack, pid: int) -> list[tuple[Any, ...]]:
    """The masks an undisturbed label job makes (in a worker: the same torch threads as the
    faulted job's), without their job id."""
    job = stack.wait_job(_submit_label(stack, pid), timeout=180)
    assert job["status"] == "succeeded", job
    return [m[:4] for m in _masks(stack, pid)]


def _assert_one_set(stack: Stack, pid: int, jid: int, reference: list[tuple[Any, ...]]) -> None:
    """Exactly one mask per image and instance (or annotation), all the job's, the same as an
    undisturbed run's."""
    masks = _masks(stack, pid)
    per_source = Counter(m[:3] for m in masks)
    assert max(per_source.values()) == 1, [k for k, n in per_source.items() if n > 1]
    assert {m[4] for m in masks} == {jid}
    assert [m[:4] for m in masks] == reference


def _submit_label(stack: Stack, pid: int) -> int:
    r = stack.client.post(
        f"{API}/projects/{pid}/jobs",
        json={"kind": "label", "correction": "cnn"},
        headers=stack.admin,
    )
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _job_row(stack: Stack, jid: int) -> Any:
    from backend.orm import Job

    with stack.runtime.session_factory() as s:
        return s.execute(select(Job.__table__).where(Job.id == jid)).one()


def _wait_mid_job(stack: Stack, jid: int, *, attempt: int = 1, timeout: float = 120.0) -> None:
    """Until the job runs this attempt and has made some progress (not yet done)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        row = _job_row(stack, jid)
        assert row.status in ("queued", "running"), f"job ended before the fault: {row}"
        if row.status == "running" and row.attempts == attempt and row.progress > 0:
            return
        time.sleep(0.03)
    raise AssertionError(f"job {jid} never ran attempt {attempt}")


def _kill_mid_job_then_rescue(stack: Stack, pid: int, **env: str) -> None:
    """Label the project once undisturbed (the reference), then again: SIGKILL the worker
    mid-job; the rescuer (started while the job ran, idle: no message waits for it) reaps and
    retries it. The job succeeds once, with exactly the reference's masks."""
    victim, _ = _worker(stack, **env)
    rescuer = None
    try:
        reference = _reference_masks(stack, pid)
        jid = _submit_label(stack, pid)
        _wait_mid_job(stack, jid)
        rescuer, _ = _worker(stack, **env)
        _wait_mid_job(stack, jid)  # (still the victim's first attempt)
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        job = stack.wait_job(jid, timeout=180)
    finally:
        stop_process(victim)
        if rescuer is not None:
            stop_process(rescuer)
    assert job["status"] == "succeeded" and job["attempts"] == 2, job
    _assert_one_set(stack, pid, jid, reference)


def test_a_worker_killed_mid_label_job_completes_it_once(fstack):
    """SIGKILL the only busy worker mid label job: another worker's reaper retries it, and it
    succeeds once, with exactly one set of masks, the same as an undisturbed run's."""
    _kill_mid_job_then_rescue(fstack, _scene_project(fstack, "kill"))


def test_a_worker_killed_mid_chunked_label_job_completes_it_once(pg_stack):
    """The same with the job fanned out in chunks of 3 images (Redis queue, PostgreSQL): the
    dead worker's job and chunks are retried, and the masks are one set, the reference's."""
    pid = _scene_project(pg_stack, "kill-chunks")
    _kill_mid_job_then_rescue(pg_stack, pid, DLOLAB_LABEL_CHUNK_IMAGES="3")


def _holds_no_lock(stack: Stack, jid: int) -> bool:
    """Whether another connection can write now (a stopped worker holds no write lock: SQLite's
    database lock, or PostgreSQL's lock on the job's row)."""
    if stack.kind == "sqlite":
        conn = sqlite3.connect(stack.settings.data_dir / "dlolab.db", timeout=0.3)
        try:
            conn.execute("BEGIN IMMEDIATE")
            conn.execute("ROLLBACK")
            return True
        except sqlite3.OperationalError:
            return False
        finally:
            conn.close()
    import psycopg2

    conn = psycopg2.connect(stack.settings.database_url.replace("+psycopg2", ""))
    try:
        with conn.cursor() as cur:
            cur.execute("SELECT id FROM jobs WHERE id = %s FOR UPDATE NOWAIT", (jid,))
        return True
    except psycopg2.errors.LockNotAvailable:
        return False
    finally:
        conn.rollback()
        conn.close()


def _pause(proc: subprocess.Popen[bytes], stack: Stack, jid: int) -> None:
    """SIGSTOP the worker at a moment it holds no database lock (a process stopped inside a
    transaction would hold it up to the resume: not the fault under test)."""
    for _ in range(50):
        os.kill(proc.pid, signal.SIGSTOP)
        if _holds_no_lock(stack, jid):
            return
        os.kill(proc.pid, signal.SIGCONT)
        time.sleep(0.02)
    raise AssertionError("the worker held a lock whenever it was stopped")


def test_a_worker_stopped_past_the_stale_time_then_resumed_leaves_the_retry_standing(fstack):
    """SIGSTOP a worker mid label job for longer than job_stale_s: a second worker retries and
    finishes it. SIGCONT the first: it finds the job is no longer its own and writes nothing
    (status, result, attempts and masks stay the retry's)."""
    pid = _scene_project(fstack, "stop")
    first, first_logs = _worker(fstack)
    second = None
    try:
        reference = _reference_masks(fstack, pid)
        jid = _submit_label(fstack, pid)
        _wait_mid_job(fstack, jid)
        second, _ = _worker(fstack)  # (idle until the reaper re-queues the job)
        _wait_mid_job(fstack, jid)
        _pause(first, fstack, jid)
        job = fstack.wait_job(jid, timeout=180)
        assert job["status"] == "succeeded" and job["attempts"] == 2, job
        row, masks = _job_row(fstack, jid), _masks(fstack, pid)
        os.kill(first.pid, signal.SIGCONT)
        # the resumed attempt sees it lost the job (its heartbeat or its next write), and ends
        first_logs.wait_for(f"job_id={jid}", "attempt=1", "job.lost_dropped", timeout=90)
        assert _job_row(fstack, jid) == row
        assert _masks(fstack, pid) == masks
        assert fstack.client.get(f"{API}/jobs/{jid}", headers=fstack.admin).json() == job
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(first.pid, signal.SIGCONT)
        stop_process(first)
        if second is not None:
            stop_process(second)
    _assert_one_set(fstack, pid, jid, reference)


@pytest.mark.parametrize("persist", [False, True], ids=["no-persistence", "aof"])
def test_redis_restarted_under_a_running_job(pg_stack, redis_server, persist):
    """Redis (our own, on its own port) crashes and restarts while a label job runs and a sleep
    job waits for the one worker. Both complete: the worker reconnects, and a message the
    restart lost (no persistence) is resent by the reaper. While Redis is down a new job gets
    a 503 naming the queue."""
    redis_server.restart(persist=persist)
    pid = _scene_project(pg_stack, f"redis-{persist}")
    worker, logs = _worker(pg_stack)
    try:
        jid = _submit_label(pg_stack, pid)
        r = pg_stack.client.post(
            f"{API}/projects/{pid}/jobs",
            json={"kind": "sleep", "seconds": 0.2, "steps": 2},
            headers=pg_stack.admin,
        )
        assert r.status_code == 202, r.text
        waiting = r.json()["id"]
        _wait_mid_job(pg_stack, jid)
        redis_server.kill()
        r = pg_stack.client.post(
            f"{API}/projects/{pid}/jobs", json={"kind": "sleep"}, headers=pg_stack.admin
        )
        assert r.status_code == 503 and "queue is unavailable" in r.json()["detail"], r.text
        time.sleep(1.0)
        redis_server.start(persist=persist)
        job = pg_stack.wait_job(jid, timeout=180)
        assert job["status"] == "succeeded" and job["attempts"] == 1, job
        after = pg_stack.wait_job(waiting, timeout=120)
        assert after["status"] == "succeeded", after
        if not persist:
            logs.wait_for("job.resent", f"job_id={waiting}", timeout=5)
    finally:
        stop_process(worker)
    masks = _masks(pg_stack, pid)
    assert masks and max(Counter(m[:3] for m in masks).values()) == 1
    assert {m[4] for m in masks} == {jid}


def test_postgresql_away_for_5_s_gives_503_then_recovers(tmp_path):
    """The API and a worker reach PostgreSQL through a TCP proxy, which goes away for 5 s
    (live connections dropped, new ones refused) while the worker runs a job. Meanwhile every
    request gets 503 'database unavailable: ...' with Retry-After; then the same app serves
    again and the job finishes in its first attempt: no restart of anything."""
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings

    pg = _pg_create()
    proxy = TcpProxy(5432)
    proxy.start()
    # (stale after 8 s: a 5 s outage is not a dead worker)
    timing = FAST | dict(job_heartbeat_s=0.5, db_busy_timeout_s=2.0, job_stale_s=8.0)
    settings = Settings(
        data_dir=tmp_path,
        admin_token=ADMIN,
        queue_name=f"dlolab-pg-away-{uuid.uuid4().hex[:8]}",
        database_url=f"postgresql+psycopg2://postgres@127.0.0.1:{proxy.port}/{pg}",
        **timing,
    )
    runtime = build_runtime(settings)
    h = {"Authorization": f"Bearer {ADMIN}"}
    worker = None
    try:
        upgrade(settings, engine=runtime.engine)
        with TestClient(create_app(settings, runtime=runtime)) as c:
            env = _stack_env(settings) | WORKER_ENV | {"DLOLAB_TEST_JOB_KINDS": "1"}
            stack = Stack(kind="postgres", settings=settings, runtime=runtime, client=c, env=env)
            worker, _ = _worker(stack)
            r = c.post(f"{API}/projects", json={"name": "before"}, headers=h)
            assert r.status_code == 201, r.text
            r = c.post(
                f"{API}/projects/{r.json()['id']}/jobs",
                json={"kind": "sleep", "seconds": 8, "steps": 40},
                headers=h,
            )
            jid = r.json()["id"]
            _wait_mid_job(stack, jid)
            proxy.stop()
            t0, answers = time.time(), []
            while time.time() - t0 < 5.0:
                answers.append(c.get(f"{API}/projects", headers=h))
                answers.append(c.post(f"{API}/projects", json={"name": "during"}, headers=h))
                answers.append(c.get(f"{API}/jobs/{jid}", headers=h))
                time.sleep(0.2)
            assert c.get(f"{API}/health").status_code == 503
            proxy.start()
            assert len(answers) >= 15
            for r in answers:
                assert r.status_code == 503, r.text
                assert r.json()["detail"].startswith("database unavailable: "), r.text
                assert r.headers["Retry-After"].isdigit()
            r = c.get(f"{API}/projects", headers=h)
            assert r.status_code == 200, r.text
            assert [p["name"] for p in r.json()["items"]] == ["before"]
            assert c.post(f"{API}/projects", json={"name": "after"}, headers=h).status_code == 201
            assert c.get(f"{API}/health").status_code == 200
            job = stack.wait_job(jid, timeout=60)
            assert job["status"] == "succeeded" and job["attempts"] == 1, job
    finally:
        if worker is not None:
            stop_process(worker)
        proxy.stop()
        runtime.engine.dispose()
        _pg_drop(pg)


def test_sqlite_locked_past_the_busy_timeout_gives_503(tmp_path):
    """Another writer holds SQLite's write lock longer than db_busy_timeout_s: a write gets 503
    'database unavailable: database is locked' (not a 500), and succeeds once the lock goes."""
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings

    settings = Settings(data_dir=tmp_path, admin_token=ADMIN, queue_name="locked", **FAST)
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    h = {"Authorization": f"Bearer {ADMIN}"}
    holder = sqlite3.connect(tmp_path / "dlolab.db", isolation_level=None)
    try:
        with TestClient(create_app(settings, runtime=runtime)) as c:
            holder.execute("BEGIN IMMEDIATE")
            r = c.post(f"{API}/projects", json={"name": "locked"}, headers=h)
            assert r.status_code == 503, r.text
            assert r.json()["detail"] == "database unavailable: database is locked"
            assert c.get(f"{API}/projects", headers=h).status_code == 200  # reads go on
            holder.execute("ROLLBACK")
            assert c.post(f"{API}/projects", json={"name": "free"}, headers=h).status_code == 201
    finally:
        holder.close()
        runtime.engine.dispose()


def test_an_instance_and_an_annotation_deleted_while_a_label_job_runs_are_skipped(
    fstack, monkeypatch
):
    """Deleted after the job read them, before it wrote: the job succeeds, its result names
    what it skipped, and it writes the masks of the rest (no foreign-key failure)."""
    import numpy as np

    from backend.jobs import label
    from backend.jobs.runner import run_here
    from backend.orm import Annotation, Image, Instance

    pid = _scene_project(fstack, "deleted")
    with fstack.runtime.session_factory.begin() as s:
        image = s.execute(select(Image).where(Image.project_id == pid).order_by(Image.id)).scalar()
        ann = Annotation(
            project_id=pid,
            image_id=image.id,
            category="cable",
            width_px=6.0,
            points=np.linspace([40, 40], [300, 200], 8).tolist(),
        )
        s.add(ann)
        s.flush()
        ann_id = ann.id
        inst_ids = sorted(
            s.execute(select(Instance.id).where(Instance.project_id == pid)).scalars()
        )
    plan_views = label.plan_views

    def plan_then_delete(run):
        plan = plan_views(run)
        r1 = fstack.client.delete(
            f"{API}/projects/{pid}/instances/{inst_ids[0]}", headers=fstack.admin
        )
        r2 = fstack.client.delete(
            f"{API}/projects/{pid}/annotations/{ann_id}", headers=fstack.admin
        )
        assert r1.status_code == r2.status_code == 204, (r1.text, r2.text)
        return plan

    monkeypatch.setattr(label, "plan_views", plan_then_delete)
    job = run_here(fstack.runtime, pid, {"kind": "label", "correction": "none"})
    assert job.status == "succeeded", job.error
    assert job.result["skipped"] == {"instances": [inst_ids[0]], "annotations": [ann_id]}
    masks = _masks(fstack, pid)
    assert {m[1] for m in masks} == set(inst_ids[1:]) and job.result["masks"] == len(masks)
    assert all(m[2] is None for m in masks)
