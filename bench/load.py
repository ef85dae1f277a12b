"""Load: concurrent clients against the real API server while label jobs run, then a count.

On each database (SQLite; PostgreSQL in a throwaway database, its queue on Redis when one
answers) the bench starts the API server (`python -m backend.cli api`, one uvicorn process) and
a worker as subprocesses on a synthetic labelled project, keeps a label job running, and lets
`clients` threads (one user, token and HTTP connection each) create, read, list, PATCH (with
If-Match) and delete 2D annotations and poll the running job for `duration_s`. Every client
keeps a ledger of what it created, changed and deleted; afterwards the database is compared
with the ledgers: `lost` (a created row missing, or an accepted change not in the row) and
`duplicated` (a row no ledger holds, or one created twice) must both be 0, as must the 5xx.
One shared "hot" annotation that every client edits read-then-PATCH with If-Match measures the
409s: each of its versions must have exactly one accepted writer, the last one's value stands.

Latencies are the clients' (a request's wall time in the client thread), p50/p95/p99 per route
kind. Options: `clients`, `duration_s` and `databases` arguments, or DLOLAB_BENCH_LOAD_CLIENTS,
DLOLAB_BENCH_LOAD_SECONDS, DLOLAB_BENCH_LOAD_DATABASES ("sqlite,postgres"); default 50 clients
x 60 s on each. docs/CONCURRENCY.md says how to read the figures."""

from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
API = "/api/v1"
ADMIN = "bench-load-admin-token-" + uuid.uuid4().hex
PG_ADMIN_DSN = os.environ.get("DLOLAB_BENCH_PG", "postgresql://postgres@127.0.0.1:5432/postgres")
REDIS_URL = os.environ.get("DLOLAB_BENCH_REDIS", "redis://127.0.0.1:6379/14")
KINDS = ("create", "read", "list", "patch", "patch_hot", "delete", "poll_job")
# how often a client does each (create and delete balance out: a client keeps a few rows)
WEIGHTS = {
    "create": 20,
    "read": 15,
    "list": 10,
    "patch": 20,
    "patch_hot": 5,
    "delete": 15,
    "poll_job": 15,
}


@dataclass
class Options:
    clients: int = 50
    duration_s: float = 60.0
    databases: tuple[str, ...] = ("sqlite", "postgres")
    views: int = 24  # the label job's recording (960x540, 3 DLOs)
    label_jobs: bool = True  # False: the load alone (what the API server does without them)
    worker_nice: int = 0  # the worker's (and its label processes') niceness: API first at > 0
    # 1: `python -m backend.cli api` (what `make run` serves); N > 1: uvicorn --workers N on
    # the same app (app_from_env), to measure what more API processes would give
    api_processes: int = 1

    @classmethod
    def from_env(cls, **given: Any) -> Options:
        """The given options, else DLOLAB_BENCH_LOAD_*, else the defaults."""
        env = os.environ
        values: dict[str, Any] = {}
        if "DLOLAB_BENCH_LOAD_CLIENTS" in env:
            values["clients"] = int(env["DLOLAB_BENCH_LOAD_CLIENTS"])
        if "DLOLAB_BENCH_LOAD_SECONDS" in env:
            values["duration_s"] = float(env["DLOLAB_BENCH_LOAD_SECONDS"])
        if "DLOLAB_BENCH_LOAD_LABEL_JOBS" in env:
            values["label_jobs"] = env["DLOLAB_BENCH_LOAD_LABEL_JOBS"] not in ("0", "false")
        if "DLOLAB_BENCH_LOAD_WORKER_NICE" in env:
            values["worker_nice"] = int(env["DLOLAB_BENCH_LOAD_WORKER_NICE"])
        if "DLOLAB_BENCH_LOAD_API_PROCESSES" in env:
            values["api_processes"] = int(env["DLOLAB_BENCH_LOAD_API_PROCESSES"])
        if "DLOLAB_BENCH_LOAD_DATABASES" in env:
            names = env["DLOLAB_BENCH_LOAD_DATABASES"].split(",")
            values["databases"] = tuple(n.strip() for n in names if n.strip())
        values.update({k: v for k, v in given.items() if v is not None})
        options = cls(**values)
        unknown = set(options.databases) - {"sqlite", "postgres"}
        if unknown or options.clients < 1 or options.duration_s <= 0:
            raise ValueError(f"bench.load: bad options {options} ({unknown or ''})")
        return options


# --- the service under load -------------------------------------------------------------------
@dataclass
class Service:
    base_url: str
    database_url: str
    project_id: int
    image_ids: list[int]
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _database(kind: str, data_dir: Path) -> Iterator[tuple[str, str | None]]:
    """(database URL, broker URL) of a throwaway database: a SQLite file in the data dir, or a
    new PostgreSQL database (dropped after) with its queue on Redis when Redis answers."""
    if kind == "sqlite":
        yield f"sqlite:///{data_dir / 'load.db'}", None
        return
    import psycopg2

    name = f"dlolab_load_{uuid.uuid4().hex[:10]}"
    admin = psycopg2.connect(PG_ADMIN_DSN)
    admin.autocommit = True
    with admin.cursor() as cur:
        cur.execute(f'CREATE DATABASE "{name}"')
    host = PG_ADMIN_DSN.rsplit("/", 1)[0].replace("postgresql://", "postgresql+psycopg2://")
    try:
        yield f"{host}/{name}", _redis_or_none()
    finally:
        with admin.cursor() as cur:
            cur.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.close()


def _redis_or_none() -> str | None:
    try:
        import redis

        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=1).ping()
    except Exception:  # noqa: BLE001 - no Redis: the embedded queue
        return None
    return REDIS_URL


def _seed(settings: Any, views: int) -> tuple[int, list[int]]:
    """Migrate and make the synthetic labelled project (camera, calibration, posed images,
    3 DLOs' pen points): the label jobs' work."""
    from sqlalchemy import select

    from backend.demo import create_scene_project
    from backend.migrate import upgrade
    from backend.orm import Image
    from backend.runtime import build_runtime
    from workers.synth.scene import make_scene

    runtime = build_runtime(settings)
    try:
        upgrade(settings, engine=runtime.engine)
        scene = make_scene(2024, n_dlos=3, n_views=views, image_size=(960, 540))
        with runtime.session_factory() as s:
            pid = create_scene_project(s, settings, scene, name="load")
            ids = list(s.execute(select(Image.id).where(Image.project_id == pid)).scalars())
    finally:
        runtime.engine.dispose()
    return pid, ids


def _env(settings: Any, port: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DLOLAB_")}
    env.pop("DATABASE_URL", None)
    env.update(
        DLOLAB_DATA_DIR=str(settings.data_dir),
        DATABASE_URL=settings.database_url,
        DLOLAB_ADMIN_TOKEN=ADMIN,
        DLOLAB_API_PORT=str(port),
        DLOLAB_QUEUE_NAME=settings.queue_name,
        PYTHONPATH=str(REPO),
    )
    if settings.broker_url:
        env["DLOLAB_BROKER_URL"] = settings.broker_url
    return env


def app_from_env() -> Any:
    """The API app on the environment's settings (uvicorn --factory, for api_processes > 1)."""
    from backend.app import create_app
    from backend.settings import Settings

    return create_app(Settings())


def _start(
    command: str, env: dict[str, str], log: Path, *, processes: int = 1
) -> subprocess.Popen[bytes]:
    args = [sys.executable, "-m", "backend.cli", "--log-level", "warning", command]
    if command == "api" and processes > 1:
        args = [sys.executable, "-m", "uvicorn", "bench.load:app_from_env", "--factory"]
        args += ["--workers", str(processes), "--port", env["DLOLAB_API_PORT"]]
        args += ["--host", "127.0.0.1", "--log-level", "warning", "--no-access-log"]
    with log.open("wb") as out:
        return subprocess.Popen(
            args,
            cwd=REPO,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _wait_healthy(base_url: str, proc: subprocess.Popen[bytes], log: Path) -> None:
    import httpx

    deadline = time.time() + 180
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the API server exited: {log.read_text()[-2000:]}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{base_url}{API}/health", timeout=2).status_code == 200:
                return
        time.sleep(0.5)
    raise RuntimeError("the API server did not answer /health within 180 s")


@contextlib.contextmanager
def service(kind: str, views: int, *, api_processes: int = 1) -> Iterator[Service]:
    """The API server and one worker on a throwaway `kind` database with the load project."""
    from backend.settings import Settings

    with (
        tempfile.TemporaryDirectory(prefix="dlolab-load-") as tmp,
        _database(kind, Path(tmp)) as (db_url, broker),
    ):
        settings = Settings(
            data_dir=Path(tmp),
            database_url=db_url,
            broker_url=broker,
            queue_name=f"dlolab-load-{uuid.uuid4().hex[:8]}",
        )
        pid, image_ids = _seed(settings, views)
        port = _free_port()
        env = _env(settings, port)
        api = _start("api", env, Path(tmp) / "api.log", processes=api_processes)
        svc = Service(f"http://127.0.0.1:{port}", db_url, pid, image_ids, procs=[api])
        try:
            _wait_healthy(svc.base_url, api, Path(tmp) / "api.log")
            svc.procs.append(_start("worker", env, Path(tmp) / "worker.log"))
            yield svc
        finally:
            for proc in reversed(svc.procs):
                _stop(proc)
            if broker:
                _flush_queue(settings)


def _flush_queue(settings: Any) -> None:
    with contextlib.suppress(Exception):
        from backend.queue import make_huey

        make_huey(settings).storage.flush_queue()


# --- the clients ------------------------------------------------------------------------------
@dataclass
class Ledger:
    """What one client did and saw: its rows' last accepted (version, width_px), its deletes,
    its accepted writes of the hot row (version it made -> width_px), and every request."""

    live: dict[int, tuple[int, float]] = field(default_factory=dict)
    keys: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    # rows it created: counted, not len(keys) (SQLite gives a deleted last row's id again)
    created: int = 0
    deleted: list[int] = field(default_factory=list)
    hot_writes: dict[int, float] = field(default_factory=dict)
    timings: list[tuple[str, float, int]] = field(default_factory=list)  # kind, ms, status
    transport_errors: Counter[str] = field(default_factory=Counter)
    unexpected: list[str] = field(default_factory=list)


class LoadClient(threading.Thread):
    """One person's client: its own user, token and connection; random operations until the
    deadline, each timed, each outcome in its ledger."""

    def __init__(self, k: int, svc: Service, token: str, shared: dict[str, Any]) -> None:
        super().__init__(daemon=True, name=f"load-client-{k}")
        self.k, self.svc, self.token, self.shared = k, svc, token, shared
        self.ledger = Ledger()
        self.rng = random.Random(1000 + k)
        self.seq = 0

    def run(self) -> None:
        import httpx

        headers = {"Authorization": f"Bearer {self.token}"}
        with httpx.Client(base_url=self.svc.base_url, headers=headers, timeout=120) as http:
            self.http = http
            self.shared["start"].wait()
            kinds, weights = zip(*WEIGHTS.items(), strict=True)
            while time.time() < self.shared["deadline"]:
                kind = self.rng.choices(kinds, weights)[0]
                try:
                    getattr(self, f"op_{kind}")()
                except httpx.HTTPError as exc:
                    self.ledger.transport_errors[f"{kind}: {type(exc).__name__}"] += 1

    def _timed(self, kind: str, method: str, url: str, **kw: Any) -> Any:
        t0 = time.perf_counter()
        r = self.http.request(method, url, **kw)
        self.ledger.timings.append((kind, (time.perf_counter() - t0) * 1000, r.status_code))
        return r

    def _unique_width(self) -> float:
        """A width no other write uses (an unchanged row keeps its version)."""
        self.seq += 1
        return round(1 + self.k + self.seq * 1e-4, 6)

    def _project(self, tail: str) -> str:
        return f"{API}/projects/{self.svc.project_id}{tail}"

    def op_create(self) -> None:
        self.seq += 1
        j = self.seq
        key = (10.0 + self.k, 10.0 + j % 500, 100.0 + j // 500)
        iid = self.rng.choice(self.svc.image_ids)
        body = {
            "category": "cable",
            "width_px": 3.0,
            "points": [[key[0], key[1]], [key[2], 300.0]],
        }
        r = self._timed("create", "POST", self._project(f"/images/{iid}/annotations"), json=body)
        if r.status_code == 201:
            aid = r.json()["id"]
            self.ledger.live[aid] = (r.json()["version"], 3.0)
            self.ledger.keys[aid] = key
            self.ledger.created += 1
        elif r.status_code < 500:
            self.ledger.unexpected.append(f"create {r.status_code}: {r.text[:200]}")

    def _own(self) -> int | None:
        return self.rng.choice(list(self.ledger.live)) if self.ledger.live else None

    def op_read(self) -> None:
        aid = self._own() if self.rng.random() < 0.7 else self.shared["hot"]
        if aid is None:
            return self.op_create()
        r = self._timed("read", "GET", self._project(f"/annotations/{aid}"))
        if r.status_code == 200 and aid in self.ledger.live:
            if r.json()["version"] != self.ledger.live[aid][0]:
                self.ledger.unexpected.append(f"read {aid}: version {r.json()['version']}")
        elif r.status_code != 200:
            self.ledger.unexpected.append(f"read {aid} {r.status_code}")
        return None

    def op_list(self) -> None:
        iid = self.rng.choice(self.svc.image_ids)
        r = self._timed("list", "GET", self._project(f"/images/{iid}/annotations?limit=50"))
        if r.status_code != 200:
            self.ledger.unexpected.append(f"list {r.status_code}")

    def op_patch(self) -> None:
        aid = self._own()
        if aid is None:
            return self.op_create()
        version, _ = self.ledger.live[aid]
        width = self._unique_width()
        r = self._timed(
            "patch",
            "PATCH",
            self._project(f"/annotations/{aid}"),
            json={"width_px": width},
            headers={"If-Match": str(version)},
        )
        if r.status_code == 200:
            self.ledger.live[aid] = (r.json()["version"], width)
        elif r.status_code < 500:  # only this client writes its rows: a 409 here is a bug
            self.ledger.unexpected.append(f"patch own {aid} {r.status_code}: {r.text[:200]}")
        return None

    def op_patch_hot(self) -> None:
        """Read the shared row and change it on that version: 200 or 409."""
        url = self._project(f"/annotations/{self.shared['hot']}")
        got = self._timed("read", "GET", url)
        if got.status_code != 200:
            return
        width = self._unique_width()
        r = self._timed(
            "patch_hot",
            "PATCH",
            url,
            json={"width_px": width},
            headers={"If-Match": got.headers["etag"]},
        )
        if r.status_code == 200:
            self.ledger.hot_writes[r.json()["version"]] = width
        elif r.status_code != 409 and r.status_code < 500:
            self.ledger.unexpected.append(f"patch hot {r.status_code}: {r.text[:200]}")

    def op_delete(self) -> None:
        if len(self.ledger.live) < 3:
            return self.op_create()
        aid = self._own()
        assert aid is not None
        r = self._timed("delete", "DELETE", self._project(f"/annotations/{aid}"))
        if r.status_code == 204:
            del self.ledger.live[aid]
            self.ledger.deleted.append(aid)
        elif r.status_code < 500:
            self.ledger.unexpected.append(f"delete {aid} {r.status_code}")
        return None

    def op_poll_job(self) -> None:
        jid = self.shared.get("job")
        if jid is None:
            return
        r = self._timed("poll_job", "GET", f"{API}/jobs/{jid}")
        if r.status_code != 200:
            self.ledger.unexpected.append(f"poll job {jid} {r.status_code}")


def _cpu_seconds(pid: int) -> float | None:
    """CPU time (user + system) of a process and its live descendants, from /proc (Linux)."""
    try:
        stats = {}
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit():
                with contextlib.suppress(OSError):
                    fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                    stats[int(entry.name)] = (int(fields[1]), int(fields[11]) + int(fields[12]))
    except OSError:
        return None
    tree, todo = set(), [pid]
    while todo:
        p = todo.pop()
        tree.add(p)
        todo.extend(c for c, (ppid, _) in stats.items() if ppid == p and c not in tree)
    ticks = sum(stats[p][1] for p in tree if p in stats)
    return ticks / os.sysconf("SC_CLK_TCK")


def _renice(pid: int, nice: int) -> None:
    """Set the niceness of a process and its live descendants (the label processes)."""
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError):
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                if int(entry.name) == pid or int(fields[1]) == pid:
                    os.setpriority(os.PRIO_PROCESS, int(entry.name), nice)


def _cpu_use(procs: list[subprocess.Popen[bytes]], before: list[float | None], seconds: float):
    """Each process's CPU over the run: seconds, and cores' worth (1.0 = one core all along)."""
    out = {}
    for name, proc, t0 in zip(("api", "worker"), procs, before, strict=False):
        t1 = _cpu_seconds(proc.pid)
        if t0 is not None and t1 is not None:
            out[name] = {"cpu_s": round(t1 - t0, 1), "cores": round((t1 - t0) / seconds, 2)}
    return out


def _label_jobs(svc: Service, shared: dict[str, Any], out: list[dict[str, Any]]) -> None:
    """Keep one label job running until the deadline (the next starts when one ends)."""
    import httpx

    headers = {"Authorization": f"Bearer {ADMIN}"}
    with httpx.Client(base_url=svc.base_url, headers=headers, timeout=120) as http:
        while time.time() < shared["deadline"]:
            r = http.post(
                f"{API}/projects/{svc.project_id}/jobs", json={"kind": "label", "correction": "cnn"}
            )
            if r.status_code != 202:
                out.append({"start": r.status_code, "detail": r.text[:300]})
                return
            shared["job"] = jid = r.json()["id"]
            t0 = time.time()
            while True:
                job = http.get(f"{API}/jobs/{jid}").json()
                if job["status"] in ("succeeded", "failed", "cancelled"):
                    break
                time.sleep(0.5)
            out.append({"id": jid, "status": job["status"], "seconds": round(time.time() - t0, 1)})


def _users(svc: Service, n: int) -> list[str]:
    """n annotators, members of the load project: one token each."""
    import httpx

    headers = {"Authorization": f"Bearer {ADMIN}"}
    tokens = []
    with httpx.Client(base_url=svc.base_url, headers=headers, timeout=60) as http:
        for k in range(n):
            user = http.post(f"{API}/users", json={"name": f"load-{k}", "role": "annotator"})
            user.raise_for_status()
            member = http.post(
                f"{API}/projects/{svc.project_id}/members",
                json={"user_id": user.json()["id"], "role": "annotator"},
            )
            member.raise_for_status()
            tokens.append(user.json()["token"])
    return tokens


def _hot_annotation(svc: Service) -> int:
    import httpx

    r = httpx.post(
        f"{svc.base_url}{API}/projects/{svc.project_id}/images/{svc.image_ids[0]}/annotations",
        headers={"Authorization": f"Bearer {ADMIN}"},
        json={"category": "cable", "width_px": 2.0, "points": [[5.0, 5.0], [900.0, 500.0]]},
        timeout=60,
    )
    r.raise_for_status()
    return int(r.json()["id"])


# --- the count --------------------------------------------------------------------------------
def _rows(svc: Service) -> dict[int, tuple[tuple[float, float, float], int, float]]:
    """The project's annotations in the database: id -> (key, version, width_px)."""
    from sqlalchemy import create_engine, select

    from backend.orm import Annotation

    engine = create_engine(svc.database_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                select(Annotation.id, Annotation.points, Annotation.version, Annotation.width_px)
                .where(Annotation.project_id == svc.project_id)
                .order_by(Annotation.id)
            ).all()
    finally:
        engine.dispose()
    return {
        r.id: ((r.points[0][0], r.points[0][1], r.points[1][0]), r.version, r.width_px)
        for r in rows
    }


def count(svc: Service, ledgers: list[Ledger], hot: int) -> dict[str, Any]:
    """The database against the clients' ledgers: lost and duplicated rows and changes, and
    the hot row's writers (one per version, the last one's value in the row)."""
    rows = _rows(svc)
    hot_row = rows.pop(hot)
    expected = {aid: (lg.keys[aid], *state) for lg in ledgers for aid, state in lg.live.items()}
    # (SQLite gives a new row the largest id + 1: a deleted last row's id comes back)
    deleted = set().union(*(lg.deleted for lg in ledgers)) - set(expected)
    missing = sorted(set(expected) - set(rows))
    lost_changes = sorted(
        aid
        for aid in set(expected) & set(rows)
        if rows[aid][1] != expected[aid][1] or abs(rows[aid][2] - expected[aid][2]) > 1e-9
    )
    unknown = sorted(set(rows) - set(expected))
    keys = Counter(key for key, _, _ in rows.values())
    hot_versions = sorted(v for lg in ledgers for v in lg.hot_writes)
    last = max(hot_versions, default=1)
    hot_value = next((lg.hot_writes[last] for lg in ledgers if last in lg.hot_writes), 2.0)
    return {
        "annotations_created": sum(lg.created for lg in ledgers),
        "annotations_deleted": sum(len(lg.deleted) for lg in ledgers),
        "annotations_live_per_ledgers": len(expected),
        "annotations_in_database": len(rows),
        "lost": len(missing) + len(lost_changes),
        "lost_rows": missing[:20],
        "lost_changes": lost_changes[:20],
        "duplicated": len(unknown) + sum(n - 1 for n in keys.values()),
        "rows_no_ledger_holds": unknown[:20],
        "deleted_rows_still_there": sorted(deleted & set(rows))[:20],
        "hot_row": {
            "accepted_writes": len(hot_versions),
            "one_writer_per_version": hot_versions == list(range(2, last + 1)),
            "version_in_database": hot_row[1],
            "last_writers_value_stands": hot_row[1] == last and abs(hot_row[2] - hot_value) < 1e-9,
        },
    }


def _percentiles(ms: list[float]) -> dict[str, Any]:
    import numpy as np

    if not ms:
        return {"n": 0}
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {
        "n": len(ms),
        "p50_ms": round(float(p50), 1),
        "p95_ms": round(float(p95), 1),
        "p99_ms": round(float(p99), 1),
        "max_ms": round(max(ms), 1),
    }


def latencies(ledgers: list[Ledger], seconds: float) -> dict[str, Any]:
    """p50/p95/p99 per route kind, the status codes, and the requests per second."""
    timings = [t for lg in ledgers for t in lg.timings]
    statuses = Counter(status for _, _, status in timings)
    return {
        "requests": len(timings),
        "requests_per_s": round(len(timings) / seconds, 1),
        "by_kind": {k: _percentiles([ms for kind, ms, _ in timings if kind == k]) for k in KINDS},
        "status_5xx": sum(n for s, n in statuses.items() if s >= 500),
        "status_409": statuses.get(409, 0),
        "statuses": {str(s): n for s, n in sorted(statuses.items())},
        "transport_errors": dict(sum((lg.transport_errors for lg in ledgers), Counter())),
        "unexpected": [u for lg in ledgers for u in lg.unexpected][:20],
    }


def run_one(kind: str, options: Options) -> dict[str, Any]:
    """One database: the service, the users, the hot row, the label jobs, the clients."""
    with service(kind, options.views, api_processes=options.api_processes) as svc:
        tokens = _users(svc, options.clients)
        hot = _hot_annotation(svc)
        shared: dict[str, Any] = {"start": threading.Event(), "hot": hot, "deadline": 0.0}
        clients = [LoadClient(k, svc, t, shared) for k, t in enumerate(tokens)]
        for c in clients:
            c.start()
        jobs: list[dict[str, Any]] = []
        shared["deadline"] = time.time() + 3600  # the first label job starts before the load
        jobs_thread = threading.Thread(target=_label_jobs, args=(svc, shared, jobs), daemon=True)
        if options.label_jobs:
            jobs_thread.start()
        while shared.get("job") is None and jobs_thread.is_alive():
            time.sleep(0.1)
        if options.worker_nice:
            _renice(svc.procs[1].pid, options.worker_nice)
        load_before = os.getloadavg()
        cpu_before = [_cpu_seconds(p.pid) for p in svc.procs]
        t0 = time.time()
        shared["deadline"] = t0 + options.duration_s
        shared["start"].set()
        for c in clients:
            c.join()
        seconds = time.time() - t0
        cpu = _cpu_use(svc.procs, cpu_before, seconds)
        if options.label_jobs:
            jobs_thread.join(timeout=600)
        ledgers = [c.ledger for c in clients]
        out: dict[str, Any] = {
            "clients": options.clients,
            "seconds": round(seconds, 1),
            "queue": "redis" if kind == "postgres" and _redis_or_none() else "embedded",
            "api_server": "one uvicorn process (python -m backend.cli api), sync routes in "
            "its thread pool"
            if options.api_processes == 1
            else f"uvicorn --workers {options.api_processes} (the same app)",
            "label_jobs": jobs,
            "cpu": cpu,
            "worker_nice": options.worker_nice,
            "cores": os.cpu_count(),
            # the machine's 1-minute load average as the clients started and ended (other
            # work on it slows every figure)
            "load_average_1min": [round(load_before[0], 1), round(os.getloadavg()[0], 1)],
            **latencies(ledgers, seconds),
        }
        api_cpu = cpu.get("api", {}).get("cpu_s")
        if api_cpu is not None and out["requests"]:
            out["api_cpu_ms_per_request"] = round(1000 * api_cpu / out["requests"], 1)
        out.update(count(svc, ledgers, hot))
    return out


def bench(
    *,
    clients: int | None = None,
    duration_s: float | None = None,
    databases: tuple[str, ...] | None = None,
    views: int | None = None,
) -> dict[str, Any]:
    """The load bench on each database (a database that cannot be reached is reported)."""
    options = Options.from_env(
        clients=clients, duration_s=duration_s, databases=databases, views=views
    )
    out: dict[str, Any] = {"target": "p95 < 200 ms for annotation reads and writes (PostgreSQL)"}
    for kind in options.databases:
        try:
            out[kind] = run_one(kind, options)
        except Exception as exc:  # noqa: BLE001 - one database's failure must not hide the other
            out[kind] = {"error": f"{type(exc).__name__}: {exc}"}
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(bench(), indent=2))
