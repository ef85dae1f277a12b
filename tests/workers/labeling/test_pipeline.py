import numpy as np
import pytest

from workers.labeling.geometry import transform_points
from workers.labeling.masks import mask_iou
from workers.labeling.pipeline import (
    Annotation2D,
    Instance3D,
    centreline_from_touch_points,
    label_image,
)
from workers.synth.scene import make_scene


def _mean_iou(scene, views, *, believed=True):
    ious = []
    for i in views:
        insts = [
            Instance3D(d.id, scene.centreline_believed(k), d.diameter_m)
            for k, d in enumerate(scene.dlos)
        ]
        out = label_image(
            image_shape=scene.intrinsics.shape,
            intr=scene.intrinsics,
            T_robot_camera=scene.T_robot_camera_believed(i),
            instances=insts,
            annotations=[],
        )
        assert all(o.source == "instance" for o in out)
        got = {o.source_id: o.mask for o in out}
        gt = scene.gt_masks(i)
        assert not np.any(np.sum([o.mask for o in out], axis=0) > 1)  # disjoint
        for k, d in enumerate(scene.dlos):
            if gt[k].sum() < 300:
                continue
            ious.append(mask_iou(got.get(d.id, np.zeros_like(gt[k])), gt[k]))
    return float(np.mean(ious))


KW = dict(
    n_dlos=3,
    n_views=3,
    diameter_range=(0.007, 0.012),
    image_size=(640, 360),
    distance_range=(0.35, 0.45),
)


def test_end_to_end_exact_vs_perturbed_calibration():
    exact, noisy = [], []
    for seed in (11, 12):
        exact.append(_mean_iou(make_scene(seed, **KW), range(3)))
        noisy.append(
            _mean_iou(
                make_scene(
                    seed,
                    operator_error_m=0.003,
                    calib_error=(0.75, 0.004),
                    perturb_hand_eye=True,
                    **KW,
                ),
                range(3),
            )
        )
    e, n = np.mean(exact), np.mean(noisy)
    assert e >= 0.85, exact
    assert n < 0.7 and e - n >= 0.15, (exact, noisy)


def test_touch_points_lowered_to_centreline():
    sc = make_scene(5, n_dlos=1, n_views=1)
    d = sc.dlos[0]
    P = transform_points(sc.T_robot_tracker, d.keypoints_tracker)
    C = centreline_from_touch_points(P, d.diameter_m)
    assert np.allclose(C[:, 2], P[:, 2] - d.diameter_m / 2)
    assert np.allclose(sc.centreline_believed(0), C)


def test_correct_callback_and_annotations():
    sc = make_scene(3, n_dlos=2, n_views=1, image_size=(480, 270))
    calls = []

    def correct(image, cl, w):
        calls.append((cl.shape, w.shape))
        assert image.shape == (270, 480, 3) and cl.shape[0] == w.shape[0]
        return cl + [0.0, 0.0], w, np.full(len(cl), 0.8)

    insts = [
        Instance3D(d.id, sc.centreline_believed(k), d.diameter_m) for k, d in enumerate(sc.dlos)
    ]
    ann = Annotation2D(77, np.array([[20.0, 20.0], [200.0, 60.0], [400.0, 30.0]]), 6.0)
    base = label_image(
        image_shape=(270, 480),
        intr=sc.intrinsics,
        T_robot_camera=sc.T_robot_camera(0),
        instances=insts,
        annotations=[ann],
    )
    out = label_image(
        image_shape=(270, 480),
        intr=sc.intrinsics,
        T_robot_camera=sc.T_robot_camera(0),
        instances=insts,
        annotations=[ann],
        image=sc.image(0),
        correct=correct,
    )
    assert calls and {o.source for o in out} == {"instance", "annotation"}
    by = {(o.source, o.source_id): o for o in out}
    for o in base:
        if o.source == "instance":
            assert mask_iou(o.mask, by[(o.source, o.source_id)].mask) > 0.8
            assert by[(o.source, o.source_id)].score == pytest.approx(0.8)
    a = by[("annotation", 77)]
    assert a.mask[20, 20] and a.mask[60, 200] and not a.mask[200, 200] and a.depth is None
    # no camera -> annotations only
    only = label_image(
        image_shape=(270, 480), intr=None, T_robot_camera=None, instances=insts, annotations=[ann]
    )
    assert [o.source for o in only] == ["annotation"]


def test_bad_inputs():
    with pytest.raises(ValueError, match="image_shape"):
        label_image(
            image_shape=(0, 3), intr=None, T_robot_camera=None, instances=[], annotations=[]
        )
    with pytest.raises(ValueError, match="annotations"):
        label_image(
            image_shape=(10, 10),
            intr=None,
            T_robot_camera=None,
            instances=[],
            annotations=[Annotation2D(1, np.zeros((1, 2)), 3.0)],
        )
    with pytest.raises(ValueError, match="image"):
        label_image(
            image_shape=(10, 10),
            intr=None,
            T_robot_camera=None,
            instances=[],
            annotations=[],
            correct=lambda *a: a,
        )


def test_annotation_clicked_at_one_place_is_a_dot_not_a_crash():
    """Stored clicks all at one place (before the API rejected them) smooth to one point: the
    corrector is not asked (it needs a line), the mask is a dot with score 0 when correcting,
    and the image's other annotations are corrected as usual."""
    calls = []

    def correct(image, cl, w):
        assert len(cl) >= 2
        calls.append(len(cl))
        return cl, w, np.full(len(cl), 0.7)

    anns = [
        Annotation2D(1, np.array([[30.0, 30.0], [30.0, 30.0]]), 6.0),
        Annotation2D(2, np.array([[10.0, 60.0], [90.0, 70.0]]), 6.0),
    ]
    image = np.full((100, 120, 3), 200, np.uint8)
    plain = label_image(
        image_shape=(100, 120), intr=None, T_robot_camera=None, instances=[], annotations=anns
    )
    out = label_image(
        image_shape=(100, 120),
        intr=None,
        T_robot_camera=None,
        instances=[],
        annotations=anns,
        image=image,
        correct=correct,
    )
    assert len(calls) == 1
    by = {o.source_id: o for o in out}
    assert set(by) == {1, 2} and by[1].mask[30, 30] and 0 < by[1].mask.sum() < 60
    assert np.array_equal(by[1].mask, {o.source_id: o for o in plain}[1].mask)
    assert by[1].score == 0.0 and by[2].score == pytest.approx(0.7)
