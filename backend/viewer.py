"""The viser 3D view: robot trajectory (camera frustums), tracked points, and planned shapes."""

from __future__ import annotations

import contextlib
import io
import logging
import signal
import threading
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation
from sqlalchemy import select

from backend.db import make_engine, make_session_factory
from backend.settings import Settings

log = logging.getLogger("dlolab.viewer")


def rotation_to_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    """(3, 3) rotation -> unit quaternion (w, x, y, z) with w >= 0 (scipy's canonical form)."""
    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat(canonical=True)
    return (float(w), float(x), float(y), float(z))


def scene_snapshot(session: Any) -> dict[str, Any]:
    """What to draw, read from the database: per project its camera poses and 3D instances."""
    from backend.orm import Camera, Image, Instance, PlanningSession, Project

    projects = []
    for project in session.execute(select(Project).order_by(Project.id)).scalars():
        T_fc = np.array(project.T_flange_camera) if project.T_flange_camera else np.eye(4)
        T_rt = np.array(project.T_robot_tracker) if project.T_robot_tracker else np.eye(4)
        cams = {
            c.id: c
            for c in session.execute(
                select(Camera).where(Camera.project_id == project.id)
            ).scalars()
        }
        poses = []
        for image in session.execute(
            select(Image)
            .where(Image.project_id == project.id, Image.T_robot_flange.is_not(None))
            .order_by(Image.id)
            .limit(500)
        ).scalars():
            cam = cams.get(image.camera_id) if image.camera_id else None
            fov = 2 * np.arctan2(cam.height / 2, cam.fy) if cam else 0.8
            aspect = cam.width / cam.height if cam else 4 / 3
            poses.append(
                (image.id, np.array(image.T_robot_flange) @ T_fc, float(fov), float(aspect))
            )
        instances = []
        for inst in session.execute(
            select(Instance).where(Instance.project_id == project.id)
        ).scalars():
            pts = np.asarray(inst.points, dtype=float)
            if inst.frame == "tracker":
                pts = (T_rt[:3, :3] @ pts.T).T + T_rt[:3, 3]
            instances.append((inst.id, pts))
        projects.append(
            {"id": project.id, "name": project.name, "poses": poses, "instances": instances}
        )
    sessions = []
    for ps in session.execute(
        select(PlanningSession).order_by(PlanningSession.id.desc()).limit(5)
    ).scalars():
        steps = [
            {
                "index": st.index,
                "observed": np.asarray(st.observed),
                "predicted": np.asarray(st.predicted) if st.predicted else None,
                "grasp_before": st.info.get("grasp_before"),
                "grasp_after": st.info.get("grasp_after"),
            }
            for st in ps.steps
        ]
        sessions.append({"id": ps.id, "target": np.asarray(ps.target), "steps": steps})
    return {"projects": projects, "sessions": sessions}


def _fingerprint(snap: dict[str, Any]) -> str:
    """A cheap change detector over everything drawn (repr of arrays elides their middle)."""
    import hashlib

    h = hashlib.sha1()
    for proj in snap["projects"]:
        h.update(repr((proj["id"], [(i, f, a) for i, _, f, a in proj["poses"]])).encode())
        for _, T, _, _ in proj["poses"]:
            h.update(np.ascontiguousarray(T).tobytes())
        for inst_id, pts in proj["instances"]:
            h.update(repr(inst_id).encode() + np.ascontiguousarray(pts).tobytes())
    for ps in snap["sessions"]:
        h.update(repr((ps["id"], len(ps["steps"]))).encode() + ps["target"].tobytes())
    return h.hexdigest()


def draw(server: Any, snap: dict[str, Any]) -> None:
    """Replace the scene with a snapshot."""
    palette = [(230, 80, 60), (60, 160, 230), (90, 200, 90), (230, 180, 40), (180, 90, 220)]
    for k, proj in enumerate(snap["projects"]):
        root = f"/projects/p{proj['id']}"
        offset = np.array([k * 1.5, 0.0, 0.0])
        for image_id, T, fov, aspect in proj["poses"]:
            server.scene.add_camera_frustum(
                f"{root}/cameras/img{image_id}",
                fov=fov,
                aspect=aspect,
                scale=0.03,
                wxyz=rotation_to_wxyz(T[:3, :3]),
                position=tuple(T[:3, 3] + offset),
                color=(120, 120, 120),
            )
        for j, (inst_id, pts) in enumerate(proj["instances"]):
            color = palette[j % len(palette)]
            server.scene.add_point_cloud(
                f"{root}/instances/i{inst_id}",
                points=(pts + offset).astype(np.float32),
                colors=np.tile(np.array(color, dtype=np.uint8), (len(pts), 1)),
                point_size=0.006,
            )
    for k, ps in enumerate(snap["sessions"]):
        root = f"/planning/s{ps['id']}"
        z = np.zeros((len(ps["target"]), 1))
        base = np.array([0.0, -1.0 - 0.6 * k, 0.0])
        target = np.hstack([ps["target"], z]) + base
        server.scene.add_spline_catmull_rom(
            f"{root}/target",
            points=target,
            color=(40, 200, 40),
            thickness=3.0,
            thickness_units="screen",
        )
        if ps["steps"]:
            last = ps["steps"][-1]
            lift = lambda xy, base=base: np.hstack([xy, np.zeros((len(xy), 1))]) + base  # noqa: E731
            server.scene.add_spline_catmull_rom(
                f"{root}/observed",
                points=lift(last["observed"]),
                color=(220, 60, 60),
                thickness=3.0,
                thickness_units="screen",
            )
            if last["predicted"] is not None:
                server.scene.add_spline_catmull_rom(
                    f"{root}/predicted",
                    points=lift(last["predicted"]),
                    color=(240, 170, 40),
                    thickness=2.0,
                    thickness_units="screen",
                )
            if last["grasp_before"] and last["grasp_after"]:
                a, b = last["grasp_before"], last["grasp_after"]
                seg = np.array([[[a["x"], a["y"], 0.01], [b["x"], b["y"], 0.01]]]) + base
                server.scene.add_line_segments(
                    f"{root}/grasp",
                    points=seg,
                    colors=np.array([[[60, 60, 240], [60, 60, 240]]]),
                    thickness=4.0,
                    thickness_units="screen",
                )


def run_viewer(
    settings: Settings, *, refresh_s: float = 5.0, stop: threading.Event | None = None
) -> None:
    """Serve the 3D view, redrawing from the database every `refresh_s` seconds, until `stop`
    is set (or, without `stop`, SIGINT/SIGTERM: a clean stop, no traceback)."""
    import viser

    if stop is None:
        stop = threading.Event()
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                signal.signal(signum, lambda *_: stop.set())
    with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: run prints the URL
        server = viser.ViserServer(host=settings.host, port=settings.viewer_port, verbose=False)
    server.scene.add_grid("/table", width=2.0, height=2.0, cell_size=0.1)
    server.scene.add_frame("/robot", axes_length=0.15, axes_radius=0.004)
    factory = make_session_factory(make_engine(settings))
    log.info("viewer.started port=%s", settings.viewer_port)
    last = None
    while not stop.is_set():
        try:
            with factory() as session:
                snap = scene_snapshot(session)
            key = _fingerprint(snap)
            if key != last:
                draw(server, snap)
                last = key
        except Exception:  # noqa: BLE001 - e.g. tables not migrated yet; retry next round
            log.exception("viewer.refresh_failed")
        stop.wait(refresh_s)
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()
