"""Camera intrinsics and hand-eye calibration from checkerboard views, through REST."""

from __future__ import annotations

import numpy as np

from workers.labeling.calibration import BoardSpec
from workers.labeling.geometry import (
    Intrinsics,
    invert_transform,
    make_transform,
    rotation_angle_deg,
    rotvec_to_matrix,
)
from workers.labeling.projection import project_points
from workers.labeling.trajectory import look_at_rotation

API = "/api/v1"


def _views(n=10, seed=3):
    """A board on the table seen by an eye-in-hand camera: flange poses and detected corners."""
    rng = np.random.default_rng(seed)
    intr = Intrinsics(960, 540, 700.0, 702.0, 481.0, 268.0, (-0.08, 0.03, 0.0, 0.0, 0.0))
    board = BoardSpec(8, 6, 0.03)
    X = make_transform(rotvec_to_matrix([0.04, -0.02, 1.2]), [0.02, -0.03, 0.07])
    T_robot_board = make_transform(rotvec_to_matrix([0, 0, 0.2]), [0.55, 0.05, 0.0])
    obj = board.object_points()
    obj_robot = obj @ T_robot_board[:3, :3].T + T_robot_board[:3, 3]
    c = obj_robot.mean(0)
    flanges, corners = [], []
    while len(flanges) < n:
        p = c + rng.uniform([-0.25, -0.25, 0.35], [0.25, 0.25, 0.6])
        R = look_at_rotation(p, c) @ rotvec_to_matrix([0, 0, rng.uniform(-0.6, 0.6)])
        T_rc = make_transform(R, p)
        uv, _ = project_points(obj_robot, T_rc, intr)
        if not np.all((uv > 2) & (uv < [957, 537])):
            continue
        flanges.append((T_rc @ invert_transform(X)).tolist())
        corners.append((uv + rng.normal(0, 0.1, uv.shape)).tolist())
    return intr, board, X, flanges, corners


def test_intrinsics_then_hand_eye_from_corners(stack):
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "calib"}, headers=h).json()["id"]
    intr, board, X, flanges, corners = _views()
    r = c.post(
        f"{API}/projects/{pid}/cameras/calibrate",
        headers=h,
        json={
            "corners_px": corners,
            "board_cols": board.cols,
            "board_rows": board.rows,
            "square_m": board.square_m,
            "width": 960,
            "height": 540,
        },
    )
    assert r.status_code == 201, r.text
    cam = r.json()
    assert cam["rms_px"] < 0.3 and abs(cam["fx"] - 700) < 5 and abs(cam["cy"] - 268) < 5
    r = c.post(
        f"{API}/projects/{pid}/calibration/hand-eye",
        headers=h,
        json={
            "T_robot_flange": flanges,
            "corners_px": corners,
            "camera_id": cam["camera_id"],
            "board_cols": board.cols,
            "board_rows": board.rows,
            "square_m": board.square_m,
        },
    )
    assert r.status_code == 200, r.text
    T = np.array(r.json()["T_flange_camera"])
    assert rotation_angle_deg(T[:3, :3].T @ X[:3, :3]) < 0.5
    assert np.linalg.norm(T[:3, 3] - X[:3, 3]) < 0.005
    assert r.json()["reprojection_rms_px"] < 2
    stored = c.get(f"{API}/projects/{pid}/calibration", headers=h).json()
    assert np.allclose(stored["T_flange_camera"], T)
    assert stored["info"]["hand_eye"]["views"] == len(flanges)
    # Missing board spec with corners: 422 naming the field.
    r = c.post(
        f"{API}/projects/{pid}/calibration/hand-eye",
        headers=h,
        json={"T_robot_flange": flanges, "corners_px": corners},
    )
    assert r.status_code == 422 and "camera_id" in r.json()["detail"][0]["loc"]
    # One pose too few.
    r = c.post(
        f"{API}/projects/{pid}/calibration/hand-eye",
        headers=h,
        json={
            "T_robot_flange": flanges[:-1],
            "corners_px": corners,
            "camera_id": cam["camera_id"],
            "board_cols": board.cols,
            "board_rows": board.rows,
            "square_m": board.square_m,
        },
    )
    assert r.status_code == 422


def test_hand_eye_without_informative_rotations_is_422(stack):
    """Views whose flange poses only translate, or only turn about one axis, leave the hand-eye
    transform undetermined (OpenCV returns a guess): a 422 saying what motion is missing."""
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "he"}, headers=h).json()["id"]
    boards = [make_transform(rotvec_to_matrix([0.1 * k, 0, 0]), [0, 0, 0.5]) for k in range(4)]
    for rotvecs in ([[0, 0, 0]] * 4, [[0, 0, 0.3 * k] for k in range(4)]):
        flanges = [
            make_transform(rotvec_to_matrix(rv), [0.1 * k, 0.02 * k, 0.4]).tolist()
            for k, rv in enumerate(rotvecs)
        ]
        r = c.post(
            f"{API}/projects/{pid}/calibration/hand-eye",
            headers=h,
            json={"T_robot_flange": flanges, "T_camera_board": [b.tolist() for b in boards]},
        )
        assert r.status_code == 422, r.text
        detail = r.json()["detail"][0]
        assert "T_robot_flange" in detail["loc"] and "two different axes" in detail["msg"]
