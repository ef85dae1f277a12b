"""Job lifecycle with a real huey consumer on both storages: progress, cancel, a killed worker."""

from __future__ import annotations

import signal
import time

import pytest

from tests.conftest import make_user, stop_process

API = "/api/v1"


def _project(stack, headers=None) -> int:
    r = stack.client.post(f"{API}/projects", json={"name": "jobs"}, headers=headers or stack.admin)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_job_runs_with_progress(stack, consumer):
    pid = _project(stack)
    r = stack.client.post(
        f"{API}/projects/{pid}/jobs",
        json={"kind": "sleep", "seconds": 1.0, "steps": 5},
        headers=stack.admin,
    )
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["status"] == "queued"
    seen = set()
    deadline = time.time() + 60
    while time.time() < deadline:
        j = stack.client.get(f"{API}/jobs/{job['id']}", headers=stack.admin).json()
        seen.add(round(j["progress"], 1))
        if j["status"] == "succeeded":
            break
        time.sleep(0.05)
    assert j["status"] == "succeeded", j
    assert j["progress"] == 1.0 and j["result"]["steps"] == 5 and j["attempts"] == 1
    assert any(0 < p < 1 for p in seen), seen  # progress was visible while running
    listing = stack.client.get(f"{API}/projects/{pid}/jobs", headers=stack.admin).json()
    assert [x["id"] for x in listing["items"]] == [job["id"]]


def test_cancel_running_job(stack, consumer):
    pid = _project(stack)
    jid = stack.client.post(
        f"{API}/projects/{pid}/jobs",
        json={"kind": "sleep", "seconds": 30, "steps": 300},
        headers=stack.admin,
    ).json()["id"]
    stack.wait_job(jid, until=("running",))
    r = stack.client.post(f"{API}/jobs/{jid}/cancel", headers=stack.admin)
    assert r.status_code == 200
    job = stack.wait_job(jid, timeout=30)
    assert job["status"] == "cancelled"
    assert stack.client.post(f"{API}/jobs/{jid}/cancel", headers=stack.admin).status_code == 409


def test_bad_job_requests(stack):
    pid = _project(stack)
    c = stack.client
    r = c.post(f"{API}/projects/{pid}/jobs", json={"kind": "teleport"}, headers=stack.admin)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "kind"]
    r = c.post(
        f"{API}/projects/{pid}/jobs", json={"kind": "sleep", "seconds": -1}, headers=stack.admin
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "seconds"
    for bad in (-1, 6, "two"):
        r = c.post(
            f"{API}/projects/{pid}/jobs",
            json={"kind": "label", "refine_extra_rounds": bad},
            headers=stack.admin,
        )
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "refine_extra_rounds"
    assert c.get(f"{API}/jobs/999999", headers=stack.admin).status_code == 404
    # a label job of images that are not the project's: refused, no job row
    r = c.post(
        f"{API}/projects/{pid}/jobs",
        json={"kind": "label", "image_ids": [999998, 999999]},
        headers=stack.admin,
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "image_ids"]
    assert "999998, 999999" in r.json()["detail"][0]["msg"]
    assert c.get(f"{API}/projects/{pid}/jobs", headers=stack.admin).json()["total"] == 0


def test_other_users_jobs_are_hidden(stack):
    alice, _ = make_user(stack, "ja")
    bob, _ = make_user(stack, "jb")
    pid = _project(stack, alice)
    jid = stack.client.post(
        f"{API}/projects/{pid}/jobs", json={"kind": "sleep", "seconds": 0}, headers=alice
    ).json()["id"]
    assert stack.client.get(f"{API}/jobs/{jid}", headers=bob).status_code == 404
    assert stack.client.get(f"{API}/projects/{pid}/jobs", headers=bob).status_code == 404
    assert stack.client.post(f"{API}/jobs/{jid}/cancel", headers=bob).status_code == 404


def test_killed_worker_job_is_retried_then_succeeds(stack, consumer):
    # Stop the shared consumer so the one we kill is the only one taking work.
    stop_process(consumer)
    pid = _project(stack)
    victim = stack.start_consumer()
    try:
        jid = stack.client.post(
            f"{API}/projects/{pid}/jobs",
            json={"kind": "sleep", "seconds": 4, "steps": 40},
            headers=stack.admin,
        ).json()["id"]
        stack.wait_job(jid, until=("running",), timeout=60)
        time.sleep(0.5)
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        # The row still says running: nobody told it the worker died.
        assert (
            stack.client.get(f"{API}/jobs/{jid}", headers=stack.admin).json()["status"] == "running"
        )
        rescuer = stack.start_consumer()
        try:
            job = stack.wait_job(jid, timeout=90)
        finally:
            stop_process(rescuer)
        assert job["status"] == "succeeded", job
        assert job["attempts"] == 2 and job["result"]["attempt"] == 2
    finally:
        stop_process(victim)


def _wait_attempt(stack, jid, attempt, timeout=60.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        job = stack.client.get(f"{API}/jobs/{jid}", headers=stack.admin).json()
        if job["status"] == "running" and job["attempts"] == attempt:
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {jid} never ran attempt {attempt}: {job}")


def test_job_fails_with_reason_after_bounded_retries(stack):
    pid = _project(stack)
    jid = stack.client.post(
        f"{API}/projects/{pid}/jobs",
        json={"kind": "sleep", "seconds": 60, "steps": 600},
        headers=stack.admin,
    ).json()["id"]
    # Every consumer dies mid-job; the next one's reaper re-queues it until max_attempts.
    for attempt in range(1, stack.settings.job_max_attempts + 1):
        worker = stack.start_consumer()
        try:
            _wait_attempt(stack, jid, attempt)
        finally:
            worker.send_signal(signal.SIGKILL)
            worker.wait()
    last = stack.start_consumer()
    try:
        job = stack.wait_job(jid, timeout=60)
    finally:
        stop_process(last)
    assert job["status"] == "failed", job
    assert "heartbeat" in job["error"] and "gave up after 3 attempts" in job["error"]
    assert job["attempts"] == stack.settings.job_max_attempts


def test_progress_is_written_at_most_every_interval_and_a_cancel_is_seen_at_once(
    tmp_path, monkeypatch
):
    """Each progress write is a commit: a burst of calls writes the first and the last (1.0)
    only, yet the call after a cancellation raises."""
    from sqlalchemy import update

    from backend.jobs import runner
    from backend.migrate import upgrade
    from backend.orm import Job
    from backend.runtime import build_runtime
    from backend.settings import Settings

    settings = Settings(data_dir=tmp_path, queue_name="progress")
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    written: list[float] = []

    def handler(ctx):
        for i in range(50):
            ctx.progress(i / 50, f"step {i}")
            with runtime.session_factory() as s:
                written.append(s.get(Job, ctx.job_id).progress)
        ctx.progress(1.0, "done")
        with runtime.session_factory() as s:
            written.append(s.get(Job, ctx.job_id).progress)
        with runtime.session_factory.begin() as s:
            s.execute(update(Job).where(Job.id == ctx.job_id).values(cancel_requested=True))
        ctx.progress(0.5, "after the cancel")  # (within the interval: not written)
        raise AssertionError("a cancelled job went on")

    monkeypatch.setitem(runner.HANDLERS, "burst", handler)
    monkeypatch.setattr(runner, "PROGRESS_INTERVAL_S", 60.0)
    job = runner.run_here(runtime, None, {"kind": "burst"})
    assert job.status == "cancelled", job.error
    assert set(written[:50]) == {0.0} and written[50] == 1.0
    runtime.engine.dispose()


def test_sleep_is_a_test_only_kind(tmp_path):
    """Without DLOLAB_TEST_JOB_KINDS, `sleep` is refused with a 422 naming the kinds there are,
    and the schema does not offer it."""
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.jobs.kinds import PROJECT_JOB_KINDS
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings

    settings = Settings(data_dir=tmp_path, admin_token="t" * 40, queue_name="public-kinds")
    assert settings.test_job_kinds is False
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    headers = {"Authorization": f"Bearer {'t' * 40}"}
    with TestClient(create_app(settings, runtime=runtime)) as c:
        pid = c.post(f"{API}/projects", json={"name": "p"}, headers=headers).json()["id"]
        r = c.post(f"{API}/projects/{pid}/jobs", json={"kind": "sleep"}, headers=headers)
        assert r.status_code == 422, r.text
        err = r.json()["detail"][0]
        assert err["loc"] == ["body", "kind"]
        public = str(sorted(PROJECT_JOB_KINDS))  # the kinds a client may submit, named
        assert "'sleep'" in err["msg"] and public in err["msg"] and "sleep" not in public
        assert c.get(f"{API}/projects/{pid}/jobs", headers=headers).json()["total"] == 0
        schema = c.get("/openapi.json")
        assert '"sleep"' not in schema.text
        # the schema offers exactly the kinds a client may submit
        kind = schema.json()["components"]["schemas"]["JobCreate"]["properties"]["kind"]
        assert kind["enum"] == sorted(PROJECT_JOB_KINDS)
    runtime.engine.dispose()


def test_a_job_committed_but_never_enqueued_is_sent_by_the_reaper(stack):
    """A crash between the commit and the enqueue leaves a queued row with no message
    (enqueued_at NULL): a worker's reaper sends it, and it runs once."""
    from backend.orm import Job

    pid = _project(stack)
    params = {"kind": "sleep", "seconds": 0.2, "steps": 2}
    with stack.runtime.session_factory.begin() as s:
        job = Job(kind="sleep", project_id=pid, status="queued", params=params)
        s.add(job)
        s.flush()
        jid = job.id
    worker = stack.start_consumer()
    try:
        job = stack.wait_job(jid, timeout=60)
    finally:
        stop_process(worker)
    assert job["status"] == "succeeded" and job["attempts"] == 1, job
    with stack.runtime.session_factory() as s:
        assert s.get_one(Job, jid).enqueued_at is not None


def _fence_runtimes(tmp_path, kind):
    """Two runtimes on one fresh database (SQLite or PostgreSQL): `slow` beats rarely (its
    worker looks stalled), `quick` reaps after 1 s."""
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings
    from tests.conftest import _pg_create

    pg = _pg_create() if kind == "postgres" else None
    url = f"postgresql+psycopg2://postgres@127.0.0.1:5432/{pg}" if pg else None
    common = dict(data_dir=tmp_path, database_url=url, db_busy_timeout_s=0.5)
    slow = Settings(queue_name="fence-slow", job_heartbeat_s=30, job_stale_s=90, **common)
    quick = Settings(queue_name="fence-quick", job_heartbeat_s=0.2, job_stale_s=1.0, **common)
    runtimes = build_runtime(slow), build_runtime(quick)
    upgrade(slow, engine=runtimes[0].engine)
    return runtimes, pg


@pytest.mark.parametrize("kind", ["sqlite", "postgres"])
def test_a_reaped_attempt_that_comes_back_changes_nothing(tmp_path, monkeypatch, kind):
    """Attempt 1 stalls (no heartbeat) and is reaped; attempt 2 claims the job. Attempt 1
    resumes while attempt 2 runs: its fenced write is refused and its finish changes nothing;
    then attempt 2 finishes, and the row says what attempt 2 did."""
    import threading

    from sqlalchemy import select

    from backend.jobs import runner
    from backend.jobs.context import JobLost
    from backend.orm import Job
    from tests.conftest import _pg_drop

    (slow, quick), pg = _fence_runtimes(tmp_path, kind)
    resume, started, second_running, first_done = (threading.Event() for _ in range(4))
    seen: dict[str, object] = {}

    def handler(ctx):
        if ctx.attempt == 2:
            second_running.set()
            first_done.wait(60)
            return {"by": 2}
        started.set()
        resume.wait(60)
        with ctx.runtime.session_factory.begin() as s:
            seen["owner"] = ctx.still_owner(s)
        try:
            with ctx.runtime.session_factory.begin() as s:
                ctx.fenced(s)
                s.execute(
                    Job.__table__.update()
                    .where(Job.id == ctx.job_id)
                    .values(message="written by attempt 1")
                )
        except JobLost as exc:
            seen["lost"] = str(exc)
        return {"by": 1}

    def row(jid):
        with quick.session_factory() as s:
            return s.execute(select(Job.__table__).where(Job.id == jid)).one()

    monkeypatch.setitem(runner.HANDLERS, "fence", handler)
    threads: list[threading.Thread] = []
    try:
        with slow.session_factory.begin() as s:
            job = Job(kind="fence", status="queued", params={}, max_attempts=3)
            s.add(job)
            s.flush()
            jid = job.id
        threads.append(threading.Thread(target=runner.execute_job, args=(slow, jid)))
        threads[0].start()
        assert started.wait(30)
        deadline = time.time() + 30
        while not runner.reap_stale_jobs(quick):
            assert time.time() < deadline, "the stalled attempt was never reaped"
            time.sleep(0.2)
        # attempt 2 (the reaper's message is not consumed here: this thread claims the job)
        threads.append(threading.Thread(target=runner.execute_job, args=(quick, jid)))
        threads[1].start()
        assert second_running.wait(30)
        before = row(jid)
        resume.set()
        threads[0].join(30)
        late = row(jid)
        assert late.status == "running" and late.attempts == 2 and late.result == {}
        assert late.message == before.message != "written by attempt 1"
        assert late.finished_at is None
        assert seen["owner"] is False and "attempt 1" in str(seen["lost"])
        first_done.set()
        threads[1].join(30)
        final = row(jid)
        assert final.status == "succeeded" and final.result == {"by": 2} and final.attempts == 2
    finally:
        resume.set()
        first_done.set()
        for t in threads:
            t.join(30)
        slow.engine.dispose()
        quick.engine.dispose()
        if pg:
            _pg_drop(pg)
