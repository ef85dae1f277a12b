"""`make bench` section `scene`: how long the 3D view's reads take on a large project.

A temporary SQLite database with one project of `n_images` posed images (rows only: the scene
reads no pixels), `n_instances` pen-labelled instances, a machine mask per instance per image
and a refinement over every view (what a refined label job leaves); times
`backend.services.scene.project_scene` (the whole description) and `project_scene_version`
(what the viewer polls every second), p50 and max of `repeats` runs each, in ms; and the
scene again after `gc.freeze()` (the collector's full passes otherwise walk every object the
process holds: about half of a build's time)."""

from __future__ import annotations

import gc
import math
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import insert


def _pose(k: int, n: int) -> list[list[float]]:
    """A flange pose on a ring above the table, looking down at (0.45, 0, 0)."""
    a = 2 * math.pi * k / max(n, 1)
    T = np.eye(4)
    c, s = math.cos(a), math.sin(a)
    T[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.45 + 0.3 * math.cos(a), 0.3 * math.sin(a), 0.5]
    return T.tolist()


def build_project(session: Any, *, n_images: int, n_instances: int) -> int:
    """Insert the bench project's rows directly; returns its id."""
    from backend.orm import Camera, Image, Instance, Mask, Project, Refinement

    project = Project(name="bench: scene", categories=["cable"])
    session.add(project)
    session.flush()
    pid = project.id
    cam = Camera(project_id=pid, width=960, height=540, fx=700, fy=700, cx=480, cy=270, dist=[])
    session.add(cam)
    session.flush()
    session.execute(
        insert(Image),
        [
            {
                "project_id": pid,
                "camera_id": cam.id,
                "file_name": f"view_{k:05d}.png",
                "storage_key": f"bench/{k:05d}.png",
                "media_type": "image/png",
                "width": 960,
                "height": 540,
                "sha256": f"{k:064x}",
                "T_robot_flange": _pose(k, n_images),
            }
            for k in range(n_images)
        ],
    )
    rng = np.random.default_rng(0)
    inst_ids = []
    for _ in range(n_instances):
        s = np.linspace(0, 0.5, 26)
        y0, bend = rng.uniform(-0.25, 0.25), rng.uniform(-0.05, 0.05)
        pts = np.stack([0.2 + s, y0 + bend * np.sin(2 * np.pi * s), np.full_like(s, 0.008)], 1)
        inst = Instance(
            project_id=pid, category="cable", diameter=0.008, frame="robot", points=pts.tolist()
        )
        session.add(inst)
        session.flush()
        inst_ids.append(inst.id)
    image_ids = [i for (i,) in session.query(Image.id).filter(Image.project_id == pid)]
    rle = {"size": [540, 960], "counts": "PP`0"}
    masks = [
        {
            "project_id": pid,
            "image_id": iid,
            "source": "instance",
            "instance_id": inst_id,
            "category": "cable",
            "origin": "machine",
            "rle": rle,
            "area": 1,
            "bbox": [0, 0, 1, 1],
            "info": {},
        }
        for iid in image_ids
        for inst_id in inst_ids
    ]
    for a in range(0, len(masks), 5000):
        session.execute(insert(Mask), masks[a : a + 5000])
    session.add(
        Refinement(
            project_id=pid,
            instances=[
                {"id": i, "centreline_robot": [[0.2 + 0.0025 * k, 0.0, 0.004] for k in range(200)]}
                for i in inst_ids
            ],
            views=[
                {
                    "image_id": iid,
                    "T_robot_camera": _pose(k, n_images),
                    "correction_mm": 1.0,
                    "correction_deg": 0.1,
                }
                for k, iid in enumerate(image_ids)
            ],
            info={},
        )
    )
    session.commit()
    return pid


def _times(fn: Any, repeats: int) -> dict[str, float]:
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ms.append(1000 * (time.perf_counter() - t0))
    return {"p50_ms": round(statistics.median(ms), 2), "max_ms": round(max(ms), 2)}


def bench(n_images: int = 2000, n_instances: int = 20, repeats: int = 7) -> dict[str, Any]:
    """The scene's and its version's build times on a fresh SQLite project (see the module)."""
    import json

    from backend.auth import Principal
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.services.scene import project_scene, project_scene_version
    from backend.settings import Settings

    admin = Principal(user_id=None, name="bench", role="admin")
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(data_dir=Path(tmp), admin_token="bench", queue_name="bench-scene")
        runtime = build_runtime(settings)
        upgrade(settings, engine=runtime.engine)
        t0 = time.perf_counter()
        with runtime.session_factory() as s:
            pid = build_project(s, n_images=n_images, n_instances=n_instances)
        setup_s = time.perf_counter() - t0
        with runtime.session_factory() as s:
            scene = project_scene(s, admin, pid)
            size = len(json.dumps(scene))
            full = _times(lambda: project_scene(s, admin, pid), repeats)
            version = _times(lambda: project_scene_version(s, pid), max(repeats, 20))
            # the same with the process's objects so far frozen out of the collector's passes
            # (gc.freeze() after start-up: its full passes then skip torch, SQLAlchemy, ...)
            gc.freeze()
            try:
                frozen = _times(lambda: project_scene(s, admin, pid), repeats)
            finally:
                gc.unfreeze()
        runtime.engine.dispose()
    return {
        "images": n_images,
        "instances": n_instances,
        "masks": n_images * n_instances,
        "frustums": len(scene["frustums"]),
        "json_bytes": size,
        "setup_s": round(setup_s, 2),
        "project_scene": full,
        "project_scene_version": version,
        "project_scene_gc_frozen": frozen,
        "repeats": repeats,
        "load_avg_1m": round(os.getloadavg()[0], 2),  # the machine's other work moves the times
    }


if __name__ == "__main__":
    import json

    print(json.dumps(bench(), indent=2))
