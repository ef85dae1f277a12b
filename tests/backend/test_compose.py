"""docker-compose.yml (parsed: there is no Docker engine here) and the servers' own refusal of
a short or default admin token off loopback."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest
import yaml

from backend.auth import MIN_ADMIN_TOKEN_CHARS, weak_admin_token_reason
from tests.conftest import REPO

DLOLAB_SERVICES = ("migrate", "api", "worker", "viewer")
# compose's "required" form: ${VAR:?message} stops `docker compose up` with the message when
# VAR is unset or empty; no default to fall back on
REQUIRED = re.compile(r"^\$\{DLOLAB_ADMIN_TOKEN:\?[^}$]+\}$")


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def test_compose_requires_an_admin_token_and_has_no_default(compose):
    for name in DLOLAB_SERVICES:
        value = compose["services"][name]["environment"]["DLOLAB_ADMIN_TOKEN"]
        assert REQUIRED.match(value), (name, value)
        assert "change-me" not in value and ":-" not in value, (name, value)


def test_compose_servers_listen_beyond_loopback(compose):
    """The reason the token matters: compose serves on 0.0.0.0."""
    for name in ("api", "worker", "viewer"):
        assert compose["services"][name]["environment"]["DLOLAB_HOST"] == "0.0.0.0"


def test_the_viewer_is_published_on_loopback_only(compose):
    """The 3D view reaches the host's loopback only (a proxy serves it further)."""
    viewer = compose["services"]["viewer"]
    assert viewer["ports"] == ["127.0.0.1:8080:8080"]
    # (inside its container it must listen beyond the container's loopback to be reached)
    assert viewer["environment"]["DLOLAB_VIEWER_HOST"] == "0.0.0.0"
    for name, service in compose["services"].items():
        for port in service.get("ports", []):
            assert not str(port).startswith("0.0.0.0:"), (name, port)


def test_api_worker_and_viewer_wait_for_the_migrations(compose):
    for name in ("api", "worker", "viewer"):
        deps = compose["services"][name]["depends_on"]
        assert deps["migrate"] == {"condition": "service_completed_successfully"}, name
        assert deps["postgres"] == {"condition": "service_healthy"}, name
    # the migration itself waits for the database only
    assert "migrate" not in compose["services"]["migrate"]["depends_on"]
    assert compose["services"]["migrate"]["restart"] == "no"


def _start(command: str, *, token: str, host: str, tmp_path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DLOLAB_")}
    env.update(
        DLOLAB_ADMIN_TOKEN=token,
        DLOLAB_HOST=host,
        DLOLAB_DATA_DIR=str(tmp_path),
        PYTHONPATH=str(REPO),
    )
    return subprocess.run(
        [sys.executable, "-m", "backend.cli", command],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    "command,token",
    [
        ("api", "change-me"),
        ("api", "short-token-123"),
        ("worker", "admin"),
        ("viewer", "x" * (MIN_ADMIN_TOKEN_CHARS - 1)),
        ("run", "secret"),
    ],
)
def test_servers_refuse_a_weak_admin_token_off_loopback(command, token, tmp_path):
    done = _start(command, token=token, host="0.0.0.0", tmp_path=tmp_path)
    assert done.returncode == 78, (done.returncode, done.stderr[-2000:])
    assert "refusing to start on 0.0.0.0" in done.stderr and "DLOLAB_ADMIN_TOKEN" in done.stderr
    assert "openssl rand" in done.stderr  # it says how to make a good one
    assert not (tmp_path / "dlolab.db").exists()  # refused before touching anything


def test_weak_token_rules():
    strong = "dlo_" + "a1b2" * 6
    assert len(strong) >= MIN_ADMIN_TOKEN_CHARS
    assert weak_admin_token_reason(strong, "0.0.0.0") is None
    assert "default" in (weak_admin_token_reason("Change-Me", "0.0.0.0") or "")
    assert "24" in (weak_admin_token_reason("abc", "192.168.1.5") or "")
    assert weak_admin_token_reason("abc", "::") is not None
    # on loopback anything goes (make run, tests), and no token at all is no weak token
    for host in ("127.0.0.1", "127.0.1.1", "localhost", "::1"):
        assert weak_admin_token_reason("change-me", host) is None
    assert weak_admin_token_reason(None, "0.0.0.0") is None
