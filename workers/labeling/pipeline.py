"""Per-image DLO-WSL label step: 3D instances + 2D annotations -> instance masks."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from workers.labeling.crossings import CrossingLine, visible_masks
from workers.labeling.edges import silhouette_mask
from workers.labeling.geometry import Intrinsics, as_transform
from workers.labeling.masks import LineDepth, polyline_mask_2d, resolve_overlaps, tube_mask_3d
from workers.labeling.pixels import follow_colours
from workers.labeling.projection import (
    camera_points,
    in_view_mask,
    project_camera_points,
    runs_from_mask,
)
from workers.labeling.spline import label_spline, smooth_polyline

# correct(image (H,W,3) uint8, centreline_px (M,2), width_px (M,))
#   -> (centreline (K,2) px, width (K,) px, confidence (K,))
Corrector = Callable[
    [np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]
]


def prepare_image(correct: Corrector, image: np.ndarray) -> Any:
    """What `correct_lines` takes for an image it corrects more than once: the corrector's
    prepared image where it prepares images (`CnnCorrector.prepare`: the per-image work done
    once), else the image."""
    prepare = getattr(correct, "prepare", None)
    return image if prepare is None else prepare(image)


def correct_lines(
    correct: Corrector,
    image: Any,
    lines: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    shared_width: bool = False,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Correct every (centreline, width) line of one image (an (H, W, 3) uint8 array, or its
    `prepare_image`): in one go where the corrector batches them (`correct.correct`, e.g.
    CnnCorrector: one batch of crops per pass; or `correct.correct_many`), else one call per
    line. shared_width: the widths come from one camera geometry (see CnnCorrector.correct).
    Outputs are flattened to (K, 2), (K,), (K,) float arrays."""
    many = getattr(correct, "correct_many", None)
    if hasattr(correct, "prepare"):
        prepared = correct.prepare(image) if isinstance(image, np.ndarray) else image
        raw = correct.correct(prepared, lines, shared_width=shared_width)
    elif many is not None:
        raw = many(image, lines, shared_width=shared_width)
    else:
        raw = [correct(image, c, w) for c, w in lines]
    return [
        (
            np.asarray(c, float).reshape(-1, 2),
            np.asarray(w, float).reshape(-1),
            np.asarray(f, float).reshape(-1),
        )
        for c, w, f in raw
    ]


@dataclass(frozen=True)
class Instance3D:
    """A 3D-labelled DLO: centreline in the robot frame (already lowered by diameter/2), m."""

    id: int
    centreline_robot: np.ndarray
    diameter_m: float


@dataclass(frozen=True)
class Annotation2D:
    """A DLO clicked in one image: (N, 2) px keypoints and width in px."""

    id: int
    uv: np.ndarray
    width_px: float


@dataclass
class LabelMask:
    """One output mask; depth is the mean depth in m (None for 2D annotations); info: what
    the mask-building stage decided (its crossings: who is on top, by what, how sure; the
    stretches an unannotated DLO hides; the edges measured), for the Mask row's info."""

    source: str
    source_id: int
    mask: np.ndarray
    score: float
    depth: float | None
    info: dict = field(default_factory=dict)


def touch_points_in_robot_frame(points: Any, frame: str, T_robot_tracker: Any) -> np.ndarray:
    """(N, 3) pen points in `frame` ("tracker" or "robot") -> (N, 3) m in the robot frame."""
    P = np.asarray(points, dtype=np.float64)
    if frame == "tracker":
        T = np.asarray(T_robot_tracker, dtype=np.float64)
        P = P @ T[:3, :3].T + T[:3, 3]
    return P


def centreline_from_touch_points(
    points_robot: np.ndarray, diameter_m: float, *, table_z: float | None = None
) -> np.ndarray:
    """(N, 3) pen points on the top of the DLO -> (N, 3) centreline = points - [0, 0, d/2]."""
    P = np.asarray(points_robot, dtype=np.float64).reshape(-1, 3).copy()
    P[:, 2] -= diameter_m / 2.0
    if table_z is not None:
        P[:, 2] = np.maximum(P[:, 2], table_z + diameter_m / 2.0)
    return P


def _mask_margin(intr: Intrinsics) -> float:
    return 0.25 * max(intr.width, intr.height)


def instance_centreline_px(
    inst: Instance3D, T_robot_camera: np.ndarray, intr: Intrinsics, *, spacing_px: float = 1.0
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Project an instance, split where it leaves the view, spline-smooth each run in 2D.

    Returns per run (centreline (M, 2) px, width (M,) px, depth (M,) m). The width is the DLO's
    silhouette: the distance between the projections of its two border lines, +-diameter/2
    perpendicular to its direction and to the viewing ray (as the 3D tube masks draw it; off
    the optical axis this is wider than fx * diameter / depth)."""
    C = np.asarray(inst.centreline_robot, dtype=np.float64).reshape(-1, 3)
    Pc = camera_points(C, T_robot_camera)
    uv, z = project_camera_points(Pc, intr)
    ok = in_view_mask(Pc, intr, margin_px=_mask_margin(intr))
    width = _silhouette_width_px(Pc, inst.diameter_m, intr)
    out = []
    for run in runs_from_mask(ok):
        if len(run) < 2:
            continue
        u_r, z_r, w_r = uv[run], z[run], width[run]
        keep = np.concatenate([[True], np.linalg.norm(np.diff(u_r, axis=0), axis=1) > 1e-9])
        u_r, z_r, w_r = u_r[keep], z_r[keep], w_r[keep]
        if len(u_r) < 2:
            continue
        dense, par = label_spline(u_r, spacing_px=spacing_px, return_param=True)
        knots = np.arange(len(z_r), dtype=np.float64)
        zi = np.interp(par, knots, z_r)
        wi = np.interp(par, knots, w_r)
        out.append((dense, wi, zi))
    return out


def _silhouette_width_px(Pc: np.ndarray, diameter_m: float, intr: Intrinsics) -> np.ndarray:
    """(N, 3) camera-frame centreline -> (N,) projected width (px) of a tube of `diameter_m`;
    fx * diameter / depth where the border direction is degenerate."""
    z = Pc[:, 2]
    naive = intr.fx * diameter_m / np.maximum(z, 1e-9)
    if len(Pc) < 2:
        return naive
    n = np.cross(np.gradient(Pc, axis=0), Pc)
    nn = np.linalg.norm(n, axis=1, keepdims=True)
    good = (nn[:, 0] > 1e-12) & (z > 1e-6)
    n = n / np.maximum(nn, 1e-12)
    r = 0.5 * diameter_m
    a, _ = project_camera_points(Pc + r * n, intr)
    b, _ = project_camera_points(Pc - r * n, intr)
    w = np.linalg.norm(a - b, axis=1)
    good &= np.isfinite(w) & (w > 0) & (w < 4 * naive)
    return np.where(good, w, naive)


def _smooth_3d(C: np.ndarray, T_robot_camera: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Dense 3D spline through the centreline keypoints (~1 px apart at the nearest depth)."""
    if len(C) < 2:
        return C
    Pc = camera_points(C, T_robot_camera)
    zpos = Pc[:, 2][Pc[:, 2] > 0]
    zmin = float(zpos.min()) if len(zpos) else 1.0
    step = max(1.0 * zmin / intr.fx, 1e-5)
    return smooth_polyline(C, spacing_px=step)


@dataclass
class InstanceLayer:
    """One instance's mask in one image before overlaps are resolved: (H, W) bool mask, its
    depth (m: the centreline's, `LineDepth`, or an (H, W) float32 map, NaN where unknown) and
    score."""

    instance_id: int
    mask: np.ndarray
    depth: LineDepth | np.ndarray
    score: float
    width_px: float | None = None  # the median width of its corrected lines (None: unknown)


def instance_layers(
    shape: tuple[int, int],
    intr: Intrinsics,
    T_robot_camera: np.ndarray,
    instances: Sequence[Instance3D],
    *,
    image: np.ndarray | None = None,
    correct: Corrector | None = None,
    detections: dict | None = None,
    prepared: Any = None,
) -> list[InstanceLayer]:
    """The visible instances' masks in one view, overlaps not resolved (empty ones left out):
    3D tube masks, or with `correct` (needs `image`) masks drawn from the corrected
    centrelines of every visible run (corrected in one go). detections: a dict that receives
    {instance id: [(corrected centreline (K, 2) px, confidence (K,)), ...]} (with `correct`).
    prepared: `prepare_image(correct, image)`, where the caller corrects this image again."""
    H, W = shape
    _check_layer_inputs((H, W), intr, instances, image, correct)
    T = as_transform(T_robot_camera, name="T_robot_camera")
    if correct is None:
        layers = [_tube_layer(inst, T, intr) for inst in instances]
    else:
        runs, fixed = _corrected_runs(
            instances, T, intr, correct, image if prepared is None else prepared
        )
        if detections is not None:
            for (kr, *_), (cl2, _w2, conf) in zip(runs, fixed, strict=True):
                if len(cl2) >= 2:
                    detections.setdefault(instances[kr].id, []).append((cl2, conf))
        layers = [
            _corrected_layer(k, inst, runs, fixed, (H, W)) for k, inst in enumerate(instances)
        ]
    return [ly for ly in layers if ly is not None and ly.mask.any()]


def _check_layer_inputs(shape, intr: Intrinsics, instances, image, correct) -> None:
    """`instance_layers`' inputs: the image size (H, W) px that of intr and of image, every
    instance's centreline finite (N>=2, 3) m, an image where correct is given."""
    H, W = shape
    if (intr.height, intr.width) != (H, W):
        raise ValueError(f"intr: size {intr.width}x{intr.height} differs from image {W}x{H}")
    for inst in instances:
        C = np.asarray(inst.centreline_robot, dtype=np.float64)
        if C.ndim != 2 or C.shape[1] != 3 or len(C) < 2 or not np.all(np.isfinite(C)):
            raise ValueError(f"instances[{inst.id}].centreline_robot: expected finite (N>=2, 3)")
    if image is not None and tuple(np.asarray(image).shape[:2]) != (H, W):
        raise ValueError("image: shape differs from the intrinsics")
    if correct is not None and image is None:
        raise ValueError("image: required when correct is given")


def _tube_layer(inst: Instance3D, T: np.ndarray, intr: Intrinsics) -> InstanceLayer:
    """One instance's 3D tube mask (H, W) bool and its depth map from pose T (4, 4), score 1."""
    C = np.asarray(inst.centreline_robot, dtype=np.float64)
    m, depth = tube_mask_3d(_smooth_3d(C, T, intr), inst.diameter_m, T, intr, depth_map=False)
    return InstanceLayer(inst.id, m, depth, 1.0)


def _corrected_runs(instances, T: np.ndarray, intr: Intrinsics, correct: Corrector, source):
    """Every visible run of every instance projected from pose T (4, 4) and corrected in one
    go (`correct_lines`, one shared width) on source (the image or its prepared form) ->
    (runs [(instance index, centreline (K, 2) px, width px, depth (K,) m)], corrected
    [(centreline (K', 2) px, widths (K',) px, confidence (K',))])."""
    runs = [
        (k, cl, wpx, zd)
        for k, inst in enumerate(instances)
        for cl, wpx, zd in instance_centreline_px(inst, T, intr)
    ]
    fixed = correct_lines(correct, source, [(cl, wpx) for _, cl, wpx, _ in runs], shared_width=True)
    return runs, fixed


def _corrected_layer(k: int, inst: Instance3D, runs, fixed, shape) -> InstanceLayer | None:
    """Instance k's layer from its corrected runs (`_corrected_runs`): the union of their
    (H, W) bool masks at the corrector's per-sample widths (the edges it measured), the
    original depth profiles resampled along the corrected lines, the mean confidence as score;
    None where no run of it is in view."""
    m = None
    confs, depths, widths = [], [], []
    for (kr, _cl, _w, zd), (cl2, w2, conf) in zip(runs, fixed, strict=True):
        if kr != k or len(cl2) == 0:
            continue
        # the corrector's per-sample widths are its measured edges (`_visible_label_masks`)
        mk = polyline_mask_2d(cl2, w2, shape)
        widths.append(np.asarray(w2, float).reshape(-1))
        m = mk if m is None else m | mk
        # depth along the corrected line: the original depth profile resampled
        zc = np.interp(np.linspace(0, 1, len(cl2)), np.linspace(0, 1, len(zd)), zd)
        depths.append(LineDepth(cl2, zc))
        confs.append(conf)
    if m is None:  # no run of this instance in view
        return None
    return InstanceLayer(
        inst.id,
        m,
        LineDepth.concat(depths),
        float(np.mean(np.concatenate(confs))),
        width_px=float(np.median(np.concatenate(widths))),
    )


def _crossing_line(ly: InstanceLayer) -> CrossingLine | None:
    """A layer's centreline, width and depth for the crossings (`visible_masks`); None where
    its depth is a map (no line). The width where unknown: its mask's area / line length."""
    d = ly.depth
    if not isinstance(d, LineDepth) or len(d.z) < 2:
        return None
    w = ly.width_px
    if w is None:
        seg = np.linalg.norm(np.diff(d.uv, axis=0), axis=1)
        seg[list(d.breaks)] = 0.0
        w = float(np.count_nonzero(ly.mask)) / max(float(seg.sum()), 1.0)
    return CrossingLine(d.uv, w, d)


def _layer_depth(ly: InstanceLayer, m: np.ndarray) -> float | None:
    """A layer's mean depth m over its final mask m (H, W) bool (LineDepth: along its line)."""
    if isinstance(ly.depth, LineDepth):
        return ly.depth.mean()
    d = ly.depth[m]
    d = d[np.isfinite(d)]
    return float(d.mean()) if d.size else None


def name_crossings(info: dict, name: Callable[[int], tuple[str, int]]) -> None:
    """In place: each crossing in `visible_masks`' info names its other mask by (source, id)
    (`name(index)`) instead of by its index in the call."""
    for c in info.get("crossings", []):
        source, sid = name(c.pop("with"))
        c["with"] = {"source": source, "id": sid}


def resolved_instance_masks(
    layers: Sequence[InstanceLayer], *, image: np.ndarray | None = None
) -> list[LabelMask]:
    """Layers -> disjoint instance LabelMasks, each with its mean depth; empty ones left out.
    With `image` (H, W, 3) uint8 the pixels the photo shows (`visible_masks`: each crossing
    to the DLO on top by colour, edges and depth; what an unannotated DLO hides taken out;
    the decisions in each mask's info), else each overlap to the nearer (`resolve_overlaps`)."""
    if image is not None:
        lines = [_crossing_line(ly) for ly in layers]
        masks, infos = visible_masks(image, [ly.mask for ly in layers], lines)
    else:
        masks = resolve_overlaps([ly.mask for ly in layers], [ly.depth for ly in layers])
        infos = [{} for _ in layers]
    out = []
    for m, ly, info in zip(masks, layers, infos, strict=True):
        if not m.any():
            continue
        name_crossings(info, lambda j: ("instance", layers[j].instance_id))
        out.append(LabelMask("instance", ly.instance_id, m, ly.score, _layer_depth(ly, m), info))
    return out


def label_image(
    *,
    image_shape: Sequence[int],
    intr: Intrinsics | None,
    T_robot_camera: np.ndarray | None,
    instances: Sequence[Instance3D],
    annotations: Sequence[Annotation2D],
    image: np.ndarray | None = None,
    correct: Corrector | None = None,
    overlaps_by_colour: bool | None = None,
) -> list[LabelMask]:
    """Label one image: masks of the visible 3D instances and of its 2D annotations; empty
    masks are left out. overlaps_by_colour (needs `image`; None = when correcting: masks from
    uncorrected projections lie off their DLOs, and their colours mean nothing): every mask
    follows the DLO's edges (the corrector's per-sample widths; uncorrected annotations: the
    edges the photo shows, `silhouette_mask`) and holds only the pixels the photo shows of
    its DLO: each crossing, between instances and annotations
    alike, to the DLO on top (colour and edge continuity; the instances' depth where the image
    cannot tell), the stretches an unannotated DLO hides taken out (`visible_masks`; the
    decisions in each LabelMask's info). Otherwise the instances' overlaps go to the nearer
    one and the annotations' masks are left as drawn."""
    if len(image_shape) < 2 or int(image_shape[0]) <= 0 or int(image_shape[1]) <= 0:
        raise ValueError("image_shape: expected (H, W)")
    H, W = int(image_shape[0]), int(image_shape[1])
    if correct is not None and image is None:
        raise ValueError("image: required when correct is given")
    if image is not None and tuple(np.asarray(image).shape[:2]) != (H, W):
        raise ValueError("image: shape differs from image_shape")
    results: list[LabelMask] = []
    by_colour = (correct is not None if overlaps_by_colour is None else overlaps_by_colour) and (
        image is not None
    )
    source = None  # the image prepared once for the instances and the annotations
    if intr is not None and T_robot_camera is not None and instances:
        source = prepare_image(correct, image) if correct is not None else None
        layers = instance_layers(
            (H, W), intr, T_robot_camera, instances, image=image, correct=correct, prepared=source
        )
        if not by_colour:
            results += resolved_instance_masks(layers)
    else:
        layers = []
    lines = []
    for ann in annotations:
        uv = np.asarray(ann.uv, dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2 or len(uv) < 2 or not np.all(np.isfinite(uv)):
            raise ValueError(f"annotations[{ann.id}].uv: expected finite (N>=2, 2)")
        if not (np.isfinite(ann.width_px) and ann.width_px > 0):
            raise ValueError(f"annotations[{ann.id}].width_px: must be > 0")
        cl = label_spline(uv, spacing_px=1.0)
        lines.append((cl, np.full(len(cl), float(ann.width_px))))
    # clicks all at one place smooth to a single point: nothing to correct along, a dot mask
    # (score 0 when correcting: the position is the clicks', as where the CNN is unsure)
    scored = [(c, w, 1.0 if correct is None else 0.0) for c, w in lines]
    fix = [k for k, (c, _) in enumerate(lines) if len(c) >= 2] if correct is not None else []
    if fix:
        source = prepare_image(correct, image) if source is None else source
        fixed = correct_lines(correct, source, [lines[k] for k in fix])
        for k, (c, w, f) in zip(fix, fixed, strict=True):
            scored[k] = (c, w, float(f.mean()) if f.size else 0.0)
    if not by_colour:
        for ann, (cl, wpx, score) in zip(annotations, scored, strict=True):
            m = polyline_mask_2d(cl, wpx, (H, W)) if len(cl) else None
            if m is not None and m.any():
                results.append(LabelMask("annotation", ann.id, m, score, None))
        return results
    return results + _visible_label_masks(
        np.asarray(image), layers, annotations, scored, measure_edges=correct is None
    )


def _visible_label_masks(
    image: np.ndarray,
    layers: Sequence[InstanceLayer],
    annotations,
    scored,
    *,
    measure_edges: bool,
) -> list[LabelMask]:
    """`label_image`'s masks by what the photo shows: the instance layers and the annotations'
    lines (scored: per annotation (centreline (K, 2) px, width (K,) px, score)), then all of
    them resolved together (`visible_masks`). (H, W, 3) uint8 image. measure_edges (no
    corrector ran): each annotation drawn between the edges the photo shows
    (`silhouette_mask`); a corrected line: the tube at the corrector's per-sample widths,
    its outline then following the photo's colours where they separate the DLO from the
    ground (`pixels.follow_colours`; measuring the edges again cost 0.025 IoU on the scene
    renders, docs/MASKS.md)."""
    H, W = image.shape[:2]
    items: list[tuple[str, int, np.ndarray, float, float | None, dict]] = []
    lines: list[CrossingLine | None] = []
    for ly in layers:
        items.append(("instance", ly.instance_id, ly.mask, ly.score, None, {}))
        lines.append(_crossing_line(ly))
    for ann, (cl, wpx, score) in zip(annotations, scored, strict=True):
        if len(cl) == 0:
            continue
        if measure_edges and len(cl) >= 3:
            m, edges = silhouette_mask(image, cl, wpx, (H, W))
        else:
            m, edges = polyline_mask_2d(cl, wpx, (H, W)), {}
            if len(cl) >= 2:  # the outline where the photo's colours separate DLO and ground
                m, colours = follow_colours(image, m, cl, wpx)
                edges = {"colours": colours} if colours["followed"] else {}
        if m.any():
            items.append(("annotation", ann.id, m, score, None, edges))
            lines.append(CrossingLine(cl, wpx) if len(cl) >= 2 else None)
    masks, infos = visible_masks(image, [it[2] for it in items], lines)
    out = []
    for j, ((src, sid, _, score, _z, edges), m, info) in enumerate(
        zip(items, masks, infos, strict=True)
    ):
        if not m.any():
            continue
        name_crossings(info, lambda j: items[j][:2])
        info = {**info, "edges": edges} if edges else info
        z = _layer_depth(layers[j], m) if src == "instance" else None
        out.append(LabelMask(src, sid, m, score, z, info))
    return out
