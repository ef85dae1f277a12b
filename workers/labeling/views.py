"""Label all views of a project at once: per-view correction, multi-view refinement, masks."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import closing
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from workers.labeling.geometry import Intrinsics, as_transform
from workers.labeling.masks import mask_iou
from workers.labeling.multiview import RefineResult, refine_instances, refine_view_pose
from workers.labeling.pipeline import (
    Annotation2D,
    Corrector,
    Instance3D,
    InstanceLayer,
    LabelMask,
    correct_lines,
    instance_centreline_px,
    instance_layers,
    label_image,
    prepare_image,
    resolved_instance_masks,
)
from workers.labeling.projection import project_visible
from workers.labeling.refine_options import (
    DEFAULT_POLISH,
    DEFAULT_REFINE,
    PolishOptions,
    RefineOptions,
)
from workers.labeling.threads import ordered_map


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
            lines = [
                (inst.id, cl, wpx)
                for inst in instances
                for cl, wpx, _z in instance_centreline_px(inst, T, v.intr)
            ]
            fixed = correct_lines(correct, v.image, [(cl, wpx) for _, cl, wpx in lines])
            for (iid, _, _), (cl2, _w2, conf) in zip(lines, fixed, strict=True):
                if len(cl2) >= 2 and conf.shape == (len(cl2),):
                    det.setdefault(iid, []).append((cl2, conf))
        out.append(det)
    return out


@dataclass
class LazyView:
    """A view for refinement whose image is loaded only when the CNN looks at it (load None:
    the CNN skips this view; it still gets masks from the refined geometry)."""

    intr: Intrinsics
    T_robot_camera: np.ndarray
    load: Callable[[], np.ndarray] | None


def projection_shift_px(
    views: Sequence[LazyView],
    T_a: Sequence[np.ndarray],
    insts_a: Sequence[Instance3D],
    T_b: Sequence[np.ndarray],
    insts_b: Sequence[Instance3D],
) -> float:
    """How far geometry b moved the instances' projections from geometry a, in the views with an
    image: the 90th percentile over every in-view sample of a of its distance (px) to the
    nearest in-view sample of the same instance in b (0.0 where nothing is in view)."""
    d = []
    for k, v in enumerate(views):
        if v.load is None:
            continue
        for ia, ib in zip(insts_a, insts_b, strict=True):
            uv = []
            for T, inst in ((T_a[k], ia), (T_b[k], ib)):
                p, _, runs = project_visible(np.asarray(inst.centreline_robot, float), T, v.intr)
                uv.append(p[np.concatenate(runs)] if runs else p[:0])
            if len(uv[0]) and len(uv[1]):
                d.append(cKDTree(uv[1]).query(uv[0])[0])
    return float(np.percentile(np.concatenate(d), 90)) if d else 0.0


def _corrected_round(
    views: Sequence[LazyView],
    T: Sequence[np.ndarray],
    insts: Sequence[Instance3D],
    correct: Corrector,
    *,
    single: bool,
    threads: int,
    processes: Any,
    progress: Callable[[float], None] | None,
) -> list[dict]:
    """One round's corrections: every view's instances projected with its pose T[k] (4, 4)
    and corrected (`correct_views`; single: with `correct.single_pass()`), in threads or in
    `processes` -> per view {instance_id: [(centreline_px (K, 2), confidence (K,)), ...]} ({}
    for a view without a loader). progress(fraction of the views done) after each view."""
    corr = correct.single_pass() if single else correct

    def detect(k: int) -> dict:
        v = views[k]
        if v.load is None:
            return {}
        return correct_views([ViewData(v.load(), v.intr, T[k])], insts, corr)[0]

    if processes is not None:
        work = processes.detections(
            (None if v.load is None else v.load(), v.intr, T[k], insts, single)
            for k, v in enumerate(views)
        )
    else:
        work = ordered_map(detect, range(len(views)), threads=threads)
    dets = []
    with closing(work) as done:
        for k, det in enumerate(done):
            dets.append(det)
            if progress is not None:  # (may raise: a cancelled job)
                progress((k + 1) / max(len(views), 1))
    return dets


def correct_and_refine(
    views: Sequence[LazyView],
    instances: Sequence[Instance3D],
    correct: Corrector,
    *,
    rounds: int = 2,
    extra_rounds: int = 2,
    settled_px: float = 3.0,
    progress: Callable[[float], None] | None = None,
    threads: int = 1,
    processes: Any = None,
    options: RefineOptions = DEFAULT_REFINE,
) -> RefineResult:
    """Correct every view with a loader, refine across views (`refine_instances` with
    `options`); repeat, correcting from the refined geometry.

    Round 1 brings the projections within the corrector's capture range; later rounds correct
    the re-projected, refined centrelines again (sub-pixel, in one pass: `single_pass`) and
    refine once more, from the calibration and instances as believed, so the priors never
    drift with the rounds. After the `rounds` (2 or more), up to `extra_rounds` more follow while
    the last round, started from refined geometry, still moved the projections by more than
    settled_px (`projection_shift_px`): a large calibration or touch error leaves parts of a DLO
    beyond the corrector's reach after round 1, and each round brings more of it within reach
    (these rounds correct with every pass, as round 1 does). threads: views corrected at once
    (`ordered_map`); processes: a `processes.CorrectorProcesses` of `correct` that corrects
    them instead (same results)."""
    if rounds < 1:
        raise ValueError("rounds: must be >= 1")
    if extra_rounds < 0:
        raise ValueError("extra_rounds: must be >= 0")
    if processes is not None and not processes.serves(correct):
        raise ValueError("processes: a pool of another corrector")
    T0 = [np.asarray(v.T_robot_camera, float) for v in views]
    T, insts = list(T0), list(instances)
    r, full, shifts = 0, True, []
    while True:
        # later rounds start from the refined geometry, within a pixel or two of the DLOs
        single = not full and hasattr(correct, "single_pass")

        def step(f: float, r: int = r) -> None:
            progress(_round_progress(r, f, rounds, extra_rounds))  # type: ignore[misc]

        dets = _corrected_round(
            views,
            T,
            insts,
            correct,
            single=single,
            threads=threads,
            processes=processes,
            progress=progress and step,
        )
        # every round refines from the calibration and the instances as believed (their priors
        # stay where the operator put them); only the observations improve from round to round
        obs = [(T0[k], v.intr, d) for k, (v, d) in enumerate(zip(views, dets, strict=True))]
        res = refine_instances(obs, list(instances), options)
        T_new, insts_new = list(res.T_robot_camera), list(res.instances)
        r += 1
        if r >= rounds:
            # round 1 always moves by the whole initial error: judge rounds from refined geometry
            if r > 1 and res.fallback is None and r < rounds + extra_rounds:
                shifts.append(projection_shift_px(views, T, insts, T_new, insts_new))
                if shifts[-1] > settled_px:
                    T, insts, full = T_new, insts_new, True
                    continue
            break
        T, insts, full = T_new, insts_new, False
    res.stats.update(rounds=r, round_shifts_px=shifts)
    return res


def _round_progress(r: int, frac: float, rounds: int, extra_rounds: int) -> float:
    """Progress (0-1) of round r (0-based) done to frac: the planned rounds share 0-0.8 where
    extra rounds may follow (0-1 otherwise: none, or a single planned round, which is never
    judged), extra round j (0-based) halves what is left."""
    top = 0.8 if extra_rounds and rounds > 1 else 1.0
    if r < rounds:
        return top * (r + frac) / rounds
    left = (1.0 - top) / 2 ** (r - rounds)
    return 1.0 - left + left / 2 * frac


def _scored_tubes(intr: Intrinsics, T: np.ndarray, instances, score: float) -> list[InstanceLayer]:
    """The 3D tube masks of the instances seen from pose T (4, 4), each scored `score`."""
    tubes = instance_layers(intr.shape, intr, T, instances)
    for ly in tubes:
        ly.score = score
    return tubes


def _polish_corrector(correct: Corrector, options: PolishOptions) -> Corrector:
    """The corrector of the polish: one pass (`single_pass`), its moves and end extensions
    bounded by the DLO width (`limited`), where the corrector offers them."""
    if hasattr(correct, "single_pass"):
        correct = correct.single_pass()
    if hasattr(correct, "limited"):
        correct = correct.limited(
            max_offset_factor=options.max_offset_factor,
            max_offset_px=1e9,
            extend_max_factor=options.max_extension_factor,
            trim_ends=options.trim_ends,
        )
    return correct


def _polished_layers(res, intr, T, image, correct, *, tubes, score, seen: bool, options):
    """The polish's layers of every instance from pose T (4, 4) -> (tubes, {instance_id:
    polished layer}). A view the refinement's CNN did not look at (not `seen`) has no pose
    correction of its own: one from this pass's corrected lines (`refine_view_pose`), and the
    pass again from it where it moves the projections by more than repose_px (a reported
    flange pose off by its own error; on exact ones nothing more is done); the tubes are then
    those from the corrected pose."""
    own = None if seen else {}
    # the image prepared once (the pass again corrects the same image)
    fix = {"image": image, "correct": correct, "prepared": prepare_image(correct, image)}
    layers = instance_layers(intr.shape, intr, T, res.instances, detections=own, **fix)
    polished = {ly.instance_id: ly for ly in layers}
    if own:
        T2, moved = refine_view_pose((T, intr, own), res.instances)
        if moved > options.repose_px:
            tubes = _scored_tubes(intr, T2, res.instances, score)
            layers = instance_layers(intr.shape, intr, T2, res.instances, **fix)
            polished = {ly.instance_id: ly for ly in layers}
    return tubes, polished


def _agreeing_masks(tubes, polished, score: float, min_agreement: float, image):
    """Each instance's polished mask where it agrees with its tube (IoU >= min_agreement; its
    score then x the view's), its tube otherwise, then the overlaps of the chosen masks
    resolved once (the agreement is judged before either loses a crossing)."""
    chosen = []
    for ly in tubes:
        p = polished.get(ly.instance_id)
        if p is not None and mask_iou(p.mask, ly.mask) >= min_agreement:
            p.score = score * p.score
            chosen.append(p)
        else:
            chosen.append(ly)
    return resolved_instance_masks(chosen, image=image)


def refined_view_masks(
    res: RefineResult,
    k: int,
    intr: Intrinsics,
    *,
    image: np.ndarray | None = None,
    correct: Corrector | None = None,
    options: PolishOptions = DEFAULT_POLISH,
) -> list[LabelMask]:
    """Pass 2 for view k: masks of the refined instances seen from the refined pose, scored by
    how well the view's corrected centrelines agree with the refined geometry.

    A refinement that fell back (`RefineResult.fallback`: nothing refined) gives the view its
    own CNN correction from the calibration as believed, as without refinement, where `image`
    and `correct` are given: its tubes are only the uncorrected projection.

    Without `image`/`correct`: the 3D tube masks of the refined geometry. With both (polish):
    the refined projection is corrected once more by the CNN in this view, now that it starts
    within a pixel or two of the DLO (one pass, `single_pass`: sub-pixel centreline, ends
    located in the image), and the mask is drawn from that; the score also carries the CNN's
    confidence. A view the refinement left out as an outlier, and any instance whose polished
    mask disagrees with the refined tube (IoU < options.min_agreement: the CNN failed here),
    keep the refined tube mask. The polish's moves and end extensions are bounded by the DLO
    width (`PolishOptions`: on a low-contrast DLO a confident larger move is the network
    wandering off it; a run beyond the refined ends, where the views agree, is the line
    following something DLO-like on past the end), and it does not trim the refined ends (a
    rounded end's colour turns before its tip). A view the refinement's CNN did not look at
    gets its own pose correction (`_polished_layers`). (measurements: docs/MEASUREMENTS.md)"""
    T = res.T_robot_camera[k]
    if res.fallback is not None:
        # nothing was refined (too few matches, an implausible correction): the geometry is
        # the calibration as believed, so the view gets its own CNN correction, as it would
        # without refinement, where it has an image; the believed tubes otherwise
        fix = correct if image is not None else None
        return label_image(
            image_shape=intr.shape,
            intr=intr,
            T_robot_camera=T,
            instances=res.instances,
            annotations=[],
            image=image if fix is not None else None,
            correct=fix,
        )
    rms = res.per_view_rms_px[k]
    score = float(np.exp(-((rms / 3.0) ** 2))) if np.isfinite(rms) else 0.5
    tubes = _scored_tubes(intr, T, res.instances, score)
    # an outlier: a view with observations that the refinement left out (views the CNN did
    # not look at have no residual and are polished like the others)
    outlier = not bool(res.view_used[k]) and bool(np.isfinite(rms))
    if image is None or correct is None or outlier:
        # the refined tubes lie on their DLOs: their colours order overlaps
        return resolved_instance_masks(tubes, image=image)
    polisher = _polish_corrector(correct, options)
    seen = bool(np.isfinite(rms))
    tubes, polished = _polished_layers(
        res, intr, T, image, polisher, tubes=tubes, score=score, seen=seen, options=options
    )
    return _agreeing_masks(tubes, polished, score, options.min_agreement, image)


def label_views_with_refinement(
    views: Sequence[ViewData],
    instances: Sequence[Instance3D],
    *,
    correct: Corrector | None = None,
    refine: bool = True,
    annotations_per_view: Sequence[Sequence[Annotation2D]] | None = None,
    rounds: int = 2,
    polish: bool = True,
    options: RefineOptions = DEFAULT_REFINE,
) -> tuple[list[list[LabelMask]], RefineResult | None]:
    """label_views, also returning the RefineResult (None when nothing was refined); polish:
    views with an image get a last CNN pass from the refined geometry (`refined_view_masks`,
    with options.polish)."""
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
    res = correct_and_refine(lazy, insts, correct, rounds=rounds, options=options)
    out = []
    for k, (v, a) in enumerate(zip(views, anns, strict=True)):
        masks = refined_view_masks(
            res,
            k,
            v.intr,
            image=v.image if polish or res.fallback is not None else None,
            correct=correct if polish or res.fallback is not None else None,
            options=options.polish,
        )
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
    polish: bool = True,
    options: RefineOptions = DEFAULT_REFINE,
) -> list[list[LabelMask]]:
    """Masks of every view: pass 1 projects + corrects each instance per view, the instances
    and a common camera correction are refined across views (multiview.refine_instances), and
    pass 2 draws the masks of the refined instances with the refined poses (polish=True: after a
    last CNN pass in each view with an image; False: the 3D tube masks). options: the
    refinement's and the polish's (`RefineOptions`).

    With refine=False (or correct=None) it is exactly per-view label_image(..., correct=correct).
    Views without an image take part in pass 2 only. Returns per view a list of LabelMask."""
    return label_views_with_refinement(
        views,
        instances,
        correct=correct,
        refine=refine,
        annotations_per_view=annotations_per_view,
        polish=polish,
        options=options,
    )[0]
