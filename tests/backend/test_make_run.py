"""`python -m backend.cli run` (what `make run` starts): health, demo, viewer, Ctrl-C, restart."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, token: str | None = None, timeout: float = 5.0) -> tuple[int, bytes]:
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"} if token else {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()
    except (urllib.error.URLError, OSError):
        return 0, b""


def _start(data_dir: Path, api: int, viewer: int, log: Path) -> subprocess.Popen:
    env = {
        k: v for k, v in os.environ.items() if not k.startswith("DLOLAB_") and k != "DATABASE_URL"
    }
    env.update(
        DLOLAB_DATA_DIR=str(data_dir),
        DLOLAB_API_PORT=str(api),
        DLOLAB_VIEWER_PORT=str(viewer),
        PYTHONPATH=str(REPO),
    )
    return subprocess.Popen(
        [sys.executable, "-m", "backend.cli", "run"],
        cwd=REPO,
        env=env,
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def _wait(pred, timeout: float, what: str):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def _stop(proc: subprocess.Popen) -> int:
    os.killpg(proc.pid, signal.SIGINT)
    try:
        return proc.wait(timeout=40)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


@pytest.mark.slow
def test_run_serves_health_demo_viewer_and_keeps_data(tmp_path):
    api, viewer = _free_port(), _free_port()
    log = tmp_path / "run.log"
    proc = _start(tmp_path / "data", api, viewer, log)
    try:
        base = f"http://127.0.0.1:{api}/api/v1"
        _wait(
            lambda: (
                _get(f"{base}/health", timeout=1)[0] == 200
                if proc.poll() is None
                else pytest.fail(log.read_text())
            ),
            60,
            "health",
        )
        token = _wait(
            lambda: re.search(r"admin token\s*:\s*(\S+)", log.read_text()),
            10,
            "the printed admin token",
        ).group(1)
        assert _get(f"{base}/projects")[0] == 401

        def demo():
            status, body = _get(f"{base}/projects", token)
            items = json.loads(body)["items"] if status == 200 else []
            return [p for p in items if p["name"].startswith("demo")]

        project = _wait(demo, 240, "the demo project")[0]
        images = json.loads(_get(f"{base}/projects/{project['id']}/images", token)[1])
        assert images["total"] >= 4
        instances = json.loads(_get(f"{base}/projects/{project['id']}/instances", token)[1])
        assert instances["total"] == 3
        first = images["items"][0]["id"]
        masks = _wait(
            lambda: json.loads(
                _get(f"{base}/projects/{project['id']}/images/{first}/masks", token)[1]
            ),
            240,
            "demo masks",
        )
        assert masks and masks[0]["source"] == "instance"
        assert _get(f"http://127.0.0.1:{viewer}/", timeout=5)[0] == 200
        assert _get(f"http://127.0.0.1:{api}/")[0] == 200  # the web page
    finally:
        code = _stop(proc)
    assert code == 0, log.read_text()[-3000:]
    # Restart: same data, same token, no second demo.
    proc = _start(tmp_path / "data", api, viewer, tmp_path / "run2.log")
    try:
        _wait(
            lambda: _get(f"http://127.0.0.1:{api}/api/v1/health", timeout=1)[0] == 200,
            60,
            "health after restart",
        )
        time.sleep(3)
        status, body = _get(f"http://127.0.0.1:{api}/api/v1/projects", token)
        assert status == 200
        assert len([p for p in json.loads(body)["items"] if p["name"].startswith("demo")]) == 1
    finally:
        _stop(proc)


@pytest.mark.slow
def test_run_starts_quietly_and_stops_cleanly_on_sigint(tmp_path):
    """The first screen is the banner (URLs, token), not library chatter; Ctrl-C (SIGINT to the
    process group, as a terminal sends it) stops every process within 10 s, no traceback."""
    api, viewer = _free_port(), _free_port()
    log = tmp_path / "run.log"
    proc = _start(tmp_path / "data", api, viewer, log)
    try:
        _wait(
            lambda: (
                _get(f"http://127.0.0.1:{api}/api/v1/health", timeout=1)[0] == 200
                if proc.poll() is None
                else pytest.fail(log.read_text())
            ),
            60,
            "health",
        )
        _wait(lambda: "demo project" in log.read_text(), 120, "the demo seeded")
        assert len(_processes_of(tmp_path / "data")) >= 3  # api, worker, viewer (+ job processes)
        time.sleep(1)  # the demo's label job under way in the worker's job processes
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        code = proc.wait(timeout=10)
        stopped_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = log.read_text()
    assert code == 0, text[-3000:]
    assert stopped_s < 10, text[-3000:]
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text[-3000:]
    assert "Warning" not in text, text[-3000:]
    assert not re.search(r"INFO\s+alembic", text), text[:3000]
    first_screen = text.splitlines()[:25]
    assert any("admin token" in line for line in first_screen), text[:3000]
    assert any(f":{viewer}/" in line for line in first_screen), text[:3000]
    assert " INFO " not in text, text[:3000]  # the children log warnings only
    assert text.rstrip().endswith("dlolab stopped")
    assert _processes_of(tmp_path / "data") == [], "processes left behind"


def _processes_of(data_dir: Path) -> list[int]:
    """Live processes whose environment names `data_dir` (run's children, their job processes)."""
    needle = f"DLOLAB_DATA_DIR={data_dir}".encode()
    pids = []
    for env in Path("/proc").glob("[0-9]*/environ"):
        try:
            if needle in env.read_bytes().split(b"\0"):
                pids.append(int(env.parent.name))
        except OSError:
            pass
    return pids
