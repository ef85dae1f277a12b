import numpy as np
import pytest

from workers.labeling.geometry import invert_transform, make_transform, rotvec_to_matrix
from workers.labeling.trajectory import ellipsoid_trajectory


def test_contract_formula_and_orientation():
    c = np.array([0.5, -0.1, 0.02])
    axes = np.array([0.4, 0.3, 0.5])
    poses = ellipsoid_trajectory(c, axes, (0.2, 0.8), (-1.0, 2.0), 5)
    assert len(poses) == 5
    for i, p in enumerate(poses):
        t = i / 4
        zen, az = 0.2 + 0.6 * t, -1.0 + 3.0 * t
        pos = [
            0.4 * np.sin(zen) * np.sin(az) + 0.5,
            -0.3 * np.sin(zen) * np.cos(az) - 0.1,
            0.5 * np.cos(zen) + 0.02,
        ]
        T = p.T_robot_camera
        assert np.allclose(T[:3, 3], pos)
        R = T[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
        z = R[:, 2]
        assert np.allclose(z, (c - pos) / np.linalg.norm(c - pos))
        x = np.cross(z, [0, 0, 1])
        x /= np.linalg.norm(x)
        assert np.allclose(R[:, 0], x)
        assert np.allclose(R[:, 1], np.cross(z, x))
        assert abs(R[2, 0]) < 1e-12  # x horizontal
        assert np.allclose(p.T_robot_flange, T)  # identity hand-eye


def test_single_pose_and_straight_down():
    poses = ellipsoid_trajectory([0, 0, 0], [0.3, 0.3, 0.4], (0.0, 1.0), (0.5, 1.0), 1)
    assert len(poses) == 1
    T = poses[0].T_robot_camera
    assert np.allclose(T[:3, 3], [0, 0, 0.4])
    assert np.allclose(T[:3, 0], [1, 0, 0])
    assert np.allclose(T[:3, 2], [0, 0, -1])
    assert np.allclose(T[:3, 1], [0, -1, 0])


def test_flange_from_hand_eye():
    X = make_transform(rotvec_to_matrix([0.1, 0.2, 1.0]), [0.02, -0.03, 0.07])
    for p in ellipsoid_trajectory(
        [0.5, 0, 0], [0.4, 0.4, 0.4], (0.3, 0.6), (0, 3), 4, T_flange_camera=X
    ):
        assert np.allclose(p.T_robot_flange @ X, p.T_robot_camera)
        assert np.allclose(p.T_robot_flange, p.T_robot_camera @ invert_transform(X))


@pytest.mark.parametrize(
    "kw",
    [
        {"count": 0},
        {"count": 2.5},
        {"center": [0, 0]},
        {"zenith": (0.1,)},
        {"axes": [1, np.nan, 1]},
    ],
)
def test_bad_input(kw):
    args = dict(center=[0, 0, 0], axes=[1, 1, 1], zenith=(0.1, 0.2), azimuth=(0, 1), count=3)
    args.update(kw)
    with pytest.raises(ValueError, match=list(kw)[0]):
        ellipsoid_trajectory(
            args["center"], args["axes"], args["zenith"], args["azimuth"], args["count"]
        )
