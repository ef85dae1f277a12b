"""GET /health: no auth; database and queue status."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text

from backend.deps import RuntimeDep
from backend.queue import queue_health

router = APIRouter(tags=["health"])


@router.get("/health")
def health(runtime: RuntimeDep) -> Any:
    """Report whether the database and the queue answer (503 when one does not)."""
    try:
        with runtime.engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        database: dict[str, Any] = {"ok": True, "dialect": runtime.engine.dialect.name}
    except Exception as exc:  # noqa: BLE001
        database = {"ok": False, "error": str(exc)}
    queue = queue_health(runtime.huey)
    ok = database["ok"] and queue["ok"]
    body = {"status": "ok" if ok else "degraded", "database": database, "queue": queue}
    return JSONResponse(body, status_code=200 if ok else 503)
