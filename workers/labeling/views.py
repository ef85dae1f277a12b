"""Label all views of a project at once: per-view correction, multi-view refinement, masks."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from workers.labeling.geometry import Intrinsics, as_transform
from workers.labeling.multiview import RefineResult, refine_instances
from workers.labeling.pipeline import (
    Annotation2D,
    Corrector,
    Instance3D,
    LabelMask,
    instance_centreline_px,
    label_image,
)


@dataclass
class ViewData:
    """One image to label: RGB (H, W, 3) uint8 or None, intrinsics, T_robot_camera (4, 4)."""

    image: np.ndarray | None
    intr: Intrinsics
    T_robot_camera: np.ndarray


def _check(views: Sequence[ViewData], annotations_per_view) -> None:
    for i, v in enumerate(views):
        if not isinstance(v.intr, Intrinsics):
            raise ValueError(f"views[{i}].intr: expected Intrinsics")
        as_transform(v.T_robot_camera, name=f"views[{i}].T_robot_camera")
        if v.image is not None and tuple(np.asarray(v.image).shape[:2]) != v.intr.shape:
            raise ValueError(f"views[{i}].image: shape differs from the intrinsics")
    if annotations_per_view is not None and len(annotations_per_view) != len(views):
        raise ValueError("annotations_per_view: expected one list per view")


def correct_views(
    views: Sequence[ViewData], instances: Sequence[Instance3D], correct: Corrector
) -> list[dict[int, list[tuple[np.ndarray, np.ndarray]]]]:
    """Pass 1: per view, project every instance (visible runs) and correct it.

    Returns per view {instance_id: [(centreline_px (K, 2), confidence (K,)), ...]} (views
    without an image get no entries)."""
    out = []
    for v in views:
        det: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        if v.image is not None:
            T = np.asarray(v.T_robot_camera, float)
            for inst in instances:
                runs = []
                for cl, wpx, _z in instance_centreline_px(inst, T, v.intr):
                    cl2, _w2, conf = correct(v.image, cl, wpx)
                    cl2 = np.asarray(cl2, float).reshape(-1, 2)
                    conf = np.asarray(conf, float).reshape(-1)
                    if len(cl2) >= 2 and conf.shape == (len(cl2),):
                        runs.append((cl2, conf))
                if runs:
                    det[inst.id] = runs
        out.append(det)
    return out


@dataclass
class LazyView:
    """A view for refinement whose image is loaded only when the CNN looks at it (load None:
    the CNN skips this view; it still gets masks from the refined geometry)."""

    intr: Intrinsics
    T_robot_camera: np.ndarray
    load: Callable[[], np.ndarray] | None


def correct_and_refine(
    views: Sequence[LazyView],
    instances: Sequence[Instance3D],
    correct: Corrector,
    *,
    rounds: int = 2,
    progress: Callable[[float], None] | None = None,
    **refine_options,
) -> RefineResult:
    """Correct every view with a loader, refine across views; repeat from the refined geometry.

    Round 1 brings the projections within the corrector's capture range; later rounds correct
    the re-projected, refined centrelines again (sub-pixel) and refine once more."""
    if rounds < 1:
        raise ValueError("rounds: must be >= 1")
    T = [np.asarray(v.T_robot_camera, float) for v in views]
    insts = list(instances)
    res: RefineResult | None = None
    for r in range(rounds):
        dets = []
        for k, v in enumerate(views):
            if v.load is None:
                dets.append({})
            else:
                dets.append(correct_views([ViewData(v.load(), v.intr, T[k])], insts, correct)[0])
            if progress is not None:
                progress((r + (k + 1) / max(len(views), 1)) / rounds)
        res = refine_instances(
            [(T[k], v.intr, d) for k, (v, d) in enumerate(zip(views, dets, strict=True))],
            insts,
            **refine_options,
        )
        T, insts = list(res.T_robot_camera), list(res.instances)
    return res


def refined_view_masks(res: RefineResult, k: int, intr: Intrinsics) -> list[LabelMask]:
    """Pass 2 for view k: tube masks of the refined instances seen from the refined pose, scored
    by how well the view's corrected centrelines agree with the refined geometry."""
    masks = label_image(
        image_shape=intr.shape,
        intr=intr,
        T_robot_camera=res.T_robot_camera[k],
        instances=res.instances,
        annotations=[],
    )
    rms = res.per_view_rms_px[k]
    score = float(np.exp(-((rms / 3.0) ** 2))) if np.isfinite(rms) else 0.5
    for m in masks:
        m.score = score
    return masks


def label_views_with_refinement(
    views: Sequence[ViewData],
    instances: Sequence[Instance3D],
    *,
    correct: Corrector | None = None,
    refine: bool = True,
    annotations_per_view: Sequence[Sequence[Annotation2D]] | None = None,
    rounds: int = 2,
    **refine_options,
) -> tuple[list[list[LabelMask]], RefineResult | None]:
    """label_views, also returning the RefineResult (None when nothing was refined)."""
    _check(views, annotations_per_view)
    anns = annotations_per_view or [[] for _ in views]
    insts = list(instances)
    if not refine or correct is None or not insts:
        return [
            label_image(
                image_shape=v.intr.shape,
                intr=v.intr,
                T_robot_camera=v.T_robot_camera,
                instances=insts,
                annotations=a,
                image=v.image,
                correct=correct,
            )
            for v, a in zip(views, anns, strict=True)
        ], None
    lazy = [
        LazyView(v.intr, v.T_robot_camera, None if v.image is None else (lambda im=v.image: im))
        for v in views
    ]
    res = correct_and_refine(lazy, insts, correct, rounds=rounds, **refine_options)
    out = []
    for k, (v, a) in enumerate(zip(views, anns, strict=True)):
        masks = refined_view_masks(res, k, v.intr)
        if a:
            masks += label_image(
                image_shape=v.intr.shape,
                intr=None,
                T_robot_camera=None,
                instances=[],
                annotations=a,
                image=v.image,
                correct=correct if v.image is not None else None,
            )
        out.append(masks)
    return out, res


def label_views(
    views: Sequence[ViewData],
    instances: Sequence[Instance3D],
    *,
    correct: Corrector | None = None,
    refine: bool = True,
    annotations_per_view: Sequence[Sequence[Annotation2D]] | None = None,
    **refine_options,
) -> list[list[LabelMask]]:
    """Masks of every view: pass 1 projects + corrects each instance per view, the instances
    and a common camera correction are refined across views (multiview.refine_instances), and
    pass 2 draws the 3D tube masks of the refined instances with the refined poses.

    With refine=False (or correct=None) it is exactly per-view label_image(..., correct=correct).
    Views without an image take part in pass 2 only. Returns per view a list of LabelMask."""
    return label_views_with_refinement(
        views,
        instances,
        correct=correct,
        refine=refine,
        annotations_per_view=annotations_per_view,
        **refine_options,
    )[0]
