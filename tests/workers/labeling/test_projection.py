import cv2
import numpy as np
import pytest

from workers.labeling.geometry import Intrinsics, invert_transform, make_transform, rotvec_to_matrix
from workers.labeling.projection import project_points, project_visible, visible_runs

INTR = Intrinsics(960, 540, 700.0, 705.0, 481.0, 268.0, (-0.12, 0.05, 0.001, -0.0008, 0.01))


def test_matches_cv2_project_points():
    rng = np.random.default_rng(0)
    T = make_transform(rotvec_to_matrix([2.8, 0.2, 0.1]), [0.5, 0.1, 0.5])
    P = rng.uniform([0.2, -0.2, 0], [0.8, 0.3, 0.05], (200, 3))
    uv, z = project_points(P, T, INTR)
    Tcr = invert_transform(T)
    rvec, _ = cv2.Rodrigues(Tcr[:3, :3])
    ref, _ = cv2.projectPoints(P, rvec, Tcr[:3, 3], INTR.K, INTR.dist)
    Pc = P @ Tcr[:3, :3].T + Tcr[:3, 3]
    front = Pc[:, 2] > 0
    assert front.sum() > 100
    assert np.allclose(uv[front], ref.reshape(-1, 2)[front], atol=1e-6)
    assert np.allclose(z, Pc[:, 2])
    assert np.all(np.isnan(uv[~front]))


def test_known_value_pinhole():
    intr = Intrinsics(100, 100, 50.0, 50.0, 49.5, 49.5)
    uv, z = project_points(np.array([[0.1, -0.2, 1.0], [0, 0, -1.0]]), np.eye(4), intr)
    assert np.allclose(uv[0], [54.5, 39.5]) and z[0] == 1.0
    assert np.all(np.isnan(uv[1])) and z[1] == -1.0


def test_visible_runs_split_never_bridged():
    intr = Intrinsics(100, 100, 50.0, 50.0, 49.5, 49.5)
    u = np.concatenate([np.linspace(10, 90, 5), np.linspace(120, 200, 3), np.linspace(90, 10, 4)])
    uv = np.stack([u, np.full_like(u, 50)], 1)
    depth = np.ones(len(u))
    depth[2] = -1
    runs = visible_runs(uv, depth, intr)
    assert [list(r) for r in runs] == [[0, 1], [3, 4], [8, 9, 10, 11]]
    assert [list(r) for r in visible_runs(uv, np.ones(len(u)), intr, margin_px=30)] == [
        list(range(0, 6)),
        list(range(8, 12)),
    ]


def test_distortion_fold_back_dropped():
    # strong barrel distortion: far out-of-view points fold back into the image
    intr = Intrinsics(640, 480, 600.0, 600.0, 319.5, 239.5, (-0.25, 0.0, 0.0, 0.0, 0.0))
    P = np.array([[x, 0.0, 1.0] for x in np.linspace(0, 2.0, 41)])
    uv, z = project_points(P, np.eye(4), intr)
    naive = (uv[:, 0] >= 0) & (uv[:, 0] < 640)
    assert naive[-1], "test setup: the far point must fold back into the image"
    _, _, runs = project_visible(P, np.eye(4), intr)
    assert len(runs) == 1 and runs[0][0] == 0
    assert runs[0][-1] < 15  # the folded tail (x > 1.6) is not visible
    r2 = visible_runs(uv, z, intr, points_camera=P)
    assert [list(r) for r in r2] == [list(r) for r in runs]


def test_bad_shape():
    with pytest.raises(ValueError, match="points_robot"):
        project_points(np.zeros((3, 2)), np.eye(4), INTR)
