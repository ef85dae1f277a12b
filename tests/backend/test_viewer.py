"""The viser view draws what the database holds: camera poses, pen points, planned shapes."""

from __future__ import annotations

import socket

import numpy as np

from backend.orm import Camera, Image, Instance, PlanningSession, PlanningStep, Project
from backend.viewer import _fingerprint, draw, rotation_to_wxyz, scene_snapshot


def test_rotation_to_wxyz_round_trip():
    from scipy.spatial.transform import Rotation

    for seed in range(5):
        R = Rotation.random(random_state=seed)
        w, x, y, z = rotation_to_wxyz(R.as_matrix())
        assert np.allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), R.as_matrix(), atol=1e-9)


def test_snapshot_and_draw(tmp_path):
    import viser

    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings

    settings = Settings(data_dir=tmp_path)
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    T_rt = np.eye(4)
    T_rt[:3, 3] = [1.0, 0.0, 0.0]
    with runtime.session_factory.begin() as s:
        p = Project(name="v", categories=["cable"], T_robot_tracker=T_rt.tolist())
        s.add(p)
        s.flush()
        cam = Camera(
            project_id=p.id, width=640, height=480, fx=500, fy=500, cx=320, cy=240, dist=[]
        )
        s.add(cam)
        s.flush()
        s.add(
            Image(
                project_id=p.id,
                camera_id=cam.id,
                file_name="a",
                storage_key="k",
                media_type="image/png",
                width=640,
                height=480,
                sha256="0" * 64,
                T_robot_flange=np.eye(4).tolist(),
            )
        )
        s.add(
            Instance(
                project_id=p.id,
                category="cable",
                diameter=0.005,
                frame="tracker",
                points=[[0, 0, 0], [0.1, 0, 0]],
            )
        )
        ps = PlanningSession(
            name="s", length=0.3, mass=0.05, kd=15, kb=0.75, target=np.zeros((16, 2)).tolist()
        )
        s.add(ps)
        s.flush()
        s.add(
            PlanningStep(
                session_id=ps.id,
                index=0,
                observed=np.ones((16, 2)).tolist(),
                error=0.1,
                predicted=np.ones((16, 2)).tolist(),
                info={
                    "grasp_before": {"x": 0, "y": 0, "yaw": 0},
                    "grasp_after": {"x": 0.1, "y": 0, "yaw": 0.2},
                },
            )
        )
    with runtime.session_factory() as s:
        snap = scene_snapshot(s)
    proj = snap["projects"][0]
    assert len(proj["poses"]) == 1 and np.allclose(proj["instances"][0][1][:, 0], [1.0, 1.1])
    assert snap["sessions"][0]["steps"][0]["grasp_after"]["x"] == 0.1
    key = _fingerprint(snap)
    snap["projects"][0]["instances"][0][1][0, 0] += 0.001
    assert _fingerprint(snap) != key
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = viser.ViserServer(host="127.0.0.1", port=port)
    try:
        draw(server, snap)
    finally:
        server.stop()
