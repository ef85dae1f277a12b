import cv2
import numpy as np
import pytest

from workers.labeling.calibration import (
    BoardSpec,
    calibrate_hand_eye,
    calibrate_intrinsics,
    fit_rigid,
)
from workers.labeling.geometry import (
    Intrinsics,
    invert_transform,
    make_transform,
    rotation_angle_deg,
    rotvec_to_matrix,
)
from workers.labeling.projection import project_points
from workers.labeling.trajectory import look_at_rotation


def test_fit_rigid_recovers_transform():
    rng = np.random.default_rng(0)
    T = make_transform(rotvec_to_matrix([0.3, -1.2, 2.0]), [1.0, -0.5, 0.8])
    src = rng.uniform(-0.5, 0.5, (20, 3))
    dst = src @ T[:3, :3].T + T[:3, 3]
    fit = fit_rigid(src, dst)
    assert np.allclose(fit.T_dst_src, T, atol=1e-10) and fit.rms_error_m < 1e-10
    noisy = dst + rng.normal(0, 0.001, dst.shape)
    fit = fit_rigid(src, noisy)
    assert 0.0005 < fit.rms_error_m < 0.002
    assert rotation_angle_deg(fit.T_dst_src[:3, :3].T @ T[:3, :3]) < 0.5


def test_fit_rigid_three_points_and_reflection_case():
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    T = make_transform(rotvec_to_matrix([0, 0, np.pi]), [0, 0, 1])
    fit = fit_rigid(src, src @ T[:3, :3].T + T[:3, 3])
    assert np.allclose(fit.T_dst_src, T) and np.isclose(np.linalg.det(fit.T_dst_src[:3, :3]), 1)


@pytest.mark.parametrize(
    "src,dst,msg",
    [
        (np.zeros((2, 3)), np.zeros((2, 3)), "at least 3"),
        (np.zeros((4, 3)), np.zeros((5, 3)), "differ"),
        (np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3.0]]), np.eye(4, 3), "collinear"),
        (np.full((3, 3), np.nan), np.zeros((3, 3)), "non-finite"),
        (np.zeros((3, 2)), np.zeros((3, 2)), "shape"),
    ],
)
def test_fit_rigid_errors(src, dst, msg):
    with pytest.raises(ValueError, match=msg):
        fit_rigid(src, dst)


def _board_views(rng, intr, board, n=10, noise=0.1):
    """Known board, camera poses looking at it; returns corners px, T_camera_board list."""
    obj = board.object_points()
    c = obj.mean(0)
    corners, poses = [], []
    while len(corners) < n:
        p = c + rng.uniform([-0.25, -0.25, -0.6], [0.25, 0.25, -0.35])
        T_board_cam = make_transform(look_at_rotation(p, c + rng.normal(0, 0.02, 3)), p)
        T_board_cam[:3, :3] = T_board_cam[:3, :3] @ rotvec_to_matrix([0, 0, rng.uniform(-0.5, 0.5)])
        uv, z = project_points(obj, T_board_cam, intr)
        if np.all(z > 0) and np.all((uv > 5) & (uv < [intr.width - 5, intr.height - 5])):
            corners.append(uv + rng.normal(0, noise, uv.shape))
            poses.append(invert_transform(T_board_cam))
    return corners, poses


def test_calibrate_intrinsics_recovers():
    rng = np.random.default_rng(1)
    intr = Intrinsics(960, 540, 720.0, 722.0, 478.0, 272.0, (-0.1, 0.05, 0.0005, -0.0005, 0.0))
    board = BoardSpec(9, 6, 0.025)
    corners, poses = _board_views(rng, intr, board, n=12)
    res = calibrate_intrinsics(corners, board, (960, 540))
    assert res.rms_px < 0.2
    assert abs(res.intrinsics.fx - 720) < 3 and abs(res.intrinsics.fy - 722) < 3
    assert abs(res.intrinsics.cx - 478) < 3 and abs(res.intrinsics.cy - 272) < 3
    assert abs(res.intrinsics.dist[0] + 0.1) < 0.02
    assert np.allclose(res.T_camera_board[0][:3, 3], poses[0][:3, 3], atol=0.003)
    with pytest.raises(ValueError, match="corners_px"):
        calibrate_intrinsics(corners[:2], board, (960, 540))


def test_calibrate_hand_eye_recovers():
    rng = np.random.default_rng(2)
    intr = Intrinsics(960, 540, 700.0, 700.0, 479.5, 269.5)
    board = BoardSpec(8, 6, 0.03)
    X = make_transform(rotvec_to_matrix([0.05, -0.03, 1.4]), [0.03, -0.02, 0.08])
    T_robot_board = make_transform(rotvec_to_matrix([0, 0, 0.3]), [0.6, 0.1, 0.0])
    obj = board.object_points()
    c_robot = T_robot_board[:3, :3] @ obj.mean(0) + T_robot_board[:3, 3]
    flanges, cam_boards, corners = [], [], []
    while len(flanges) < 10:
        p = c_robot + rng.uniform([-0.25, -0.25, 0.35], [0.25, 0.25, 0.6])
        T_rc = make_transform(
            look_at_rotation(p, c_robot) @ rotvec_to_matrix([0, 0, rng.uniform(-0.6, 0.6)]), p
        )
        uv, z = project_points(obj @ T_robot_board[:3, :3].T + T_robot_board[:3, 3], T_rc, intr)
        if not np.all((uv > 0) & (uv < [959, 539])):
            continue
        uv = uv + rng.normal(0, 0.1, uv.shape)
        ok, rvec, tvec = cv2.solvePnP(obj, uv, intr.K, intr.dist)
        flanges.append(T_rc @ invert_transform(X))
        cam_boards.append(make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel()))
        corners.append(uv)
    res = calibrate_hand_eye(
        flanges, cam_boards, board_points=obj, corners_px=corners, intrinsics=intr
    )
    assert rotation_angle_deg(res.T_flange_camera[:3, :3].T @ X[:3, :3]) < 0.3
    assert np.linalg.norm(res.T_flange_camera[:3, 3] - X[:3, 3]) < 0.003
    assert np.allclose(res.T_robot_board[:3, 3], T_robot_board[:3, 3], atol=0.003)
    assert res.rotation_error_deg < 0.3 and res.translation_error_m < 0.003
    assert res.reprojection_rms_px < 1.5
    with pytest.raises(ValueError, match="lengths"):
        calibrate_hand_eye(flanges, cam_boards[:-1])
