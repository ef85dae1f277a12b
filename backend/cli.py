"""Command line: `python -m backend.cli run|api|worker|viewer|migrate|create-user|...`."""

from __future__ import annotations

import argparse
import logging
import os
import secrets
import signal
import subprocess
import sys
import time

from backend.settings import Settings

log = logging.getLogger("dlolab.cli")


def ensure_admin_token(settings: Settings) -> str:
    """DLOLAB_ADMIN_TOKEN, or one generated once and kept in the data dir across restarts."""
    if settings.admin_token:
        return settings.admin_token
    settings.ensure_dirs()
    path = settings.data_dir / "admin_token"
    if path.exists():
        token = path.read_text().strip()
        if token:
            return token
    token = "dlo_admin_" + secrets.token_urlsafe(24)
    path.write_text(token + "\n")
    path.chmod(0o600)
    return token


def cmd_migrate(settings: Settings) -> None:
    """Apply migrations."""
    from backend.migrate import upgrade

    upgrade(settings)
    print(f"database at head: {settings.resolved_database_url.split('@')[-1]}")


def cmd_create_user(settings: Settings, name: str, role: str) -> None:
    """Create a user and print their token once."""
    from backend.db import make_engine, make_session_factory
    from backend.services.users import add_user

    factory = make_session_factory(make_engine(settings))
    with factory() as session:
        user, token = add_user(session, name=name, role=role)
        print(f"user id={user.id} name={user.name} role={user.role}\ntoken: {token}")


def cmd_create_token(settings: Settings, user_id: int) -> None:
    """Print a new token for an existing user."""
    from backend.auth import Principal
    from backend.db import make_engine, make_session_factory
    from backend.services.users import add_token

    factory = make_session_factory(make_engine(settings))
    with factory() as session:
        token = add_token(session, Principal(None, "cli", "admin"), user_id=user_id)
        print(f"token: {token}")


def cmd_api(settings: Settings, *, log_level: str = "info") -> None:
    """Serve the API (uvicorn) on DLOLAB_API_PORT; SIGINT/SIGTERM stop it within ~2 s."""
    import torch
    import uvicorn

    from backend.app import create_app
    from backend.services.correction import warm_up

    torch.set_num_threads(settings.torch_threads)
    app = create_app(settings)
    # the corrector loaded and its path run once before serving: the first correct request
    # is as fast as the others (a failure here only costs that: the API serves regardless)
    try:
        log.info("api.warm_up seconds=%.2f", warm_up(app.state.runtime))
    except Exception as exc:  # noqa: BLE001
        log.warning("api.warm_up failed: %s", exc)
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.api_port,
        log_level=log_level,
        timeout_graceful_shutdown=2,
    )


def cmd_viewer(settings: Settings) -> None:
    """Serve the viser 3D view on DLOLAB_VIEWER_PORT."""
    from backend.viewer import run_viewer

    run_viewer(settings)


def cmd_seed_demo(settings: Settings) -> None:
    """Create the demo project (idempotent)."""
    from backend.demo import seed_demo

    seed_demo(settings)


def cmd_evaluate(settings: Settings, project_id: int) -> None:
    """Print IoU per image and instance of a project's masks against its ground truth."""
    import json

    from backend.db import make_engine, make_session_factory
    from backend.services.evaluation import evaluate_project

    factory = make_session_factory(make_engine(settings))
    with factory() as session:
        print(json.dumps(evaluate_project(session, project_id), indent=2))


STOP_GRACE_S = 3.0  # SIGTERM, then SIGKILL of whatever is left: everything stops within ~4 s
CHILDREN = ("api", "worker", "viewer")


def _die_with_parent() -> None:
    """In a child before exec (Linux): SIGTERM when `run` dies, even by SIGKILL."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _spawn(args: list[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
    """`python -m backend.cli --log-level warning <args>` in a session of its own: a terminal's
    Ctrl-C reaches only `run`, which stops the children itself (no KeyboardInterrupt tracebacks
    from them or their job processes)."""
    return subprocess.Popen(
        [sys.executable, "-m", "backend.cli", "--log-level", "warning", *args],
        env=env,
        start_new_session=True,
        preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
    )


def _stop_children(procs: list[subprocess.Popen[bytes]]) -> None:
    """SIGTERM to each child, STOP_GRACE_S to exit, then SIGKILL to each child's process group
    (the worker's job processes included)."""
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    deadline = time.time() + STOP_GRACE_S
    for proc in procs:
        try:
            proc.wait(timeout=max(deadline - time.time(), 0.05))
        except subprocess.TimeoutExpired:
            pass
    for proc in procs:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        proc.wait()


def _banner(settings: Settings, token: str) -> str:
    base = f"http://{settings.host}:{settings.api_port}"
    return (
        "\n dlolab is starting\n"
        f"   web page + API : {base}/  (docs {base}/docs, health {base}/api/v1/health)\n"
        f"   3D viewer      : http://{settings.host}:{settings.viewer_port}/\n"
        f"   data dir       : {settings.data_dir}\n"
        f"   admin token    : {token}\n"
        "   Ctrl-C stops everything.\n"
    )


def _api_up(settings: Settings) -> bool:
    import urllib.request

    url = f"http://{settings.host}:{settings.api_port}/api/v1/health"
    try:
        with urllib.request.urlopen(url, timeout=0.5) as r:
            return r.status == 200
    except OSError:
        return False


def cmd_run(settings: Settings) -> int:
    """Migrate, seed the demo, then run API + worker + viewer until Ctrl-C (SIGINT) or SIGTERM,
    which stop every process within ~STOP_GRACE_S + 1 s."""
    token = ensure_admin_token(settings)
    cmd_migrate(settings)
    env = dict(
        os.environ,
        DLOLAB_ADMIN_TOKEN=token,
        DLOLAB_DATA_DIR=str(settings.data_dir),
        PYTHONUNBUFFERED="1",
        # the worker's job processes end with it: their resource tracker's "leaked semaphore"
        # note at that moment is noise (their semaphores go with them)
        PYTHONWARNINGS=",".join(
            w
            for w in (
                os.environ.get("PYTHONWARNINGS"),
                "ignore::UserWarning:multiprocessing.resource_tracker",
            )
            if w
        ),
    )
    procs = {name: _spawn([name], env) for name in CHILDREN}
    seed: subprocess.Popen[bytes] | None = _spawn(["seed-demo"], env)
    print(_banner(settings, token), flush=True)
    stopping = False

    def _stop(*_: object) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    code, api_ready = 0, False
    try:
        while not stopping:
            for name, proc in procs.items():
                if proc.poll() is not None:
                    print(f"{name} exited with {proc.returncode}; stopping", flush=True)
                    code = proc.returncode or 1
                    stopping = True
            if not api_ready and not stopping and _api_up(settings):
                api_ready = True
                print(" API ready.", flush=True)
            if seed is not None and seed.poll() is not None:
                done = "ready" if seed.returncode == 0 else f"failed ({seed.returncode})"
                print(f" demo project {done} (it labels itself in the background).", flush=True)
                seed = None
            time.sleep(0.25)
    finally:
        _stop_children([p for p in (seed, *procs.values()) if p is not None])
        print("dlolab stopped", flush=True)
    return code


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(prog="dlolab", description=__doc__)
    parser.add_argument(
        "--log-level",
        default="info",
        choices=["debug", "info", "warning", "error"],
        help="log level (run starts its processes at warning: a quiet first screen)",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("run", help="migrate, seed, start API + worker + viewer")
    sub.add_parser("api", help="serve the API")
    w = sub.add_parser("worker", help="run a job worker")
    w.add_argument("--workers", type=int, default=1)
    sub.add_parser("viewer", help="serve the 3D viewer")
    sub.add_parser("migrate", help="apply database migrations")
    sub.add_parser("seed-demo", help="create the demo project if missing")
    sub.add_parser("admin-token", help="print the admin token")
    u = sub.add_parser("create-user", help="create a user and print their token")
    u.add_argument("name")
    u.add_argument("--role", choices=["admin", "annotator", "viewer"], default="annotator")
    e = sub.add_parser("evaluate", help="IoU of a project's masks against its ground truth")
    e.add_argument("project_id", type=int)
    t = sub.add_parser("create-token", help="create another token for a user")
    t.add_argument("user_id", type=int)
    args = parser.parse_args(argv)
    level = getattr(logging, args.log_level.upper())
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    settings = Settings()
    if args.command == "run":
        return cmd_run(settings)
    if args.command == "api":
        cmd_api(settings, log_level=args.log_level)
    elif args.command == "worker":
        from backend.worker import exit_now, run_worker

        run_worker(settings, workers=args.workers)
        exit_now()
    elif args.command == "viewer":
        cmd_viewer(settings)
    elif args.command == "migrate":
        cmd_migrate(settings)
    elif args.command == "seed-demo":
        cmd_seed_demo(settings)
    elif args.command == "admin-token":
        print(ensure_admin_token(settings))
    elif args.command == "create-user":
        cmd_create_user(settings, args.name, args.role)
    elif args.command == "evaluate":
        cmd_evaluate(settings, args.project_id)
    elif args.command == "create-token":
        cmd_create_token(settings, args.user_id)
    return 0


if __name__ == "__main__":
    sys.exit(main())
