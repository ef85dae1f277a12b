"""Migrations that upgrade: the ORM matches the migrations, a database made by the first release
keeps every row through the upgrade (new columns at their defaults), and released revisions
are never edited. On SQLite and PostgreSQL."""

from __future__ import annotations

import hashlib
import json
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import create_engine, inspect, text
from sqlalchemy.engine import Engine

from tests.conftest import PG_ADMIN_DSN

VERSIONS = Path(__file__).resolve().parents[2] / "backend" / "migrations" / "versions"

# sha256 of each released revision (line endings as \n). A revision in a release is never
# edited: a database that ran it would not see the change. Add a new revision instead.
RELEASED = {
    "0001_initial_schema.py": "0025eaa8f87c1f1d796ac3149b410a464b66183501a26915a8c8625f8d51bd92",
    "0002_token_expiry_row_versions_job_chunks.py": (
        "8fa8ac8367a23bba7b0d2c04346702759394984b382f8560f16b6a260e693c21"
    ),
    "0003_64bit_seeds.py": "35331b7483fc7f9494511815b4c615a77b98ba79ca1df1b312a57dc55dd4444b",
    "0004_viewer_access_scene.py": (
        "2eba3ab090e4a329773493422b2fcf228f3dbaa6ea74f2aa443b79d36a7a4dbc"
    ),
    "0005_sessions_that_learn.py": (
        "2176000e2bc1b0a1a8411b9a36f3b20946adf867bdd2a69d153ba99113063183"
    ),
    "0006_observations_as_seen.py": (
        "2e69b7846c3b3317e8bcf8985d8eb0c9752f895a57d5f505e116556b67cf85f1"
    ),
}


@pytest.fixture(params=["sqlite", "postgres"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """An empty database: a SQLite file, or a new PostgreSQL database (dropped after)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'migrations.db'}"
        return
    import psycopg2

    name = f"dlolab_migr_{uuid.uuid4().hex[:12]}"
    admin = psycopg2.connect(PG_ADMIN_DSN)
    admin.autocommit = True
    with admin.cursor() as cur:
        cur.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"postgresql+psycopg2://postgres@127.0.0.1:5432/{name}"
    finally:
        with admin.cursor() as cur:
            cur.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.close()


def _upgrade(url: str, revision: str) -> None:
    from alembic import command

    from backend.migrate import alembic_config

    command.upgrade(alembic_config(url), revision)


def _diffs(engine: Engine) -> list[Any]:
    """What alembic autogenerate would change to make the database match the ORM."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from backend.orm import Base

    with engine.connect() as conn:
        ctx = MigrationContext.configure(
            conn, opts={"compare_type": True, "compare_server_default": True}
        )
        return compare_metadata(ctx, Base.metadata)


def test_orm_matches_the_migrations(db_url):
    """A fresh database upgraded to head is what the ORM declares (tables, columns, types,
    server defaults, indexes, foreign keys), and alembic check finds nothing to generate."""
    from alembic import command

    from backend.migrate import alembic_config

    _upgrade(db_url, "0001")
    engine = create_engine(db_url)
    try:
        # the comparison sees drift: at 0001 the versions of 0002 are missing
        missing = {(d[2], d[3].name) for d in _diffs(engine) if d[0] == "add_column"}
        assert ("annotations", "version") in missing, missing
        _upgrade(db_url, "head")
        assert _diffs(engine) == [], "the ORM and the migrations differ: add a revision"
    finally:
        engine.dispose()
    command.check(alembic_config(db_url))


T = "2026-01-02 03:04:05.000000"
IDENTITY = json.dumps([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
STAMPS = {"created_at": T, "updated_at": T}
# one or more rows in every table of the first release, by raw SQL as that release wrote them
FIRST_RELEASE_ROWS: dict[str, list[dict[str, Any]]] = {
    "users": [
        {"id": 1, "name": "ada", "role": "admin", **STAMPS},
        {"id": 2, "name": "bob", "role": "annotator", **STAMPS},
    ],
    "api_tokens": [
        {"id": 1, "user_id": 2, "token_hash": "ab" * 32, "name": "default", "last_used_at": T}
        | STAMPS
    ],
    "projects": [
        {
            "id": 1,
            "name": "cables",
            "description": "first release",
            "categories": json.dumps(["cable", "hose"]),
            "owner_id": 1,
            "T_robot_tracker": IDENTITY,
            "T_flange_camera": None,
            "table_z": 0.02,
            "calibration_info": json.dumps({"source": "set"}),
            **STAMPS,
        }
    ],
    "memberships": [{"project_id": 1, "user_id": 2, "role": "annotator"}],
    "cameras": [
        {
            "id": 1,
            "project_id": 1,
            "name": "cam",
            "width": 640,
            "height": 480,
            "fx": 500.0,
            "fy": 501.0,
            "cx": 319.5,
            "cy": 239.5,
            "dist": json.dumps([0.01, 0, 0, 0, 0]),
            **STAMPS,
        }
    ],
    "images": [
        {
            "id": 1,
            "project_id": 1,
            "camera_id": 1,
            "file_name": "view0.png",
            "storage_key": "ab/cd.png",
            "media_type": "image/png",
            "width": 640,
            "height": 480,
            "sha256": "cd" * 32,
            "T_robot_flange": IDENTITY,
            **STAMPS,
        }
    ],
    "instances": [
        {
            "id": 1,
            "project_id": 1,
            "category": "cable",
            "diameter": 0.008,
            "frame": "tracker",
            "points": json.dumps([[0.4, 0.0, 0.01], [0.5, 0.1, 0.01]]),
            **STAMPS,
        }
    ],
    "annotations": [
        {
            "id": 1,
            "project_id": 1,
            "image_id": 1,
            "category": "hose",
            "width_px": 6.5,
            "points": json.dumps([[10, 20], [200, 220]]),
            **STAMPS,
        }
    ],
    "jobs": [
        {
            "id": 1,
            "kind": "label",
            "project_id": 1,
            "created_by": 2,
            "status": "succeeded",
            "progress": 1.0,
            "message": "done",
            "params": json.dumps({"kind": "label", "correction": "cnn"}),
            "result": json.dumps({"masks": 2}),
            "error": None,
            "attempts": 1,
            "max_attempts": 3,
            "cancel_requested": False,
            "started_at": T,
            "finished_at": T,
            "heartbeat_at": T,
            "enqueued_at": T,
            "worker": "host:1",
            **STAMPS,
        }
    ],
    "masks": [
        {
            "id": 1,
            "project_id": 1,
            "image_id": 1,
            "source": "instance",
            "instance_id": 1,
            "annotation_id": None,
            "category": "cable",
            "origin": "machine",
            "rle": json.dumps({"size": [480, 640], "counts": "abc"}),
            "area": 120,
            "bbox": json.dumps([1, 2, 3, 4]),
            "score": 0.9,
            "correction": "cnn",
            "model": "corrector",
            "weights_sha256": "ef" * 32,
            "job_id": 1,
            "info": json.dumps({}),
            **STAMPS,
        },
        {
            "id": 2,
            "project_id": 1,
            "image_id": 1,
            "source": "annotation",
            "instance_id": None,
            "annotation_id": 1,
            "category": "hose",
            "origin": "human",
            "rle": json.dumps({"size": [480, 640], "counts": "xyz"}),
            "area": 80,
            "bbox": json.dumps([5, 6, 7, 8]),
            "score": None,
            "correction": "human",
            "model": None,
            "weights_sha256": None,
            "job_id": None,
            "info": json.dumps({"note": "edited"}),
            **STAMPS,
        },
    ],
    "gt_masks": [
        {
            "id": 1,
            "project_id": 1,
            "image_id": 1,
            "category": "cable",
            "rle": json.dumps({"size": [480, 640], "counts": "gt"}),
            "area": 100,
            "external_id": 77,
            **STAMPS,
        }
    ],
    "planning_sessions": [
        {
            "id": 1,
            "owner_id": 2,
            "project_id": 1,
            "name": "loop",
            "length": 0.3,
            "mass": 0.05,
            "kd": 10.0,
            "kb": 0.5,
            "params_source": "given",
            "estimation": json.dumps({}),
            "target_kind": "U",
            "target": json.dumps([[0.4, 0.0], [0.5, 0.0]]),
            "options": json.dumps({"horizon": 1}),
            **STAMPS,
        }
    ],
    "planning_steps": [
        {
            "id": k + 1,
            "session_id": 1,
            "index": k,
            "observed": json.dumps([[0.4, 0.0], [0.5, 0.01 * k]]),
            "error": 0.05 / (k + 1),
            "action": json.dumps({"edge": 3, "dx": 0.01, "dy": 0.0, "dtheta": 0.1}),
            "predicted": json.dumps([[0.4, 0.0], [0.5, 0.0]]),
            "predicted_error": 0.01,
            "info": json.dumps({}),
            **STAMPS,
        }
        for k in range(2)
    ],
    "datasets": [
        {
            "id": 1,
            "owner_id": 1,
            "name": "sim",
            "n_samples": 1000,
            "seed": 3,
            "shard_size": 500,
            "path": "datasets/1",
            "status": "succeeded",
            "job_id": 1,
            "manifest": json.dumps({"shards": 2}),
            **STAMPS,
        }
    ],
}
# columns added since the first release, and the value an upgraded row gets
ADDED_SINCE_FIRST_RELEASE = {
    ("projects", "version"): 1,
    ("instances", "version"): 1,
    ("annotations", "version"): 1,
    ("masks", "version"): 1,
    ("api_tokens", "expires_at"): None,
    ("api_tokens", "revoked_at"): None,
    ("api_tokens", "role"): None,
    ("jobs", "parent_id"): None,
    ("users", "password_hash"): None,
    ("projects", "trajectory"): None,
    ("planning_sessions", "status"): "active",
    ("planning_sessions", "prior_observations"): None,
    ("planning_steps", "estimate"): None,
    ("planning_steps", "executed_action"): None,
    ("planning_steps", "hold_reason"): None,
    ("planning_steps", "observation"): None,
    ("images", "recording_id"): None,
    ("instances", "recording_id"): None,
    ("masks", "review"): "pending",
    ("masks", "reviewed_by"): None,
    ("masks", "reviewed_at"): None,
    ("planning_sessions", "segmenter_id"): None,
}


def _insert(engine: Engine) -> None:
    with engine.begin() as conn:
        for table, rows in FIRST_RELEASE_ROWS.items():
            for row in rows:
                cols = ", ".join(f'"{c}"' for c in row)
                marks = ", ".join(f":{c}" for c in row)
                conn.execute(text(f'INSERT INTO "{table}" ({cols}) VALUES ({marks})'), row)


def _snapshot(engine: Engine) -> dict[str, list[dict[str, Any]]]:
    """Every row of every table the first release has, in primary-key order."""
    out = {}
    with engine.connect() as conn:
        for table in FIRST_RELEASE_ROWS:
            pk = inspect(conn).get_pk_constraint(table)["constrained_columns"]
            order = ", ".join(f'"{c}"' for c in pk)
            rows = conn.execute(text(f'SELECT * FROM "{table}" ORDER BY {order}')).mappings()
            out[table] = [dict(r) for r in rows]
    return out


def test_upgrading_a_first_release_database_keeps_every_row(db_url):
    _upgrade(db_url, "0001")
    engine = create_engine(db_url)
    try:
        tables = set(inspect(engine).get_table_names()) - {"alembic_version"}
        assert tables == set(FIRST_RELEASE_ROWS), "give every first-release table a row"
        _insert(engine)
        before = _snapshot(engine)
        assert {t: len(r) for t, r in before.items()} == {
            t: len(r) for t, r in FIRST_RELEASE_ROWS.items()
        }
        _upgrade(db_url, "head")
        after = _snapshot(engine)
    finally:
        engine.dispose()
    for table, rows in before.items():
        assert len(after[table]) == len(rows), table
        for old, new in zip(rows, after[table], strict=True):
            # every value of the first release is there, unchanged
            assert {c: new[c] for c in old} == old, table
            added = {(table, c): v for c, v in new.items() if c not in old}
            expected = {k: v for k, v in ADDED_SINCE_FIRST_RELEASE.items() if k[0] == table}
            assert added == expected, (
                f"{table}: columns added since the first release and their upgraded values; "
                "a new column needs its default here"
            )
    _check_through_the_orm(db_url)


def _check_through_the_orm(url: str) -> None:
    """The app reads the upgraded rows as the first release wrote them, at version 1."""
    from sqlalchemy.orm import Session

    from backend.orm import Annotation, ApiToken, Job, Mask, PlanningStep, Project

    engine = create_engine(url)
    try:
        with Session(engine) as s:
            project = s.get_one(Project, 1)
            assert (project.version, project.categories, project.table_z) == (
                1,
                ["cable", "hose"],
                0.02,
            )
            annotation = s.get_one(Annotation, 1)
            assert (annotation.version, annotation.points) == (1, [[10, 20], [200, 220]])
            masks = [s.get_one(Mask, k) for k in (1, 2)]
            assert [(m.version, m.origin, m.rle["counts"]) for m in masks] == [
                (1, "machine", "abc"),
                (1, "human", "xyz"),
            ]
            token = s.get_one(ApiToken, 1)
            assert (token.token_hash, token.expires_at, token.revoked_at, token.role) == (
                "ab" * 32,
                None,
                None,
                None,
            )
            job = s.get_one(Job, 1)
            assert (job.params["correction"], job.parent_id, job.cancel_requested) == (
                "cnn",
                None,
                False,
            )
            assert [s.get_one(PlanningStep, k).index for k in (1, 2)] == [0, 1]
            # and writes to it through the ORM bump its version
            annotation.width_px = 7.0
            s.commit()
            assert annotation.version == 2
    finally:
        engine.dispose()


def test_released_revisions_are_never_edited():
    for name, digest in RELEASED.items():
        path = VERSIONS / name
        assert path.is_file(), f"released migration {name} is gone: restore it"
        content = path.read_bytes().replace(b"\r\n", b"\n")
        assert hashlib.sha256(content).hexdigest() == digest, (
            f"released migration {name} was edited: a database that already ran it never "
            "sees the change. Restore it and add a new revision (alembic revision "
            "--autogenerate) for the change instead."
        )
