"""The 3D view's draw times (docs/VIEWER.md): a project of 2000 posed images and 20 instances,
built as rows in a temporary SQLite database, drawn into an in-process viser server (no
browser): the first full draw, the thumbnails after it, a poll that finds nothing new, and the
redraw after one change (one instance moved), each in ms."""

from __future__ import annotations

import contextlib
import io
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np


@dataclass
class LocalClient:
    """Stands in for a browser tab: a ClientView drawing into the server's own scene and GUI
    (what a client handle offers, minus the websocket)."""

    server: Any
    client_id: int = 0
    scene: Any = field(init=False)
    gui: Any = field(init=False)

    def __post_init__(self) -> None:
        self.scene = self.server.scene
        self.gui = self.server.gui

    def atomic(self) -> Any:
        """As ClientHandle.atomic."""
        return self.server.atomic()

    def flush(self) -> None:
        """As ClientHandle.flush."""
        self.server.flush()


def _pose(k: int, n: int) -> np.ndarray:
    """T_robot_flange on an ellipsoid around (0.45, 0, 0), looking at its centre."""
    az = 2 * np.pi * k / n
    zen = 0.3 + 0.5 * (k % 7) / 7
    c = np.array([0.45, 0.0, 0.0])
    pos = c + [0.3 * np.sin(zen) * np.sin(az), -0.3 * np.sin(zen) * np.cos(az), 0.35 * np.cos(zen)]
    z = c - pos
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, pos
    return T


def build_project(
    session: Any, settings: Any, *, n_images: int, n_instances: int, owner_id: int | None = None
) -> int:
    """A project with one camera, `n_images` posed images (small distinct PNGs) and
    `n_instances` pen-labelled instances, as rows; returns its id."""
    from backend.orm import Camera, Image, Instance, Project
    from backend.storage import store_bytes

    settings.ensure_dirs()
    project = Project(name="viewer-bench", categories=["cable"], owner_id=owner_id)
    session.add(project)
    session.flush()
    cam = Camera(project_id=project.id, width=160, height=90, fx=150, fy=150, cx=80, cy=45, dist=[])
    session.add(cam)
    session.flush()
    rng = np.random.default_rng(0)
    for k in range(n_images):
        img = np.full((90, 160, 3), 120 + (k % 100), np.uint8)
        cv2.line(img, (10, 10 + k % 70), (150, 80 - k % 70), (20, 20, 200), 3)
        data = cv2.imencode(".png", img)[1].tobytes()
        key, sha = store_bytes(settings.images_dir, data, suffix=".png")
        session.add(
            Image(
                project_id=project.id,
                camera_id=cam.id,
                file_name=f"view{k:05d}.png",
                storage_key=key,
                media_type="image/png",
                width=160,
                height=90,
                sha256=sha,
                T_robot_flange=_pose(k, n_images).tolist(),
            )
        )
    for j in range(n_instances):
        x = np.linspace(0.3, 0.6, 12)
        y = -0.2 + 0.4 * j / max(1, n_instances - 1) + 0.01 * rng.standard_normal(12)
        session.add(
            Instance(
                project_id=project.id,
                category="cable",
                diameter=0.006,
                frame="robot",
                points=np.stack([x, y, np.full(12, 0.006)], 1).tolist(),
            )
        )
    session.commit()
    return int(project.id)


def bench(*, n_images: int = 2000, n_instances: int = 20) -> dict[str, Any]:
    """Draw times in ms for a project of `n_images` posed images and `n_instances` instances."""
    from sqlalchemy import select

    from backend.auth import Principal
    from backend.migrate import upgrade
    from backend.orm import Instance
    from backend.runtime import build_runtime
    from backend.settings import Settings
    from backend.viewer.client import ClientView, SignedIn
    from backend.viewer.elements import build_elements
    from backend.viewer.server import ViewerApp

    admin = Principal(user_id=None, name="bench", role="admin")
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(data_dir=Path(tmp))
        runtime = build_runtime(settings)
        upgrade(settings, engine=runtime.engine)
        t0 = time.perf_counter()
        with runtime.session_factory() as s:
            pid = build_project(s, settings, n_images=n_images, n_instances=n_instances)
        build_s = time.perf_counter() - t0
        app = ViewerApp(settings, runtime.session_factory, port=0)
        try:
            view = ClientView(app, LocalClient(app.server), address="bench")
            view.sign_in(SignedIn(admin))
            view.choice = None
            # the first full draw, as a visitor who picks the project gets it
            view.thumbnail_budget_s = 0.0  # (the thumbnails are measured on their own below)
            t0 = time.perf_counter()
            view.open("project", pid)
            first_ms = (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
            n_thumbs = view.painter.fill_thumbnails(budget_s=60.0)
            thumbs_ms = (time.perf_counter() - t0) * 1e3
            n_nodes = len(view.painter.drawn)
            # split of the first draw: the scene query, the elements, the viser calls
            with runtime.session_factory() as s:
                from backend.viewer import data

                t0 = time.perf_counter()
                scene = data.load_scene(s, admin, "project", pid)
                scene_ms = (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
            build_elements(scene)
            elements_ms = (time.perf_counter() - t0) * 1e3
            # a poll that finds nothing new
            t0 = time.perf_counter()
            drew = view.refresh()
            noop_ms = (time.perf_counter() - t0) * 1e3
            assert not drew
            # one change: an instance moves 1 cm
            with runtime.session_factory.begin() as s:
                inst = (
                    s.execute(select(Instance).where(Instance.project_id == pid)).scalars().first()
                )
                assert inst is not None
                inst.points = (np.asarray(inst.points) + [0.0, 0.01, 0.0]).tolist()
            before = dict(view.painter.drawn)
            t0 = time.perf_counter()
            drew = view.refresh()
            redraw_ms = (time.perf_counter() - t0) * 1e3
            assert drew
            changed = sorted(n for n, d in view.painter.drawn.items() if before.get(n) != d)
            # the same change again, the scene loaded untimed: the view's own part of a redraw
            with runtime.session_factory.begin() as s:
                inst = (
                    s.execute(select(Instance).where(Instance.project_id == pid)).scalars().first()
                )
                assert inst is not None
                inst.points = (np.asarray(inst.points) + [0.0, 0.01, 0.0]).tolist()
            with runtime.session_factory() as s:
                view.scene = data.load_scene(s, admin, "project", pid)
            t0 = time.perf_counter()
            view.repaint()
            repaint_ms = (time.perf_counter() - t0) * 1e3
        finally:
            app.stop()
            runtime.engine.dispose()
    return {
        "images": n_images,
        "instances": n_instances,
        "rows_build_s": round(build_s, 1),
        "first_draw_ms": round(first_ms, 1),
        "first_draw_scene_query_ms": round(scene_ms, 1),
        "first_draw_elements_ms": round(elements_ms, 1),
        "scene_nodes": n_nodes,
        "thumbnails": n_thumbs,
        "thumbnails_ms": round(thumbs_ms, 1),
        "poll_unchanged_ms": round(noop_ms, 2),
        "redraw_one_change_ms": round(redraw_ms, 1),
        "redraw_nodes_sent": changed,
        "redraw_elements_diff_draw_ms": round(repaint_ms, 1),
        "target_ms": 1000,
    }


if __name__ == "__main__":
    import json

    with contextlib.redirect_stdout(io.StringIO()):
        out = bench()
    print(json.dumps(out, indent=2))
