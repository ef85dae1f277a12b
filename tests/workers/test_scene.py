"""The scene builders (workers/viewing/scene.py, docs/SCENE.md) and the gripper poses of an
action (workers/planning/grasp.py), on synthetic scenes and hand-made sessions."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from models.simulator import simulate
from workers.labeling.multiview import RefineResult
from workers.labeling.pipeline import Instance3D
from workers.planning.grasp import plan_poses
from workers.synth.scene import make_scene
from workers.viewing.scene import (
    ImageInfo,
    InstanceInfo,
    RefinementInfo,
    color_of,
    distance_to_polyline,
    motion_frames,
    pose_correction,
    project_scene,
    refinement_record,
    session_scene,
)


def _rot_z(a: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return T


@pytest.fixture(scope="module")
def scene():
    return make_scene(5, n_dlos=2, n_views=4, image_size=(320, 180), calib_error=(0.5, 0.003))


def _inputs(scene, *, refinement=None, trajectory=None):
    calib = {
        "T_robot_tracker": scene.T_robot_tracker_believed,
        "T_flange_camera": scene.T_flange_camera_believed,
        "table_z": scene.table_z,
    }
    w, h = scene.intrinsics.width, scene.intrinsics.height
    images = [
        ImageInfo(
            id=10 + i,
            file_name=f"v{i}.png",
            camera_id=3,
            width=w,
            height=h,
            T_robot_flange=scene.T_robot_flange(i).tolist(),
            n_masks=i,
        )
        for i in range(scene.n_views)
    ]
    # not drawn: no pose; a camera the project does not have
    images.append(ImageInfo(id=90, file_name="x.png", camera_id=3, width=w, height=h))
    images.append(
        ImageInfo(
            id=91,
            file_name="y.png",
            camera_id=99,
            width=w,
            height=h,
            T_robot_flange=np.eye(4).tolist(),
        )
    )
    instances = [
        InstanceInfo(
            id=5 + k,
            category="cable",
            diameter=d.diameter_m,
            frame="tracker",
            points=d.keypoints_tracker.tolist(),
        )
        for k, d in enumerate(scene.dlos)
    ]
    return project_scene(
        project={"id": 4, "name": "p"},
        calibration=calib,
        cameras={3: scene.intrinsics},
        images=images,
        instances=instances,
        refinement=refinement,
        trajectory=trajectory,
        version="v1",
    )


def test_one_frustum_per_posed_image_at_flange_times_hand_eye(scene):
    out = _inputs(scene)
    json.dumps(out)  # JSON-ready
    assert [f["image_id"] for f in out["frustums"]] == [10, 11, 12, 13]
    for i, f in enumerate(out["frustums"]):
        want = scene.T_robot_flange(i) @ scene.T_flange_camera_believed
        assert np.abs(np.asarray(f["T_robot_camera"]) - want).max() < 1e-9
        assert f["n_masks"] == i and f["refined"] is None
        assert f["thumbnail_url"] == f"/api/v1/projects/4/images/{10 + i}/thumbnail"
        assert f["fov_y"] == pytest.approx(
            2 * math.atan(scene.intrinsics.height / 2 / scene.intrinsics.fy)
        )
    assert out["kind"] == "project" and out["version"] == "v1" and out["planned"] == []


def test_centrelines_run_where_the_instances_are(scene):
    out = _inputs(scene)
    assert [i["id"] for i in out["instances"]] == [5, 6]
    for inst, dlo in zip(out["instances"], scene.dlos, strict=True):
        P = np.asarray(inst["points_robot"])
        want = dlo.keypoints_tracker @ scene.T_robot_tracker_believed[:3, :3].T
        assert np.abs(P - (want + scene.T_robot_tracker_believed[:3, 3])).max() < 1e-12
        C = np.asarray(inst["centreline_robot"])
        assert len(C) > len(P)  # the dense line, not the touch points
        # the tube's axis is half a diameter below the touched tops: every pen point within a
        # diameter of it, and it runs within a few mm of the true centreline
        assert distance_to_polyline(P, C).max() < inst["diameter"]
        assert np.median(distance_to_polyline(C, dlo.centreline_robot)) < 0.006
        assert inst["diameter"] == dlo.diameter_m and inst["refined"] is None
    assert out["instances"][0]["color"] != out["instances"][1]["color"]
    assert color_of(5) == out["instances"][0]["color"] == color_of(5)
    table = out["table"]
    xy = np.concatenate([np.asarray(i["points_robot"])[:, :2] for i in out["instances"]])
    lo = np.asarray(table["center"][:2]) - np.asarray(table["size"]) / 2
    hi = np.asarray(table["center"][:2]) + np.asarray(table["size"]) / 2
    assert (xy > lo).all() and (xy < hi).all() and table["z"] == scene.table_z


def test_refined_lines_and_views_beside_the_labelled_ones(scene):
    first = _inputs(scene)
    C = np.asarray(first["instances"][0]["centreline_robot"])
    moved = C + [0.0, 0.0, 0.002]  # 2 mm up
    T = np.asarray(first["frustums"][1]["T_robot_camera"])
    ref = RefinementInfo(
        id=1,
        job_id=8,
        created_at="2026-01-01T00:00:00",
        instances=[
            {"id": 5, "centreline_robot": moved.tolist()},
            {"id": 77, "centreline_robot": []},
        ],
        views=[
            {
                "image_id": 11,
                "T_robot_camera": T.tolist(),
                "correction_mm": 1.5,
                "correction_deg": 0.2,
            }
        ],
    )
    out = _inputs(scene, refinement=ref)
    r = out["instances"][0]["refined"]
    assert r["job_id"] == 8 and r["distance_mm"]["mean"] == pytest.approx(2.0, abs=1e-4)
    assert r["distance_mm"]["max"] == pytest.approx(2.0, abs=1e-4)
    assert out["instances"][1]["refined"] is None
    assert out["frustums"][1]["refined"]["correction_mm"] == 1.5
    assert [f["refined"] is None for f in out["frustums"]] == [True, False, True, True]
    assert out["refinement"]["job_id"] == 8


def test_planned_frustums_from_the_stored_flange_poses(scene):
    poses = [scene.T_robot_flange(0).tolist(), scene.T_robot_flange(2).tolist()]
    out = _inputs(scene, trajectory={"request": None, "poses": poses})
    assert [p["index"] for p in out["planned"]] == [0, 1]
    want = scene.T_robot_flange(2) @ scene.T_flange_camera_believed
    assert np.abs(np.asarray(out["planned"][1]["T_robot_camera"]) - want).max() < 1e-12
    assert out["planned"][0]["aspect"] == pytest.approx(320 / 180)


def test_refinement_record_measures_each_views_correction():
    T0 = np.eye(4)
    T1 = _rot_z(math.radians(2.0))
    T1[:3, 3] = [0.003, 0.004, 0.0]
    C = np.stack([np.linspace(0, 0.3, 5), np.zeros(5), np.full(5, 0.004)], 1)
    res = RefineResult(
        instances=[Instance3D(id=4, centreline_robot=C, diameter_m=0.008)],
        T_correction=np.eye(4),
        T_camera_correction=np.eye(4),
        T_robot_camera=[T1, T0],
        per_view_rms_px=np.zeros(2),
        per_view_rms_px_before=np.zeros(2),
        per_view_inlier_fraction=np.ones(2),
        inlier_fraction=0.9,
        view_used=np.ones(2, bool),
    )
    rec = refinement_record(res, [21, 22], [T0, T0])
    json.dumps(rec)
    assert [v["image_id"] for v in rec["views"]] == [21, 22]
    assert rec["views"][0]["correction_mm"] == pytest.approx(5.0)
    assert rec["views"][0]["correction_deg"] == pytest.approx(2.0)
    assert rec["views"][1]["correction_mm"] == 0.0
    assert rec["instances"] == [{"id": 4, "centreline_robot": C.tolist()}]
    res.fallback = "too few matches"
    assert refinement_record(res, [21, 22], [T0, T0])["instances"] == []
    assert pose_correction(T0, T0) == (0.0, 0.0)


SHAPE = np.stack([np.linspace(0.30, 0.60, 16), np.zeros(16)], 1)
ACTION = {"edge": 3, "dx": 0.04, "dy": -0.03, "dtheta": 0.5}


def test_plan_poses_grasp_the_edge_and_place_it_moved_and_turned():
    plan = plan_poses(SHAPE, ACTION, table_z=0.1)
    grasp, place = np.asarray(plan["grasp"]), np.asarray(plan["place"])
    mid = (SHAPE[3] + SHAPE[4]) / 2
    assert np.allclose(grasp[:3, 3], [mid[0], mid[1], 0.1])
    assert np.allclose(grasp[:3, 2], [0, 0, -1])  # z down
    assert abs(grasp[:3, 0] @ np.r_[SHAPE[4] - SHAPE[3], 0]) < 1e-12  # x across the edge
    assert np.allclose(grasp[:3, :3].T @ grasp[:3, :3], np.eye(3))
    assert np.linalg.det(grasp[:3, :3]) == pytest.approx(1.0)
    assert np.allclose(place[:3, 3], [mid[0] + 0.04, mid[1] - 0.03, 0.1])
    assert np.allclose(place[:3, :3], _rot_z(0.5)[:3, :3] @ grasp[:3, :3])
    assert np.allclose(np.asarray(plan["pre_grasp"])[:3, 3], grasp[:3, 3] + [0, 0, 0.05])
    assert np.allclose(np.asarray(plan["retreat"])[:3, 3], place[:3, 3] + [0, 0, 0.05])
    assert plan["frame"] == "robot" and plan["duration_s"] == 1.0
    with pytest.raises(ValueError, match="action.edge"):
        plan_poses(SHAPE[:4], ACTION)


def test_session_scene_nodes_on_the_table_with_arrow_arc_and_plan():
    target = np.stack([np.linspace(0.3, 0.6, 16), np.full(16, 0.05)], 1)
    steps = [
        {
            "index": 0,
            "error": 0.05,
            "observed": SHAPE.tolist(),
            "predicted": (SHAPE + 0.01).tolist(),
            "action": ACTION,
            "info": {},
        },
        {
            "index": 1,
            "error": 0.01,
            "observed": SHAPE.tolist(),
            "predicted": None,
            "action": None,
            "info": {},
        },
    ]
    out = session_scene(
        session={"id": 2, "name": "s", "project_id": None, "length": 0.3, "mass": 0.05},
        target=target,
        steps=steps,
        table_z=0.02,
        version="x",
    )
    json.dumps(out)
    assert np.allclose(np.asarray(out["target"]), np.column_stack([target, np.full(16, 0.02)]))
    s0, s1 = out["steps"]
    obs = np.asarray(s0["observed"])
    assert obs.shape == (16, 3) and np.allclose(obs[:, 2], 0.02) and np.allclose(obs[:, :2], SHAPE)
    assert np.allclose(np.asarray(s0["predicted"])[:, :2], SHAPE + 0.01)
    assert s0["grasped_edge"] == [3, 4] and s0["action"] == ACTION
    a, b = np.asarray(s0["arrow"]["from"]), np.asarray(s0["arrow"]["to"])
    assert np.allclose(a, [*((SHAPE[3] + SHAPE[4]) / 2), 0.02])
    assert np.allclose(b - a, [0.04, -0.03, 0.0])
    assert s0["arc"]["dtheta"] == 0.5 and np.allclose(s0["arc"]["center"], b)
    assert s0["plan"] == plan_poses(SHAPE, ACTION, table_z=0.02) and s0["hold_reason"] is None
    assert s1["plan"] is None and s1["arrow"] is None and s1["hold_reason"]


def test_motion_frames_are_the_simulators_rollout():
    params = (15.0, 0.75, 0.30, 0.05)
    out = motion_frames(SHAPE, ACTION, params, table_z=0.01, dt=0.05)
    frames = np.asarray(out["frames"])
    assert frames.shape == (1 + 20 + 10, 16, 3) and out["dt"] == 0.05
    assert np.allclose(frames[0, :, :2], SHAPE) and np.allclose(frames[..., 2], 0.01)
    final = simulate(
        torch.as_tensor(SHAPE[None]),
        torch.tensor([3]),
        torch.tensor([[0.04, -0.03, 0.5]], dtype=torch.float64),
        torch.tensor([params], dtype=torch.float64),
        dt=0.05,
    )[0].numpy()
    assert np.abs(frames[-1, :, :2] - final).max() < 1e-9
    # the held edge's midpoint at the end of the motion phase: moved by (dx, dy)
    mid = frames[20, 3:5, :2].mean(0)
    assert np.allclose(mid, (SHAPE[3] + SHAPE[4]) / 2 + [0.04, -0.03], atol=1e-9)
    with pytest.raises(ValueError, match="shape"):
        motion_frames(SHAPE[:5], ACTION, params)


def test_a_very_long_instance_is_drawn_with_bounded_samples():
    from workers.viewing.scene import MAX_CENTRELINE_SAMPLES, labelled_centreline

    far = InstanceInfo(
        id=1,
        category="c",
        diameter=0.01,
        frame="robot",
        points=[[0, 0, 0], [900, 0, 0], [900, 900, 0], [0, 900, 0]] * 50,
    )
    _, C = labelled_centreline(far, np.eye(4), 0.0)
    assert len(C) < 2 * MAX_CENTRELINE_SAMPLES
    near = InstanceInfo(
        id=2, category="c", diameter=0.01, frame="robot", points=[[0.4, 0, 0.01], [0.5, 0, 0.01]]
    )
    _, C = labelled_centreline(near, np.eye(4), 0.0)
    assert np.linalg.norm(np.diff(C, axis=0), axis=1).max() == pytest.approx(0.0025, abs=1e-9)
