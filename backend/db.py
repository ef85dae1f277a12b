"""Engine and session factory (SQLite with WAL and foreign keys, or PostgreSQL)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from backend.settings import Settings
from backend.text_checks import forbid_nul_text


def make_engine(settings: Settings) -> Engine:
    """Build the engine for the configured database (refusing text holding a NUL:
    `backend.text_checks`)."""
    url = settings.resolved_database_url
    if url.startswith("sqlite"):
        settings.ensure_dirs()
        busy_s = settings.db_busy_timeout_s
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": busy_s})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record) -> None:  # noqa: ANN001
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=NORMAL")
            # a writer waits this long for another's lock, then fails ("database is locked":
            # a 503); Settings checks that job_stale_s outlasts it
            cur.execute(f"PRAGMA busy_timeout={int(busy_s * 1000)}")
            cur.close()

        forbid_nul_text(engine)
        return engine
    # pre-ping: a connection that died while the server was away is replaced, not used (the
    # service recovers without a restart); connect_timeout: a request fails (503) rather than
    # hangs while the server is unreachable
    connect_args = {"connect_timeout": 5} if url.startswith("postgresql") else {}
    engine = create_engine(
        url, pool_pre_ping=True, pool_size=5, max_overflow=10, connect_args=connect_args
    )
    forbid_nul_text(engine)  # PostgreSQL's driver raises on a NUL in text: a 422 instead
    return engine


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    """A session factory that keeps objects usable after commit."""
    return sessionmaker(bind=engine, expire_on_commit=False)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """One unit of work: commit on success, roll back on any error."""
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()
