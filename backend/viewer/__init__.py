"""The viser 3D view (docs/VIEWER.md): signed-in visitors see the projects and planning
sessions they may see, drawn from their scene descriptions (docs/SCENE.md).

`run_viewer` is imported lazily so that the API, which only mints tickets
(backend.viewer.tickets), never loads viser.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from backend.settings import Settings


def run_viewer(
    settings: Settings, *, refresh_s: float = 1.0, stop: threading.Event | None = None
) -> None:
    """Serve the 3D view until stopped (backend.viewer.server.run_viewer)."""
    from backend.viewer.server import run_viewer as serve

    serve(settings, refresh_s=refresh_s, stop=stop)


__all__ = ["run_viewer"]
