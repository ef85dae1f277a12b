"""The huey queue: SQLite in the data dir by default, Redis when DLOLAB_BROKER_URL says so."""

from __future__ import annotations

from pathlib import Path

from huey import Huey, RedisHuey, SqliteHuey

from backend.settings import Settings


def make_huey(settings: Settings) -> Huey:
    """The queue engine for these settings (messages carry only a job id)."""
    url = settings.broker_url
    if url and (url.startswith("redis://") or url.startswith("rediss://")):
        return RedisHuey(name=settings.queue_name, url=url, results=False)
    if url and not url.startswith("sqlite"):
        raise ValueError(f"DLOLAB_BROKER_URL must be redis://... or sqlite:///path, got {url!r}")
    path: str | Path = settings.queue_path
    if url and url.startswith("sqlite:///"):
        path = url[len("sqlite:///") :]
    settings.ensure_dirs()
    return SqliteHuey(name=settings.queue_name, filename=str(path), results=False)


def queue_health(huey: Huey) -> dict[str, object]:
    """Whether the queue storage answers, and how many messages wait."""
    try:
        return {"ok": True, "backend": type(huey).__name__, "pending": huey.pending_count()}
    except Exception as exc:  # noqa: BLE001 - health reports any storage failure
        return {"ok": False, "backend": type(huey).__name__, "error": str(exc)}
