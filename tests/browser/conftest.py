"""Browser-test fixtures: a real uvicorn server (thread) + worker process, and system Chromium."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
ADMIN = "browser-admin-token"
CHROMIUM = os.environ.get("DLOLAB_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


@dataclass
class Server:
    """A live dlolab API on 127.0.0.1:port serving frontend/ at /."""

    url: str
    settings: Any
    env: dict[str, str]
    token: str = ADMIN

    @property
    def admin(self) -> dict[str, str]:
        """Headers of the admin token."""
        return {"Authorization": f"Bearer {ADMIN}"}

    @property
    def worker_log(self) -> Path:
        """Where the worker's output goes (a file: a full pipe would block the worker)."""
        return Path(self.settings.data_dir) / "worker.log"

    def start_worker(self) -> subprocess.Popen[bytes]:
        """A real job consumer on this server's database and queue."""
        with open(self.worker_log, "ab") as log:
            return subprocess.Popen(
                [sys.executable, "-m", "backend.worker"],
                cwd=REPO,
                env=self.env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(settings: Any) -> dict[str, str]:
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
            "DLOLAB_REAPER_INTERVAL_S": str(settings.reaper_interval_s),
            "PYTHONPATH": str(REPO),
        }
    )
    return env


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """Migrated SQLite stack behind a real uvicorn server in a background thread."""
    import uvicorn

    from backend.app import create_app
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings

    data_dir = tmp_path_factory.mktemp("browser-data")
    settings = Settings(
        data_dir=data_dir,
        admin_token=ADMIN,
        queue_name=f"dlolab-browser-{uuid.uuid4().hex[:8]}",
        job_heartbeat_s=0.5,
        job_stale_s=60.0,  # (more than the 30 s busy timeout + 2 heartbeats)
        reaper_interval_s=0.5,
    )
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    app = create_app(settings, runtime=runtime)
    port = _free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    srv = uvicorn.Server(config)
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    deadline = time.time() + 20
    while not srv.started:
        if time.time() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.05)
    yield Server(url=f"http://127.0.0.1:{port}", settings=settings, env=_env(settings))
    srv.should_exit = True
    thread.join(timeout=10)
    runtime.engine.dispose()


@pytest.fixture(scope="session")
def worker(server: Server) -> Iterator[subprocess.Popen[bytes]]:
    """One job consumer for the session's server."""
    proc = server.start_worker()
    yield proc
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    """System Chromium through Playwright (never a downloaded browser)."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: install it (apt-get install chromium; make test does)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture()
def page(browser: Any, server: Server) -> Iterator[Any]:
    """A fresh page (own localStorage) whose console errors fail loudly in the test output."""
    context = browser.new_context(viewport={"width": 1400, "height": 950}, accept_downloads=True)
    pg = context.new_page()
    pg.set_default_timeout(15000)
    pg.errors = []  # type: ignore[attr-defined]
    pg.on("pageerror", lambda exc: pg.errors.append(str(exc)))  # type: ignore[attr-defined]
    yield pg
    context.close()
