"""The project's shape: compose commands exist, imports point one way, settings come from env."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from backend.cli import main as cli_main

REPO = Path(__file__).resolve().parents[2]


def _commands() -> dict[str, list[str]]:
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    return {name: svc.get("command") for name, svc in compose["services"].items()}


def test_compose_has_the_services():
    services = _commands()
    for name in ("api", "worker", "viewer", "postgres", "redis"):
        assert name in services


@pytest.mark.parametrize("service", ["migrate", "api", "worker", "viewer"])
def test_compose_commands_are_real_cli_commands(service):
    command = _commands()[service]
    assert command[:3] == [".venv/bin/python", "-m", "backend.cli"], command
    # `--help` of that sub-command parses: the command exists in our CLI.
    with pytest.raises(SystemExit) as exc:
        cli_main([*command[3:], "--help"])
    assert exc.value.code == 0


def test_compose_env_switches_to_postgres_and_redis():
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    env = compose["services"]["api"]["environment"]
    assert env["DATABASE_URL"].startswith("postgresql")
    assert env["DLOLAB_BROKER_URL"].startswith("redis://")
    assert compose["services"]["worker"]["environment"] == env


def test_make_run_uses_the_same_cli():
    makefile = (REPO / "Makefile").read_text()
    assert "-m backend.cli run" in makefile
    # `run` starts the same sub-commands that compose runs as services, each a real CLI command
    from backend.cli import CHILDREN

    assert set(CHILDREN) == {"api", "worker", "viewer"}
    for child in CHILDREN:
        with pytest.raises(SystemExit) as exc:
            cli_main([child, "--help"])
        assert exc.value.code == 0


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize(
    "package,forbidden", [("models", {"workers", "backend"}), ("workers", {"backend"})]
)
def test_imports_point_one_way(package, forbidden):
    bad = {
        str(p.relative_to(REPO)): _imports(p) & forbidden
        for p in (REPO / package).rglob("*.py")
        if _imports(p) & forbidden
    }
    assert not bad, bad


def test_settings_read_environment_not_at_import(tmp_path):
    code = (
        "import backend.app, backend.settings, os;"
        "os.environ['DLOLAB_API_PORT']='9123';"
        "print(backend.settings.Settings().api_port)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO,
        capture_output=True,
        text=True,
        env={"PATH": "/usr/bin", "PYTHONPATH": str(REPO), "DLOLAB_DATA_DIR": str(tmp_path)},
        check=True,
    )
    assert out.stdout.strip() == "9123"
