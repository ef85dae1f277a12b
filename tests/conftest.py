"""Shared fixtures: services on temporary databases (SQLite and PostgreSQL), real huey consumers."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
PEERDATA = Path(os.environ.get("DLOLAB_PEERDATA", REPO.parent / "shared" / "peerdata"))
PG_ADMIN_DSN = os.environ.get("DLOLAB_TEST_PG", "postgresql://postgres@127.0.0.1:5432/postgres")
REDIS_URL = os.environ.get("DLOLAB_TEST_REDIS", "redis://127.0.0.1:6379/15")
ADMIN = "test-admin-token"


def _pg_create() -> str:
    import psycopg2

    name = f"dlolab_test_{uuid.uuid4().hex[:12]}"
    conn = psycopg2.connect(PG_ADMIN_DSN)
    conn.autocommit = True
    with conn.cursor() as cur:
        cur.execute(f'CREATE DATABASE "{name}"')
    conn.close()
    return name


def _pg_drop(name: str) -> None:
    import psycopg2

    conn = psycopg2.connect(PG_ADMIN_DSN)
    conn.autocommit = True
    with conn.cursor() as cur:
        cur.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    conn.close()


@dataclass
class Stack:
    """One service stack on a fresh database: settings, runtime, client, consumer control."""

    kind: str
    settings: Any
    runtime: Any
    client: Any
    env: dict[str, str]

    @property
    def admin(self) -> dict[str, str]:
        """Headers of the admin token."""
        return {"Authorization": f"Bearer {ADMIN}"}

    def start_consumer(self, **overrides: str) -> subprocess.Popen[bytes]:
        """A real huey consumer process on this stack's database and queue."""
        env = dict(self.env, **overrides)
        return subprocess.Popen(
            [sys.executable, "-m", "backend.worker"],
            cwd=REPO,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )

    def wait_job(
        self,
        job_id: int,
        *,
        until: tuple[str, ...] = ("succeeded", "failed", "cancelled"),
        timeout: float = 120.0,
        headers: dict[str, str] | None = None,
    ) -> dict[str, Any]:
        """Poll GET /jobs/{id} until its status is in `until`."""
        deadline = time.time() + timeout
        while True:
            job = self.client.get(f"/api/v1/jobs/{job_id}", headers=headers or self.admin).json()
            if job["status"] in until:
                return job
            if time.time() > deadline:
                raise AssertionError(f"job {job_id} still {job['status']}: {job}")
            time.sleep(0.2)


def _stack_env(settings: Any) -> dict[str, str]:
    env = {
        k: v for k, v in os.environ.items() if not k.startswith("DLOLAB_") and k != "DATABASE_URL"
    }
    env.update(
        {
            "DLOLAB_DATA_DIR": str(settings.data_dir),
            "DLOLAB_ADMIN_TOKEN": ADMIN,
            "DLOLAB_QUEUE_NAME": settings.queue_name,
            "DLOLAB_JOB_HEARTBEAT_S": str(settings.job_heartbeat_s),
            "DLOLAB_JOB_STALE_S": str(settings.job_stale_s),
            "DLOLAB_DB_BUSY_TIMEOUT_S": str(settings.db_busy_timeout_s),
            "DLOLAB_TEST_JOB_KINDS": "1" if settings.test_job_kinds else "0",
            "DLOLAB_REAPER_INTERVAL_S": str(settings.reaper_interval_s),
            "PYTHONPATH": str(REPO),
        }
    )
    if settings.database_url:
        env["DATABASE_URL"] = settings.database_url
    if settings.broker_url:
        env["DLOLAB_BROKER_URL"] = settings.broker_url
    return env


@pytest.fixture(scope="module", params=["sqlite", "postgres"])
def stack(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Stack]:
    """A migrated service on SQLite + huey-SQLite, or PostgreSQL + huey-Redis (both for real)."""
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings

    data_dir = tmp_path_factory.mktemp(f"data-{request.param}")
    queue = f"dlolab-test-{uuid.uuid4().hex[:8]}"
    common = dict(
        data_dir=data_dir,
        admin_token=ADMIN,
        queue_name=queue,
        job_heartbeat_s=0.5,
        # job_stale_s must outlast the busy timeout + 2 heartbeats (Settings checks it): short
        # ones, so that the retry tests do not wait long
        db_busy_timeout_s=3.0,
        job_stale_s=5.0,
        reaper_interval_s=0.5,
        test_job_kinds=True,
    )
    pg_name = None
    if request.param == "postgres":
        pg_name = _pg_create()
        settings = Settings(
            database_url=f"postgresql+psycopg2://postgres@127.0.0.1:5432/{pg_name}",
            broker_url=REDIS_URL,
            **common,
        )
    else:
        settings = Settings(**common)
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    app = create_app(settings, runtime=runtime)
    with TestClient(app) as client:
        yield Stack(
            kind=request.param,
            settings=settings,
            runtime=runtime,
            client=client,
            env=_stack_env(settings),
        )
    if request.param == "postgres":
        try:
            runtime.huey.storage.flush_queue()
        except Exception:  # noqa: BLE001
            pass
    runtime.engine.dispose()
    if pg_name:
        _pg_drop(pg_name)


@pytest.fixture(scope="module")
def consumer(stack: Stack) -> Iterator[subprocess.Popen[bytes]]:
    """One running consumer for the module's stack."""
    proc = stack.start_consumer()
    yield proc
    stop_process(proc)


def stop_process(proc: subprocess.Popen[bytes]) -> None:
    """Stop a child process: SIGINT, then kill."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def make_user(stack: Stack, name: str, role: str = "annotator") -> tuple[dict[str, str], int]:
    """Create a user (unique name); returns the auth headers of their token and their id."""
    r = stack.client.post(
        "/api/v1/users",
        json={"name": f"{name}-{uuid.uuid4().hex[:6]}", "role": role},
        headers=stack.admin,
    )
    assert r.status_code == 201, r.text
    body = r.json()
    return {"Authorization": f"Bearer {body['token']}"}, body["id"]


def _exif_jpeg(image: Any, orientation: int, *, order: str = "MM") -> bytes:
    """A JPEG of `image` (H, W, 3) BGR uint8 with an EXIF APP1 whose IFD0 holds one tag,
    orientation (0x0112), in byte order "MM" or "II" (as phones and cameras write them)."""
    import struct

    import cv2

    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    e = ">" if order == "MM" else "<"
    head = b"MM\x00*" if order == "MM" else b"II*\x00"
    tiff = (
        head
        + struct.pack(e + "I", 8)
        + struct.pack(e + "H", 1)
        + struct.pack(e + "HHI", 0x0112, 3, 1)
        + struct.pack(e + "H", orientation)
        + b"\x00\x00"
        + struct.pack(e + "I", 0)
    )
    app1 = b"Exif\x00\x00" + tiff
    data = buf.tobytes()
    return data[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + data[2:]


SHIPPED_WEIGHTS = (
    REPO / "models" / "weights" / "corrector.pt",
    REPO / "models" / "weights" / "corrector.json",
    REPO / "models" / "weights" / "dynamics.pt",
    REPO / "models" / "weights" / "dynamics.json",
)


@pytest.fixture(scope="session")
def shipped_weights() -> None:
    """The trained weights are in git (models/weights/): a test that needs them fails, never
    skips, where one is missing."""
    missing = [str(p.relative_to(REPO)) for p in SHIPPED_WEIGHTS if not p.is_file()]
    assert not missing, f"shipped weights missing (they are in git): {missing}"


@pytest.fixture()
def exif_jpeg() -> Any:
    """`_exif_jpeg`: JPEG bytes with an EXIF orientation tag."""
    return _exif_jpeg
