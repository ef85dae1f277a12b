import cv2
import numpy as np

from workers.labeling.geometry import invert_transform, rotation_angle_deg, transform_points
from workers.synth.scene import make_scene, make_single_image


def test_scene_structure_and_determinism():
    a = make_scene(4, n_dlos=3, n_views=3, image_size=(480, 270))
    b = make_scene(4, n_dlos=3, n_views=3, image_size=(480, 270))
    assert len(a.dlos) == 3 and a.n_views == 3
    va, vb = a.render(1), b.render(1)
    assert va.rgb.shape == (270, 480, 3) and va.rgb.dtype == np.uint8
    assert np.array_equal(va.rgb, vb.rgb) and va.masks.shape == (3, 270, 480)
    assert not np.any(va.masks.sum(0) > 1)  # z-buffered: disjoint
    for d in a.dlos:
        L = np.sum(np.linalg.norm(np.diff(d.centreline_robot, axis=0), axis=1))
        assert 0.2 <= L <= 0.61 and 0.003 <= d.diameter_m <= 0.012
        assert np.all(d.centreline_robot[:, 2] >= d.diameter_m / 2 - 1e-9)
        steps = np.linalg.norm(np.diff(d.keypoints_robot_true, axis=0), axis=1)
        assert steps.max() <= 0.0201
    for p in a.poses:
        dist = np.linalg.norm(
            p.T_robot_camera[:3, 3] - np.r_[a.dlos[0].centreline_robot[:, :2].mean(0), 0]
        )
        assert 0.2 < dist < 0.8
    png = a.image_png(0)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (270, 480, 3)


def test_exact_keypoints_and_calibration_errors():
    sc = make_scene(8, n_dlos=2, n_views=1)
    for k, d in enumerate(sc.dlos):
        P = transform_points(sc.T_robot_tracker, d.keypoints_tracker)
        assert np.allclose(P, d.keypoints_robot_true)
        assert np.allclose(sc.centreline_believed(k)[:, 2] + d.diameter_m / 2, P[:, 2])
    sc = make_scene(
        8,
        n_dlos=2,
        n_views=1,
        calib_error=(1.0, 0.005),
        perturb_hand_eye=True,
        operator_error_m=0.002,
    )
    dT = invert_transform(sc.T_robot_tracker) @ sc.T_robot_tracker_believed
    assert (
        abs(
            rotation_angle_deg(sc.T_robot_tracker[:3, :3].T @ sc.T_robot_tracker_believed[:3, :3])
            - 1.0
        )
        < 1e-6
    )
    assert not np.allclose(dT, np.eye(4))
    assert not np.allclose(sc.T_flange_camera, sc.T_flange_camera_believed)
    d = sc.dlos[0]
    err = transform_points(sc.T_robot_tracker, d.keypoints_tracker) - d.keypoints_robot_true
    assert 0.0005 < err.std() < 0.004


def test_gt_mask_matches_rendered_colour():
    rgb, masks, sc = make_single_image(
        2, n_dlos=1, image_size=(480, 270), diameter_range=(0.01, 0.012)
    )
    m = masks[0]
    assert m.sum() > 500
    inner = cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    col = np.array(sc.dlos[0].color_rgb, float)
    # DLO pixels are closer to the DLO colour (shaded) than background pixels are on average
    d_in = np.linalg.norm(
        rgb[inner].astype(float) / max(col.max(), 1) - col / max(col.max(), 1), axis=1
    )
    far = cv2.dilate(m.astype(np.uint8), np.ones((15, 15), np.uint8)) == 0
    d_out = np.linalg.norm(
        rgb[far].astype(float) / max(col.max(), 1) - col / max(col.max(), 1), axis=1
    )
    assert np.median(d_in) < np.median(d_out)


def test_reported_flange_poses_off_by_the_pose_error_each_view_its_own():
    a = make_scene(8, n_dlos=2, n_views=4, calib_error=(0.5, 0.003))
    b = make_scene(8, n_dlos=2, n_views=4, calib_error=(0.5, 0.003), pose_error=(0.3, 0.002))
    # the scene itself (DLOs, true poses, calibrations) is the same; only the reports differ
    assert np.array_equal(a.dlos[0].keypoints_tracker, b.dlos[0].keypoints_tracker)
    assert np.array_equal(a.T_flange_camera_believed, b.T_flange_camera_believed)
    errs = []
    for i in range(4):
        assert np.array_equal(a.T_robot_camera(i), b.T_robot_camera(i))
        dT = invert_transform(a.T_robot_flange(i)) @ b.T_robot_flange(i)
        assert abs(rotation_angle_deg(dT[:3, :3]) - 0.3) < 1e-6
        assert abs(np.linalg.norm(dT[:3, 3]) - 0.002) < 1e-9
        errs.append(dT)
    assert not np.allclose(errs[0], errs[1])  # each view its own
