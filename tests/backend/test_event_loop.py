"""The event loop never blocks: an upload waiting on a locked SQLite database leaves every other
request answered (the real API server, as `python -m backend.cli api` serves it)."""

from __future__ import annotations

import os
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
TOKEN = "event-loop-test-admin-token"
LOCK_S = 10.0
# /health must answer within this while the upload waits (a generous bound: it answers in
# milliseconds when the loop is free, and not for the whole LOCK_S when it is blocked)
HEALTH_BOUND_S = 1.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env(data_dir: Path, port: int) -> dict[str, str]:
    env = {
        k: v for k, v in os.environ.items() if not k.startswith("DLOLAB_") and k != "DATABASE_URL"
    }
    env.update(
        DLOLAB_DATA_DIR=str(data_dir),
        DLOLAB_ADMIN_TOKEN=TOKEN,
        DLOLAB_API_PORT=str(port),
        DLOLAB_DB_BUSY_TIMEOUT_S="30",  # the upload outwaits the test's lock
        PYTHONPATH=str(REPO),
    )
    return env


@pytest.fixture()
def api_server(tmp_path: Path) -> Any:
    """A migrated SQLite data dir and the API server on it; yields (base url, db file)."""
    port = _free_port()
    env = _env(tmp_path, port)
    subprocess.run([sys.executable, "-m", "backend.cli", "migrate"], cwd=REPO, env=env, check=True)
    log = (tmp_path / "api.log").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "backend.cli", "api"],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}/api/v1"
    try:
        deadline = time.time() + 90
        while True:
            try:
                if httpx.get(f"{base}/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None, (tmp_path / "api.log").read_text()
            assert time.time() < deadline, "the API did not come up"
            time.sleep(0.3)
        yield base, tmp_path / "dlolab.db"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


def _png() -> bytes:
    ok, buf = cv2.imencode(".png", np.full((40, 60, 3), 120, np.uint8))
    assert ok
    return buf.tobytes()


@pytest.mark.slow
def test_health_answers_while_an_upload_waits_on_a_locked_database(api_server):
    base, db_file = api_server
    h = {"Authorization": f"Bearer {TOKEN}"}
    pid = httpx.post(f"{base}/projects", json={"name": "loop"}, headers=h, timeout=10)
    assert pid.status_code == 201, pid.text
    pid = pid.json()["id"]

    lock = sqlite3.connect(db_file, isolation_level=None, timeout=5)
    lock.execute("BEGIN IMMEDIATE")  # the write lock: the upload's INSERT waits for it
    result: dict[str, Any] = {}

    def upload() -> None:
        try:
            result["response"] = httpx.post(
                f"{base}/projects/{pid}/images",
                files={"file": ("a.png", _png(), "image/png")},
                headers=h,
                timeout=60,
            )
        except httpx.HTTPError as exc:  # (reported by the assertion below)
            result["error"] = exc

    locked_at = time.monotonic()
    uploader = threading.Thread(target=upload)
    uploader.start()
    try:
        time.sleep(1.0)  # the upload is in, waiting on the lock
        probes = []
        while time.monotonic() - locked_at < LOCK_S - 1.0:
            t0 = time.monotonic()
            try:
                status: int | str = httpx.get(
                    f"{base}/health", timeout=3 * HEALTH_BOUND_S
                ).status_code
            except httpx.TimeoutException:
                status = "no answer"
            probes.append((round(time.monotonic() - t0, 3), status))
            time.sleep(0.5)
        assert uploader.is_alive(), f"the upload did not wait on the lock: {result}"
    finally:
        lock.execute("ROLLBACK")
        lock.close()
    uploader.join(timeout=60)
    assert len(probes) >= 5, probes
    slow = [p for p in probes if p[0] > HEALTH_BOUND_S or p[1] != 200]
    assert not slow, f"/health stalled while the upload waited: {probes}"

    assert "error" not in result, result
    response = result["response"]
    # the upload completes once the lock is gone (or is refused cleanly: never a 500)
    assert response.status_code in (201, 503), response.text
    images = httpx.get(f"{base}/projects/{pid}/images", headers=h, timeout=10).json()
    if response.status_code == 201:
        assert [im["id"] for im in images["items"]] == [response.json()["id"]]
    else:
        assert images["total"] == 0
