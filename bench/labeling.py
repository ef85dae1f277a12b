"""Labelling benchmark: label_image throughput and spline-only IoU (exact vs perturbed calib)."""

from __future__ import annotations

import time

import numpy as np

from workers.labeling.masks import mask_iou
from workers.labeling.pipeline import Instance3D, label_image
from workers.synth.scene import make_scene


def _run(scene, views):
    ious, secs = [], 0.0
    for i in views:
        insts = [
            Instance3D(d.id, scene.centreline_believed(k), d.diameter_m)
            for k, d in enumerate(scene.dlos)
        ]
        t0 = time.perf_counter()
        out = label_image(
            image_shape=scene.intrinsics.shape,
            intr=scene.intrinsics,
            T_robot_camera=scene.T_robot_camera_believed(i),
            instances=insts,
            annotations=[],
            image=None,
        )
        secs += time.perf_counter() - t0
        got = {o.source_id: o.mask for o in out}
        gt = scene.gt_masks(i)
        for k, d in enumerate(scene.dlos):
            if gt[k].sum() >= 300:
                ious.append(mask_iou(got.get(d.id, np.zeros_like(gt[k])), gt[k]))
    return ious, secs


def bench(*, seeds: tuple[int, ...] = (101, 102, 103), n_views: int = 4) -> dict:
    """Images/s of label_image (960x540, 3 DLOs, no correction, 1 thread) and mean IoUs."""
    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:  # pragma: no cover
        pass
    kw = dict(n_dlos=3, n_views=n_views, image_size=(960, 540), diameter_range=(0.005, 0.012))
    exact, pert, secs, n_img, render_s = [], [], 0.0, 0, 0.0
    for s in seeds:
        sc = make_scene(s, **kw)
        t0 = time.perf_counter()
        for i in range(sc.n_views):
            sc.render(i)
        render_s += time.perf_counter() - t0
        ious, dt = _run(sc, range(sc.n_views))
        exact += ious
        secs += dt
        n_img += sc.n_views
        scp = make_scene(
            s, operator_error_m=0.003, calib_error=(0.75, 0.004), perturb_hand_eye=True, **kw
        )
        pert += _run(scp, range(scp.n_views))[0]
    return {
        "label_images_per_s": n_img / secs,
        "label_ms_per_image": 1000 * secs / n_img,
        "render_ms_per_view": 1000 * render_s / n_img,
        "iou_spline_exact_calib": float(np.mean(exact)),
        "iou_spline_perturbed_calib": float(np.mean(pert)),
        "perturbation": {
            "operator_error_m": 0.003,
            "calib_rot_deg": 0.75,
            "calib_trans_m": 0.004,
            "hand_eye_perturbed": True,
        },
        "n_images": n_img,
        "n_masks_scored": len(exact),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(bench(), indent=2))
