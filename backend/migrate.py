"""Apply Alembic migrations programmatically (make run, tests, the CLI)."""

from __future__ import annotations

import logging
from pathlib import Path

# alembic's plugin and migration-step INFO lines are library chatter: its logger at WARNING
logging.getLogger("alembic").setLevel(logging.WARNING)

from alembic import command  # noqa: E402
from alembic.config import Config  # noqa: E402
from sqlalchemy.engine import Engine  # noqa: E402

from backend.db import make_engine  # noqa: E402
from backend.settings import Settings  # noqa: E402

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"


def alembic_config(url: str) -> Config:
    """An Alembic Config pointing at our migrations and the given database."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def upgrade(settings: Settings, *, engine: Engine | None = None) -> None:
    """Bring the database to the newest schema."""
    engine = engine or make_engine(settings)
    cfg = alembic_config(settings.resolved_database_url)
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")
