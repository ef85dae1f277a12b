"""Multi-view refinement: oracle corrector from ground truth that fails in 1/3 of the views."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from bench.multiview import (
    OracleCorrector,
    parse_calib_error,
    parse_diameters_mm,
    parse_seeds,
    parse_size,
    scene_views,
    view_ious,
)
from workers.labeling.multiview import refine_instances
from workers.labeling.pipeline import Instance3D, label_image
from workers.labeling.refine_options import PolishOptions, RefineOptions
from workers.labeling.views import (
    ViewData,
    correct_views,
    label_views,
    label_views_with_refinement,
)
from workers.synth.scene import make_scene

KW = dict(n_dlos=3, n_views=12, image_size=(640, 360), diameter_range=(0.005, 0.012))
ERR = dict(operator_error_m=0.003, calib_error=(0.8, 0.004), perturb_hand_eye=True)
FAIL = [1, 4, 7, 10]


@pytest.fixture(scope="module")
def noisy():
    sc = make_scene(21, **KW, **ERR)
    views, insts = scene_views(sc)
    corr = OracleCorrector(sc, [v.image for v in views], fail_views=FAIL)
    return sc, views, insts, corr


def _err_mm(sc, k, C):
    d, _ = cKDTree(sc.dlos[k].centreline_robot).query(np.asarray(C))
    return 1000 * float(d.mean())


def _label_view(v, insts, corr):
    """label_image of one view's instances (corrected with `corr` when it is not None)."""
    return label_image(
        image_shape=v.intr.shape,
        intr=v.intr,
        T_robot_camera=v.T_robot_camera,
        instances=insts,
        annotations=[],
        image=v.image if corr is not None else None,
        correct=corr,
    )


def _mean(rows):
    return float(np.mean([x for r in rows for x in r]))


def test_refinement_fixes_failed_views(noisy):
    sc, views, insts, corr = noisy
    pv = label_views(views, insts, correct=corr, refine=False)
    rf, res = label_views_with_refinement(
        views, insts, correct=corr, options=RefineOptions(table_z=sc.table_z), rounds=1
    )
    assert res is not None and res.fallback is None
    a, b = view_ious(sc, pv), view_ious(sc, rf)
    fa, fb = _mean([a[i] for i in FAIL]), _mean([b[i] for i in FAIL])
    assert _mean(b) >= 0.88, (_mean(a), _mean(b))
    assert fb >= fa + 0.3, (fa, fb)
    # the shifted view (mode 0 of FAIL) is recognised as an outlier view
    assert not res.view_used[FAIL[0]]
    for k in range(len(sc.dlos)):
        e_in = _err_mm(sc, k, insts[k].centreline_robot)
        e_out = _err_mm(sc, k, res.instances[k].centreline_robot)
        assert e_out < 0.7 * e_in and e_out < 5.0, (k, e_in, e_out)
    good = [i for i in range(sc.n_views) if i not in FAIL]
    assert np.nanmedian(res.per_view_rms_px[good]) < 1.0
    assert np.nanmedian(res.per_view_rms_px_before[good]) > 2.0


def test_refine_false_equals_label_image(noisy):
    sc, views, insts, corr = noisy
    sub = views[:2]
    got = label_views(sub, insts, correct=corr, refine=False)
    for v, masks in zip(sub, got, strict=True):
        ref = _label_view(v, insts, corr)
        assert [(m.source_id, m.score) for m in masks] == [(m.source_id, m.score) for m in ref]
        assert all(np.array_equal(m.mask, r.mask) for m, r in zip(masks, ref, strict=True))


def test_view_without_detections(noisy):
    sc, views, insts, corr = noisy
    dets = correct_views(views, insts, corr)
    dets[3] = {}
    obs = [(v.T_robot_camera, v.intr, d) for v, d in zip(views, dets, strict=True)]
    res = refine_instances(obs, insts, RefineOptions(table_z=sc.table_z))
    assert res.fallback is None and np.isnan(res.per_view_rms_px[3])
    assert not res.view_used[3]
    # a view with no image still gets masks from the refined instances
    vs = list(views)
    vs[3] = ViewData(None, vs[3].intr, vs[3].T_robot_camera)
    out = label_views(vs, insts, correct=corr, options=RefineOptions(table_z=sc.table_z))
    assert _mean([view_ious(sc, out)[3]]) > 0.8


def test_no_data_falls_back_to_input(noisy):
    sc, views, insts, _ = noisy
    obs = [(v.T_robot_camera, v.intr, {}) for v in views]
    res = refine_instances(obs, insts)
    assert res.fallback is not None
    for a, b in zip(insts, res.instances, strict=True):
        assert np.array_equal(a.centreline_robot, b.centreline_robot)
    assert np.allclose(res.T_correction, np.eye(4))
    # no match allowed by min_matches=0: the priors alone, nothing moves
    res = refine_instances(obs, insts, RefineOptions(min_matches=0))
    assert res.fallback is None and res.n_matches == 0
    assert np.allclose(res.T_correction, np.eye(4))
    assert np.allclose(res.T_camera_correction, np.eye(4))


def test_a_refinement_that_fell_back_leaves_each_view_its_own_cnn_masks(noisy):
    from workers.labeling.views import refined_view_masks

    sc, views, insts, corr = noisy
    res = refine_instances([(v.T_robot_camera, v.intr, {}) for v in views], insts)
    assert res.fallback is not None
    for k in (0, 1):
        v = views[k]
        got = refined_view_masks(res, k, v.intr, image=v.image, correct=corr)
        ref = _label_view(v, insts, corr)
        assert [m.source_id for m in got] == [m.source_id for m in ref]
        assert all(np.array_equal(m.mask, r.mask) for m, r in zip(got, ref, strict=True))
    # without pixels: the believed tubes, as label_image without a corrector
    tubes = refined_view_masks(res, 0, views[0].intr)
    ref = _label_view(views[0], insts, None)
    assert all(np.array_equal(m.mask, r.mask) for m, r in zip(tubes, ref, strict=True))
    # label_views_with_refinement with polish off still corrects the views when it falls back
    out, res2 = label_views_with_refinement(
        views[:2], insts, correct=corr, polish=False, options=RefineOptions(min_matches=10**9)
    )
    assert res2 is not None and res2.fallback is not None
    per_view = label_views(views[:2], insts, correct=corr, refine=False)
    for a, b in zip(out, per_view, strict=True):
        assert all(np.array_equal(m.mask, r.mask) for m, r in zip(a, b, strict=True))


def test_rigid_bounds_judge_the_net_motion_the_cameras_see():
    from workers.labeling.geometry import rotvec_to_matrix
    from workers.labeling.multiview import _beyond_bounds

    line = np.stack([np.linspace(-0.15, 0.15, 31), np.zeros(31), np.zeros(31)], 1)
    eye, zero = np.eye(3), np.zeros(3)
    cam = [eye], [np.array([0.0, 0.0, 0.5])]  # one view, 0.5 m in front of the line

    def beyond(pts, R_G, t_G, R_D, t_D, bound=0.10):
        return _beyond_bounds(
            pts,
            zero,
            R_G,
            t_G,
            R_D=R_D,
            t_D=t_D,
            R_cr=cam[0],
            t_cr=cam[1],
            max_translation_m=bound,
        )

    about_axis = rotvec_to_matrix(np.radians([8.0, 0.0, 0.0]))  # the line's own axis
    across = rotvec_to_matrix(np.radians([0.0, 0.0, 8.0]))
    assert not beyond(line, about_axis, zero, eye, zero)
    assert not beyond(line, across, zero, eye, zero)  # ends: 2.1 cm
    assert beyond(line * 6, across, zero, eye, zero)  # ends: 12.6 cm
    assert beyond(line * 3, across, zero, eye, zero, bound=0.05)  # ends: 6.3 cm
    assert beyond(line, eye, np.array([0.0, 0.12, 0.0]), eye, zero)
    # the camera correction alone: 8 degrees about the optical axis moves the line's ends
    # 2.1 cm; 20 degrees about the vertical moves it 17 cm at 0.5 m
    assert not beyond(line, eye, zero, across, zero)
    assert beyond(line, eye, zero, rotvec_to_matrix(np.radians([0.0, 20.0, 0.0])), zero)
    assert beyond(line, eye, zero, eye, np.array([0.0, 0.0, 0.12]))
    # G and D turned against each other (the scene turned about its centre, the camera back
    # about the same point): large each, nothing moves as the camera sees it
    turn = rotvec_to_matrix(np.radians([0.0, 20.0, 0.0]))
    back = (np.eye(3) - turn.T) @ cam[1][0]
    long = line * 3  # ends 0.45 m from the centre: each turn alone moves them 16 cm
    assert not beyond(long, turn, zero, turn.T, back, bound=1e-9)
    assert beyond(long, turn, zero, eye, zero)
    assert beyond(long, eye, zero, turn.T, back)


def test_no_errors_changes_little():
    sc = make_scene(22, **KW)
    views, _ = scene_views(sc)
    insts = [Instance3D(d.id, d.centreline_robot[::10], d.diameter_m) for d in sc.dlos]
    corr = OracleCorrector(sc, [v.image for v in views])
    dets = correct_views(views, insts, corr)
    obs = [(v.T_robot_camera, v.intr, d) for v, d in zip(views, dets, strict=True)]
    res = refine_instances(obs, insts, RefineOptions(table_z=sc.table_z))
    assert res.fallback is None
    for k, inst in enumerate(res.instances):
        # change w.r.t. the (exact) input, and error w.r.t. the truth (median measured: 0.30 /
        # 0.52 / 0.44 mm; 0.30 / 0.46 / 0.45 without the bending prior, which lowers the bumps
        # where a DLO crosses over another by ~1 mm more)
        d, _ = cKDTree(sc.dlos[k].centreline_robot).query(inst.centreline_robot)
        assert float(np.median(d)) < 0.0006 and _err_mm(sc, k, inst.centreline_robot) < 1.0
    assert np.linalg.norm(res.T_camera_correction[:3, 3]) < 0.005


def test_bad_inputs(noisy):
    sc, views, insts, _ = noisy
    with pytest.raises(ValueError, match="observations"):
        refine_instances([(np.eye(3), sc.intrinsics, {})], insts)
    with pytest.raises(ValueError, match="instances"):
        refine_instances([], [insts[0], insts[0]])
    with pytest.raises(ValueError, match="annotations_per_view"):
        label_views(views, insts, annotations_per_view=[[]])


def test_stretches_no_view_observes_are_bridged_smoothly_not_along_the_touches():
    """Touches 5 mm off the DLO to alternate sides, and the middle 30 % of every DLO observed
    in no view: the refined curve bridges the gap close to the DLO (the bending prior), where
    without that prior it keeps much of the touches' wiggle."""
    from models.polylines import resample_by_spacing
    from workers.labeling.projection import camera_points, in_view_mask, project_camera_points

    sc = make_scene(21, **KW)
    obs = []
    for i in range(sc.n_views):
        T = sc.T_robot_camera(i)
        det = {}
        for d in sc.dlos:
            C = resample_by_spacing(d.centreline_robot, 0.001)
            f = np.linspace(0, 1, len(C))
            Pc = camera_points(C, T)
            uv, _ = project_camera_points(Pc, sc.intrinsics)
            seen = in_view_mask(Pc, sc.intrinsics) & ((f < 0.35) | (f > 0.65))
            det[d.id] = [
                (uv[seen & (f < 0.5)], np.ones(int((seen & (f < 0.5)).sum()))),
                (uv[seen & (f > 0.5)], np.ones(int((seen & (f > 0.5)).sum()))),
            ]
        obs.append((T, sc.intrinsics, det))
    insts, gaps = [], []
    for d in sc.dlos:
        C = resample_by_spacing(d.centreline_robot, 0.02)  # a touch every 20 mm
        t = np.gradient(C[:, :2], axis=0)
        n = np.stack([-t[:, 1], t[:, 0]], 1) / np.linalg.norm(t, axis=1, keepdims=True)
        side = np.where(np.arange(len(C)) % 2 == 0, 1.0, -1.0)
        touches = C.copy()
        touches[:, :2] += 0.005 * side[:, None] * n
        insts.append(Instance3D(d.id, touches, d.diameter_m))
        dense = resample_by_spacing(d.centreline_robot, 0.001)
        f = np.linspace(0, 1, len(dense))
        gaps.append(dense[(f > 0.4) & (f < 0.6)])
    err = {}
    for bend in (0.00025, None):
        res = refine_instances(obs, insts, RefineOptions(table_z=sc.table_z, bend_sigma_m=bend))
        assert res.fallback is None
        # the refined curve near the gap's true middle: its largest distance to the true DLO
        err[bend] = np.mean(
            [
                1000
                * np.max(
                    cKDTree(d.centreline_robot).query(
                        r.centreline_robot[cKDTree(g).query(r.centreline_robot)[0] < 0.004]
                    )[0]
                )
                for d, r, g in zip(sc.dlos, res.instances, gaps, strict=True)
            ]
        )
    assert err[0.00025] < 3.0 and err[0.00025] < 0.7 * err[None], err  # measured: 2.4, 3.9 mm
    with pytest.raises(ValueError, match="bend_sigma_m"):
        RefineOptions(bend_sigma_m=0.0)


def test_second_round_keeps_or_improves(noisy):
    sc, views, insts, corr = noisy
    one, r1 = label_views_with_refinement(
        views, insts, correct=corr, options=RefineOptions(table_z=sc.table_z), rounds=1
    )
    two, r2 = label_views_with_refinement(
        views, insts, correct=corr, options=RefineOptions(table_z=sc.table_z), rounds=2
    )
    assert _mean(view_ious(sc, two)) >= _mean(view_ious(sc, one)) - 0.01
    # the second round refines from the believed calibration again (same start, same priors),
    # with observations corrected from the refined geometry: the good views fit as well or better
    good = [i for i in range(sc.n_views) if i not in FAIL]
    assert np.nanmedian(r2.per_view_rms_px_before[good]) > 2.0  # it did start from the belief
    assert np.nanmedian(r2.per_view_rms_px[good]) <= np.nanmedian(r1.per_view_rms_px[good]) + 0.05
    assert np.nanmedian(r2.per_view_rms_px[good]) < 1.0


def test_extra_rounds_follow_while_the_projections_still_move(noisy):
    """A large touch and calibration error leaves parts of the DLOs beyond a corrector of short
    reach after round 1: extra rounds, each from the last refined geometry, bring them within
    reach. Where two rounds settle (the bench's errors, a corrector of long reach), none runs."""
    from workers.labeling.views import LazyView, correct_and_refine, refined_view_masks

    heavy = dict(operator_error_m=0.006, calib_error=(1.5, 0.008), perturb_hand_eye=True)
    sc = make_scene(21, **KW, **heavy)
    views, insts = scene_views(sc)
    corr = OracleCorrector(sc, [v.image for v in views], reach_px=8.0)
    lazy = [LazyView(v.intr, v.T_robot_camera, lambda im=v.image: im) for v in views]
    err, iou = {}, {}
    for extra in (0, 2):
        res = correct_and_refine(
            lazy, insts, corr, options=RefineOptions(table_z=sc.table_z), extra_rounds=extra
        )
        assert res.fallback is None
        err[extra] = np.mean(
            [_err_mm(sc, k, i.centreline_robot) for k, i in enumerate(res.instances)]
        )
        tubes = [refined_view_masks(res, k, v.intr) for k, v in enumerate(views)]
        iou[extra] = _mean(view_ious(sc, tubes))
        assert res.stats["rounds"] == (4 if extra else 2)
        assert len(res.stats["round_shifts_px"]) == (2 if extra else 0)
    # measured: tubes 0.49 -> 0.95 mean IoU, 3.7 -> 3.4 mm (without the per-view pose
    # corrections 0.38 -> 0.94, 5.3 -> 3.5 mm)
    assert iou[2] > iou[0] + 0.3 and err[2] < err[0], (iou, err)
    sc, views, insts, corr = noisy
    lazy = [LazyView(v.intr, v.T_robot_camera, lambda im=v.image: im) for v in views]
    res = correct_and_refine(lazy, insts, corr, options=RefineOptions(table_z=sc.table_z))
    assert res.stats["rounds"] == 2 and res.stats["round_shifts_px"][0] <= 3.0
    with pytest.raises(ValueError, match="extra_rounds"):
        correct_and_refine(lazy, insts, corr, extra_rounds=-1)


def test_projection_shift_px_measures_the_sideways_move(noisy):
    from workers.labeling.views import LazyView, _round_progress, projection_shift_px

    sc, views, insts, _ = noisy
    lazy = [LazyView(v.intr, v.T_robot_camera, lambda: None) for v in views]
    T = [np.asarray(v.T_robot_camera, float) for v in views]
    assert projection_shift_px(lazy, T, insts, T, insts) == 0.0
    # every camera moved 5 mm along its own x axis: the scene moves by fx * 5 mm / depth in u
    moved = []
    for t in T:
        m = t.copy()
        m[:3, 3] -= 0.005 * t[:3, 0]
        moved.append(m)
    z = [
        (np.linalg.inv(t) @ np.c_[i.centreline_robot, np.ones(len(i.centreline_robot))].T)[2]
        for t in T
        for i in insts
    ]
    most = views[0].intr.fx * 0.005 / np.min(np.concatenate(z))
    shift = projection_shift_px(lazy, T, insts, moved, insts)
    assert 0.3 * most < shift <= most + 1e-6
    # views without an image do not count
    assert (
        projection_shift_px(
            [LazyView(v.intr, v.T_robot_camera, None) for v in views], T, insts, moved, insts
        )
        == 0.0
    )
    # the rounds' progress only grows, to 1 at most
    p = [_round_progress(r, f, 2, 2) for r in range(4) for f in (0.0, 0.5, 1.0)]
    assert p == sorted(p) and p[-1] < 1.0 and _round_progress(1, 1.0, 2, 0) == 1.0
    assert _round_progress(0, 1.0, 1, 2) == 1.0  # one planned round is never followed by more


def test_polish_corrects_good_views_and_keeps_tubes_where_the_corrector_failed(noisy):
    from workers.labeling.views import refined_view_masks

    sc, views, insts, corr = noisy
    _, res = label_views_with_refinement(
        views, insts, correct=corr, options=RefineOptions(table_z=sc.table_z), rounds=1
    )
    # the tubes, their overlaps ordered by the view's colours as in the polished views
    tubes = [refined_view_masks(res, k, v.intr, image=v.image) for k, v in enumerate(views)]
    polished = [
        refined_view_masks(res, k, v.intr, image=v.image, correct=corr) for k, v in enumerate(views)
    ]
    good = [k for k in range(len(views)) if k not in FAIL]
    t_good = _mean([view_ious(sc, tubes)[k] for k in good])
    p_good = _mean([view_ious(sc, polished)[k] for k in good])
    assert p_good >= t_good + 0.005, (t_good, p_good)  # the oracle's true lines beat the tubes
    # the 12 px 'shift' view is a rejected outlier: its masks stay the refined tubes
    assert not res.view_used[FAIL[0]]
    for a, b in zip(tubes[FAIL[0]], polished[FAIL[0]], strict=True):
        assert np.array_equal(a.mask, b.mask)
    # 'garbage' views (smooth offsets of up to ~15 px at confidence 0.9) do no harm overall
    bad = [view_ious(sc, polished)[k] for k in FAIL]
    assert _mean(bad) >= _mean([view_ious(sc, tubes)[k] for k in FAIL]) - 0.05
    # polished and fallback tube masks mix in a view; their overlaps are resolved once
    for masks in polished:
        assert sum(m.mask.astype(int) for m in masks).max() <= 1


def test_parse_seeds():
    assert parse_seeds("70000-70002,75000") == [70000, 70001, 70002, 75000]
    for bad in ("7000x", "5-3"):
        with pytest.raises(ValueError, match="seeds"):
            parse_seeds(bad)


def test_parse_size_and_diameters():
    assert parse_size("1920x1080") == (1920, 1080) and parse_size("640X360") == (640, 360)
    for bad in ("1920", "axb", "32x32", "1x2x3"):
        with pytest.raises(ValueError, match="size"):
            parse_size(bad)
    assert parse_diameters_mm("3,4.5") == pytest.approx((0.003, 0.0045))
    for bad in ("3", "5,3", "0,2", "a,b", "nan,2", "1,inf"):
        with pytest.raises(ValueError, match="diameter-mm"):
            parse_diameters_mm(bad)
    assert parse_calib_error("1.5,8") == pytest.approx((1.5, 0.008))
    for bad in ("1.5", "-1,2", "1,-2", "a,b", "nan,2", "90,1"):
        with pytest.raises(ValueError, match="calib-error"):
            parse_calib_error(bad)
    with pytest.raises(ValueError, match="pose-error"):
        parse_calib_error("0.2", name="pose-error")


def test_per_view_pose_corrections_fix_views_whose_reported_poses_are_off():
    """Every view's reported flange pose off by 0.4 degrees / 2 mm, its own way: the shared
    corrections G and D cannot take that; each view's own small pose correction can."""
    from workers.labeling.views import refined_view_masks

    sc = make_scene(21, **KW, **ERR, pose_error=(0.4, 0.002))
    views, insts = scene_views(sc)
    corr = OracleCorrector(sc, [v.image for v in views])
    dets = correct_views(views, insts, corr)
    obs = [(v.T_robot_camera, v.intr, d) for v, d in zip(views, dets, strict=True)]
    got = {}
    for per_view in (False, True):
        res = refine_instances(
            obs, insts, RefineOptions(table_z=sc.table_z, estimate_views=per_view)
        )
        assert res.fallback is None
        tubes = [refined_view_masks(res, k, v.intr) for k, v in enumerate(views)]
        got[per_view] = (_mean(view_ious(sc, tubes)), float(np.nanmedian(res.per_view_rms_px)))
        rot = np.array(res.stats["view_rotation_deg"])
        assert (rot > 0).any() == per_view
    # measured: tubes 0.54 -> 0.85 mean IoU, residuals 2.6 -> 0.3 px (median view)
    assert got[True][0] >= got[False][0] + 0.2, got
    assert got[False][1] > 1.5 and got[True][1] < 0.6, got
    assert np.all(rot < 1.5)  # within a few times the pose errors
    with pytest.raises(ValueError, match="view_sigma"):
        RefineOptions(view_sigma_m=0.0)
    with pytest.raises(ValueError, match="view_point_iterations"):
        RefineOptions(view_point_iterations=0)


def test_the_polish_corrects_the_pose_of_a_view_the_refinement_did_not_look_at():
    """Reported poses off by 0.4 degrees / 2 mm, each view its own; the refinement sees views
    0-7 only. The polish of views 8-11 (the shipped network) fits each one's pose to its own
    corrected lines and polishes again from there."""
    from models.corrector import DEFAULT_WEIGHTS
    from workers.labeling.correction import load_default_corrector
    from workers.labeling.views import refined_view_masks

    assert DEFAULT_WEIGHTS.is_file(), "the shipped weights (models/weights/, in git) are missing"
    sc = make_scene(21, **KW, **ERR, pose_error=(0.4, 0.002))
    views, insts = scene_views(sc)
    dets = correct_views(views[:8], insts, OracleCorrector(sc, [v.image for v in views]))
    obs = [(v.T_robot_camera, v.intr, d) for v, d in zip(views, dets + [{}] * 4, strict=True)]
    res = refine_instances(obs, insts, RefineOptions(table_z=sc.table_z))
    assert res.fallback is None and np.isnan(res.per_view_rms_px[8:]).all()
    cnn = load_default_corrector()
    got = {}
    for repose in (float("inf"), 1.0):
        masks = [
            refined_view_masks(
                res,
                k,
                views[k].intr,
                image=views[k].image,
                correct=cnn,
                options=PolishOptions(repose_px=repose),
            )
            for k in range(8, 12)
        ]
        got[repose] = _mean(view_ious(sc, [[]] * 8 + masks)[8:])
    assert got[1.0] > got[float("inf")] + 0.2, got  # measured: 0.51 -> 0.87


def test_correct_and_refine_gives_the_same_result_in_threads(noisy):
    """The CNN in two threads (each view's correction in one of them): the same refinement."""
    from models.corrector import DEFAULT_WEIGHTS
    from workers.labeling.correction import load_default_corrector
    from workers.labeling.views import LazyView, correct_and_refine

    assert DEFAULT_WEIGHTS.is_file(), "the shipped weights (models/weights/, in git) are missing"
    sc, views, insts, _ = noisy
    cnn = load_default_corrector()
    lazy = [LazyView(v.intr, v.T_robot_camera, lambda im=v.image: im) for v in views[:6]]
    opts = RefineOptions(table_z=sc.table_z)
    one, two = (correct_and_refine(lazy, insts, cnn, options=opts, threads=t) for t in (1, 2))
    assert one.fallback is None and two.fallback is None
    for a, b in zip(one.instances, two.instances, strict=True):
        assert np.array_equal(a.centreline_robot, b.centreline_robot)
    assert np.array_equal(one.T_camera_correction, two.T_camera_correction)


def test_banded_arrow_solver_matches_a_dense_solve():
    from scipy import sparse

    from workers.labeling.multiview import _solve_banded_arrow

    rng = np.random.default_rng(4)
    n_band, n = 30, 36
    L = np.tril(np.triu(rng.normal(size=(n_band, n_band)), -4))  # lower, half-bandwidth 4
    A = L @ L.T + np.eye(n_band)
    B = rng.normal(size=(n_band, n - n_band))
    C = B.T @ np.linalg.solve(A, B) + 2 * np.eye(n - n_band)  # positive definite Schur part
    H = np.block([[A, B], [B.T, C]])
    order = rng.permutation(n)  # unknown p of the solver's order is stored at order[p]
    Hs = np.empty_like(H)
    Hs[np.ix_(order, order)] = H
    b = rng.normal(size=n)
    x = _solve_banded_arrow(sparse.csr_matrix(Hs), b, order, n_band)
    np.testing.assert_allclose(Hs @ x, b, atol=1e-8)
    np.testing.assert_allclose(x, np.linalg.solve(Hs, b), atol=1e-8)
    assert _solve_banded_arrow(sparse.csr_matrix(-Hs), b, order, n_band) is None


def test_bench_scenes_take_the_views_and_touch_spacing_asked_for(monkeypatch):
    from bench import multiview as multiview_bench

    seen = {}

    class Stop(Exception):
        pass

    def scene(seed, kw):
        seen.update(kw, seed=seed)
        raise Stop

    monkeypatch.setattr(multiview_bench, "make_scene_cached", scene)
    with pytest.raises(Stop):
        multiview_bench.bench_multiview(seeds=[5], n_views=4, touch_spacing_m=0.05)
    assert seen["seed"] == 5 and seen["n_views"] == 4 and seen["keypoint_spacing_m"] == 0.05
