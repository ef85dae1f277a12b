"""Command line: `python -m backend.cli run|api|worker|viewer|migrate|create-user|...`."""

from __future__ import annotations

import argparse
import gc
import logging
import os
import secrets
import signal
import subprocess
import sys
import time
from typing import Any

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


def read_password(stdin: Any = None) -> str:
    """A password from stdin, never from argv (where `ps` and shell history would show it):
    the first line of piped input without its line break, or typed twice at a terminal
    without echo. Empty input exits with a message."""
    import getpass

    stdin = stdin or sys.stdin
    if stdin.isatty():
        password = getpass.getpass("password: ")
        if getpass.getpass("again: ") != password:
            raise SystemExit("the two passwords differ")
    else:
        password = stdin.readline().removesuffix("\n").removesuffix("\r")
    if not password:
        raise SystemExit("no password on stdin")
    return password


def cmd_create_user(
    settings: Settings, name: str, role: str, *, password: str | None = None
) -> None:
    """Create a user (with a password to sign in by name, optionally) and print their token
    once."""
    from backend.services.users import add_user

    with _session_factory(settings)() as session:
        user, token = add_user(session, name=name, role=role, password=password)
        signs_in = " password=set" if password is not None else ""
        print(f"user id={user.id} name={user.name} role={user.role}{signs_in}\ntoken: {token}")


def cmd_set_password(settings: Settings, name: str, password: str) -> None:
    """Set (or replace) the password of the user called `name`; their tokens stay valid."""
    from sqlalchemy import select

    from backend.errors import NotFound
    from backend.orm import User
    from backend.services.users import set_password

    with _session_factory(settings)() as session:
        user_id = session.execute(select(User.id).where(User.name == name)).scalar_one_or_none()
        if user_id is None:
            raise NotFound(f"no user named {name!r}")
        set_password(session, user_id=user_id, password=password, by=CLI_PRINCIPAL_NAME)
    print(f"password set for user id={user_id} name={name}")


def _session_factory(settings: Settings) -> Any:
    from backend.db import make_engine, make_session_factory

    return make_session_factory(make_engine(settings))


CLI_PRINCIPAL_NAME = "cli"


def cmd_create_token(
    settings: Settings,
    user_id: int,
    *,
    name: str = "default",
    role: str | None = None,
    expires_in_s: int | None = None,
    expires_at: str | None = None,
) -> None:
    """Print a new token for an existing user (optionally capped to a role, expiring)."""
    from pydantic import ValidationError

    from backend.auth import Principal
    from backend.schemas_tokens import TokenCreate
    from backend.services.users import add_token

    try:
        body = TokenCreate.model_validate(
            {"name": name, "role": role, "expires_in_s": expires_in_s, "expires_at": expires_at}
        )
    except ValidationError as exc:
        raise SystemExit(f"create-token: {exc}") from exc
    with _session_factory(settings)() as session:
        row, token = add_token(
            session, Principal(None, CLI_PRINCIPAL_NAME, "admin"), user_id=user_id, body=body
        )
        expiry = row.expires_at.isoformat() if row.expires_at else "never"
        print(f"token id={row.id} user_id={user_id} role={row.role or '-'} expires={expiry}")
        print(f"token: {token}")


def cmd_list_tokens(settings: Settings, user_id: int) -> None:
    """Print a user's tokens, one a line, without their secrets."""
    from backend.auth import Principal
    from backend.services.users import list_tokens

    with _session_factory(settings)() as session:
        page = list_tokens(
            session,
            Principal(None, CLI_PRINCIPAL_NAME, "admin"),
            user_id=user_id,
            offset=0,
            limit=10**6,
        )
    print("id\tname\trole\tcreated_at\tlast_used_at\texpires_at\trevoked")
    for t in page["items"]:
        cells = [t["id"], t["name"], t["role"] or "-"]
        cells += [t[k].isoformat() if t[k] else "-" for k in ("created_at", "last_used_at")]
        cells += [t["expires_at"].isoformat() if t["expires_at"] else "never"]
        cells += [t["revoked_at"].isoformat() if t["revoked"] else "no"]
        print("\t".join(map(str, cells)))


def cmd_revoke_token(settings: Settings, user_id: int, token_id: int) -> None:
    """Revoke one of a user's tokens."""
    from backend.auth import Principal
    from backend.services.users import revoke_token

    with _session_factory(settings)() as session:
        revoke_token(
            session,
            Principal(None, CLI_PRINCIPAL_NAME, "admin"),
            user_id=user_id,
            token_id=token_id,
        )
    print(f"token {token_id} of user {user_id} revoked")


# sysexits' EX_CONFIG: a server refused to start on its configuration
EXIT_BAD_CONFIG = 78


def refuse_weak_admin_token(settings: Settings) -> None:
    """Exit (EXIT_BAD_CONFIG) with a clear message when a server would listen beyond loopback
    (DLOLAB_HOST) with a short or well-known DLOLAB_ADMIN_TOKEN."""
    from backend.auth import MIN_ADMIN_TOKEN_CHARS, weak_admin_token_reason

    reason = weak_admin_token_reason(settings.admin_token, settings.host)
    if reason is None:
        return
    print(
        f"dlolab: refusing to start on {settings.host}: {reason}. Set DLOLAB_ADMIN_TOKEN to a "
        f"random secret of at least {MIN_ADMIN_TOKEN_CHARS} characters (e.g. `openssl rand "
        "-hex 24`), or serve on 127.0.0.1.",
        file=sys.stderr,
        flush=True,
    )
    raise SystemExit(EXIT_BAD_CONFIG)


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
    # what start-up made (modules, the corrector) lives as long as the process: out of the
    # collector's sight, a scene of 2000 images builds in half the time (docs/MEASUREMENTS.md)
    gc.freeze()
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


SERVERS = ("run", "api", "worker", "viewer")
TOKEN_COMMANDS = ("create-token", "list-tokens", "revoke-token")
USER_COMMANDS = ("create-user", "set-password")


def _detail_text(detail: object) -> str:
    """An error detail in words: a string, or a 422 list as `field: message; ...`."""
    if isinstance(detail, list):
        return "; ".join(
            f"{'.'.join(map(str, d.get('loc', [])[1:]))}: {d.get('msg')}"
            if isinstance(d, dict)
            else str(d)
            for d in detail
        )
    return str(detail)


def _user_command(settings: Settings, args: argparse.Namespace) -> None:
    """create-user / set-password; a refused request (a taken name, a password against the
    policy, no such user) exits 2 with its detail, never echoing the password."""
    from backend.errors import ServiceError

    try:
        if args.command == "create-user":
            password = read_password() if args.password_stdin else None
            cmd_create_user(settings, args.name, args.role, password=password)
        else:
            cmd_set_password(settings, args.name, read_password())
    except ServiceError as exc:
        print(f"{args.command}: {_detail_text(exc.detail)}", file=sys.stderr)
        raise SystemExit(2) from exc


def _token_command(settings: Settings, args: argparse.Namespace) -> None:
    """create-token / list-tokens / revoke-token; a refused request exits 2 with its detail."""
    from backend.errors import ServiceError

    try:
        if args.command == "create-token":
            cmd_create_token(
                settings,
                args.user_id,
                name=args.name,
                role=args.role,
                expires_in_s=args.expires_in,
                expires_at=args.expires_at,
            )
        elif args.command == "list-tokens":
            cmd_list_tokens(settings, args.user_id)
        else:
            cmd_revoke_token(settings, args.user_id, args.token_id)
    except ServiceError as exc:
        print(f"{args.command}: {exc.detail}", file=sys.stderr)
        raise SystemExit(2) from exc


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
    u.add_argument(
        "--password-stdin",
        action="store_true",
        help="read a password to sign in by name from stdin (never given on the command line)",
    )
    sp = sub.add_parser("set-password", help="set a user's password (read from stdin)")
    sp.add_argument("--name", required=True, help="the user's name")
    sp.add_argument(
        "--password-stdin",
        action="store_true",
        help="read the password from stdin (the default: it is never given on the command line)",
    )
    e = sub.add_parser("evaluate", help="IoU of a project's masks against its ground truth")
    e.add_argument("project_id", type=int)
    t = sub.add_parser("create-token", help="create another token for a user")
    t.add_argument("user_id", type=int)
    t.add_argument("--name", default="default", help="what the token is for")
    t.add_argument(
        "--role",
        choices=["admin", "annotator", "viewer"],
        help="cap its rights (at most the user's)",
    )
    expiry = t.add_mutually_exclusive_group()
    expiry.add_argument("--expires-in", type=int, metavar="SECONDS", help="expire after this long")
    expiry.add_argument(
        "--expires-at", metavar="ISO8601", help="expire at this time (UTC without a zone)"
    )
    lt = sub.add_parser("list-tokens", help="list a user's tokens (no secrets)")
    lt.add_argument("user_id", type=int)
    rt = sub.add_parser("revoke-token", help="revoke one of a user's tokens")
    rt.add_argument("user_id", type=int)
    rt.add_argument("token_id", type=int)
    args = parser.parse_args(argv)
    level = getattr(logging, args.log_level.upper())
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    settings = Settings()
    if args.command in SERVERS:
        refuse_weak_admin_token(settings)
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
    elif args.command in USER_COMMANDS:
        _user_command(settings, args)
    elif args.command == "evaluate":
        cmd_evaluate(settings, args.project_id)
    elif args.command in TOKEN_COMMANDS:
        _token_command(settings, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
