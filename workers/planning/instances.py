"""Binary mask (+ optional RGB photo) -> one DLO instance label map, from the line graphs.

Every mask pixel goes to one DLO: the one whose centreline band (its width) covers it, the
nearest centreline where none or several do. Where two DLOs cross and a photo is given, the
crossing's pixels go to the DLO on top, judged as mBEST does, by colour continuity: along each
DLO's centreline through the crossing the photo shows the top DLO's own colour, while the DLO
underneath shows another colour there (the top DLO's, its dark edges or the background of a
hole), so the DLO whose colour through the crossing stays nearest its own colour elsewhere is
on top.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from scipy.spatial import cKDTree

from models.shapes import N_NODES
from workers.labeling.geometry import Intrinsics, as_intrinsics
from workers.planning.perception import (
    LineGraph,
    Perceived,
    _cleaned_mask,
    _densify,
    _line_graphs_of_clean,
    _perceive_graph,
)

BAND_MARGIN_PX = 0.5  # a pixel within width/2 + this of a centreline lies on that DLO
MIN_RUN_SAMPLES = 2  # a centreline inside another DLO's band for fewer samples is no crossing


def render_band(shape: tuple[int, int], dense_px: np.ndarray, width_px: float) -> np.ndarray:
    """(M, 2) px (u, v) polyline -> (H, W) bool: the pixels within width_px / 2 of it."""
    H, W = shape
    d = np.ones((H, W), np.uint8)
    P = np.round(np.asarray(dense_px, dtype=np.float64)).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(d, [P], False, 0, 1)
    return cv2.distanceTransform(d, cv2.DIST_L2, 5) <= width_px / 2


def _lab(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB uint8 and (N, 2) px (u, v) -> (N, 3) CIELAB (8-bit scale) at the rounded
    pixels."""
    H, W = image.shape[:2]
    u = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, W - 1)
    v = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, H - 1)
    rgb = np.ascontiguousarray(image[v, u, :3]).reshape(-1, 1, 3)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab).reshape(-1, 3).astype(np.float32)


def _runs(inside: np.ndarray) -> list[tuple[int, int]]:
    """(M,) bool -> [(start, stop)] of its runs of True."""
    x = np.concatenate([[0], inside.astype(np.int8), [0]])
    d = np.diff(x)
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _bands(shape: tuple[int, int], lgs: list[LineGraph]) -> list[np.ndarray]:
    """One (H, W) uint8 band per line graph, drawn a little wider than the DLO (its width plus
    2 x BAND_MARGIN_PX plus 2 px: cv2's thick lines are not exact)."""
    out = []
    for lg in lgs:
        band = np.zeros(shape, np.uint8)
        t = max(1, int(round(lg.width_px + 2 * BAND_MARGIN_PX)) + 2)
        cv2.polylines(band, [np.round(lg.dense_px).astype(np.int32).reshape(-1, 1, 2)], False, 1, t)
        out.append(band)
    return out


def _inside(band: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(H, W) band and (N, 2) px (u, v) -> (N,) bool: the rounded pixel lies in the band."""
    H, W = band.shape
    u = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, W - 1)
    v = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, H - 1)
    return band[v, u] > 0


def crossings_on_top(
    lgs: list[LineGraph], image: np.ndarray, *, bands: list[np.ndarray] | None = None
) -> list[tuple[np.ndarray, int, int, float]]:
    """Line graphs and their (H, W, 3) RGB uint8 photo -> every crossing of two of them as
    (centre (2,) px (u, v), the DLO on top, the one underneath, radius px).

    bands: `_bands` of the line graphs, where the caller has them."""
    if len(lgs) < 2:
        return []
    bands = bands if bands is not None else _bands(image.shape[:2], lgs)
    samples = [_densify(lg.dense_px, 1.0) for lg in lgs]
    inside = {
        (a, b): _inside(bands[b], s)
        for a, s in enumerate(samples)
        for b in range(len(lgs))
        if b != a
    }
    # every passage of a centreline through another's band, as (centre, mean colour distance
    # to the DLO's own colour: its median where no other DLO comes near)
    passages: dict[tuple[int, int], list[tuple[np.ndarray, float]]] = {}
    for a, s in enumerate(samples):
        col = _lab(image, s)
        clear = ~np.any([inside[a, b] for b in range(len(lgs)) if b != a], axis=0)
        ref = np.median(col[clear] if clear.sum() >= 10 else col, axis=0)
        dist = np.linalg.norm(col - ref, axis=1)
        for b in range(len(lgs)):
            if b == a:
                continue
            for i0, i1 in _runs(inside[a, b]):
                if i1 - i0 >= MIN_RUN_SAMPLES:
                    mid = s[(i0 + i1) // 2]
                    passages.setdefault((a, b), []).append((mid, float(dist[i0:i1].mean())))
    out = []
    for a in range(len(lgs)):
        for b in range(a + 1, len(lgs)):
            pb = passages.get((b, a), [])
            for ca, ea in passages.get((a, b), []):
                if not pb:
                    continue
                # the other DLO's passage through this crossing: the nearest one
                k = int(np.argmin([np.linalg.norm(cb - ca) for cb, _ in pb]))
                cb, eb = pb[k]
                radius = lgs[a].width_px + lgs[b].width_px
                if np.linalg.norm(cb - ca) > radius:
                    continue
                top, under = (a, b) if ea <= eb else (b, a)
                out.append((0.5 * (ca + cb), top, under, float(radius)))
    return out


def segment_instances(
    mask: np.ndarray, *, image: np.ndarray | None = None, min_area_px: int = 30
) -> tuple[list[LineGraph], np.ndarray]:
    """(H, W) bool mask [+ (H, W, 3) RGB uint8 photo] -> the line graphs (longest first) and an
    (H, W) int32 label map: 0 background, j + 1 the pixels of line graph j.

    Without a photo a crossing's pixels go to the nearest centreline (split between the two);
    with one, to the DLO on top (`crossings_on_top`)."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask: expected a 2D array, got shape {m.shape}")
    if image is not None:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[:2] != m.shape or image.shape[2] < 3:
            raise ValueError(
                f"image: expected an (H, W, 3) RGB array of the mask's {m.shape}, "
                f"got shape {image.shape}"
            )
        if image.dtype != np.uint8:
            raise ValueError(f"image: expected uint8, got {image.dtype}")
    labels = np.zeros(m.shape, dtype=np.int32)
    clean = _cleaned_mask(m, min_area_px)
    lgs = [] if clean is None else _line_graphs_of_clean(clean)
    if not lgs or clean is None:
        return lgs, labels
    ui = cv2.findNonZero(clean.astype(np.uint8)).reshape(-1, 2).astype(np.int64)  # (N, 2) (u, v)
    K = len(lgs)
    if K == 1:
        labels[ui[:, 1], ui[:, 0]] = 1
        return lgs, labels
    # cheap first pass: which DLOs' bands (drawn a little wide) cover each mask pixel
    bands = _bands(m.shape, lgs)
    cover = np.stack([b[ui[:, 1], ui[:, 0]] > 0 for b in bands], axis=1)
    lab = np.argmax(cover, axis=1)
    # the rest (covered by several or by none): the exact distances to each centreline
    amb = np.flatnonzero(cover.sum(axis=1) != 1)
    if amb.size:
        uv = ui[amb].astype(np.float64)
        dist = np.empty((amb.size, K))
        # a k-d tree answers far queries slowly: bounded first, the few left unbounded
        bound = 3.0 * max(lg.width_px for lg in lgs) + 2.0
        trees = [
            cKDTree(_densify(lg.dense_px, 1.0), balanced_tree=False, compact_nodes=False)
            for lg in lgs
        ]
        for j, tree in enumerate(trees):
            dist[:, j], _ = tree.query(uv, distance_upper_bound=bound)
        far = np.flatnonzero(~np.isfinite(dist).any(axis=1))
        for j, tree in enumerate(trees):
            if far.size:
                dist[far, j], _ = tree.query(uv[far])
        lab[amb] = np.argmin(dist, axis=1)
        if image is not None:
            half = np.array([lg.width_px / 2 + BAND_MARGIN_PX for lg in lgs])
            on = dist <= half[None, :]
            # smaller discs last, so that they win where two crossings' discs overlap
            cross = crossings_on_top(lgs, image, bands=bands)
            for c, top, under, r in sorted(cross, key=lambda x: -x[3]):
                near = np.linalg.norm(uv - c, axis=1) <= r
                lab[amb[near & on[:, top] & on[:, under]]] = top
    labels[ui[:, 1], ui[:, 0]] = lab + 1
    return lgs, labels


def perceive_instances(
    mask: np.ndarray,
    *,
    intrinsics: Intrinsics | dict[str, Any],
    T_robot_camera: np.ndarray,
    image: np.ndarray | None = None,
    table_z: float = 0.0,
    previous: np.ndarray | None = None,
    n_nodes: int = N_NODES,
) -> tuple[list[Perceived], np.ndarray]:
    """`perceive_all` with each DLO's visible pixels: (H, W) bool mask [+ (H, W, 3) RGB uint8
    photo] -> every DLO longest first (16 nodes (16, 2) m robot xy, length m) and the (H, W)
    int32 label map of `segment_instances` (j + 1: DLO j; a crossing goes to the DLO on top
    where the photo is given)."""
    if n_nodes < 2:
        raise ValueError("n_nodes: must be >= 2")
    intr = as_intrinsics(intrinsics)
    lgs, labels = segment_instances(mask, image=image)
    found = [
        _perceive_graph(
            lg,
            intrinsics=intr,
            T_robot_camera=T_robot_camera,
            table_z=table_z,
            previous=previous,
            n_nodes=n_nodes,
        )
        for lg in lgs
    ]
    return found, labels
