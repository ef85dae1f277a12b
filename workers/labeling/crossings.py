"""Who is on top where DLO masks cross, and what an unannotated DLO hides (issue 39).

A COCO instance mask holds the pixels of its object that the photo shows: at a crossing the
pixels belong to the DLO on top. `resolve_crossings` decides each overlap region (a connected
part of the pixels several masks claim) as a whole, from three kinds of evidence:
- colour continuity (mBEST's rule): the region shows the colour of the DLO on top, its own
  colour next to the crossing (the median of its unshared pixels around the region);
- edge continuity: the DLO on top keeps its two edges through the crossing, the one below
  has none there (its borders run inside the upper DLO): the colour step across each
  claimant's borders inside the region;
- depth (3D instances): the refined centrelines' depth in this view (`LineDepth`), nearer
  on top. Exact where the image is ambiguous (two DLOs of one colour), a few mm off where it
  is not; it decides where the image's confidence is low or the two colours alike.
`hidden_by_unlabelled` takes out of a mask the stretches where the photo shows another
colour across the whole DLO, for a short length: a DLO nobody annotated lying on it.
Each mask's info lists its crossings: the other mask, on top or not, what decided, and the
confidence (0..1), so a reviewer can find the uncertain ones.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from models.polylines import polyline_tangents, resample_by_spacing
from workers.labeling.masks import LineDepth, nonzero_2d, resolve_overlaps
from workers.labeling.pixels import BAND_OUT_WIDTHS

__all__ = ["CrossingLine", "hidden_by_unlabelled", "resolve_crossings", "visible_masks"]

# colour distance (RGB units) under which two DLOs' colours count as alike
ALIKE_RGB = 30.0
# the image's confidence under which the depth decides (where there is one)
DEPTH_BELOW = 0.35


@dataclass(frozen=True)
class CrossingLine:
    """A mask's centreline (K, 2) px and width px (scalar or (K,)), and its depth along the
    line where it is a 3D instance's (`LineDepth`, None for a 2D annotation)."""

    uv: np.ndarray
    width: np.ndarray | float
    depth: LineDepth | None = None


def _own_colour(img: np.ndarray, own: np.ndarray) -> np.ndarray | None:
    """(h, w, 3) float crop, (h, w) bool pixels of one DLO only -> its median colour (3,) or
    None where it shows under 10 pixels."""
    px = img[own]
    return np.median(px, axis=0) if len(px) >= 10 else None


def _border_step(img: np.ndarray, line: CrossingLine, region: np.ndarray, origin) -> float:
    """Mean colour step (RGB units) across a line's two borders where they run inside region
    ((h, w) bool in the crop at origin (y0, x0)); NaN where no border sample falls in it."""
    uv = np.asarray(line.uv, float)
    w = np.broadcast_to(np.asarray(line.width, float), (len(uv),))
    y0, x0 = origin
    h, wd = region.shape
    tg = polyline_tangents(uv)
    nrm = np.stack([tg[:, 1], -tg[:, 0]], 1)
    steps = []
    for side in (-1.0, 1.0):
        edge = uv + side * (0.5 * w)[:, None] * nrm - [x0, y0]
        ii, jj = np.round(edge[:, 1]).astype(int), np.round(edge[:, 0]).astype(int)
        ok = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < wd)
        ok[ok] = region[ii[ok], jj[ok]]
        if not ok.any():
            continue
        a = edge[ok] - 1.5 * side * nrm[ok]  # inside the line's DLO
        b = edge[ok] + 1.5 * side * nrm[ok]  # outside it
        ca = cv2.remap(img, *(a.T[:, None, :].astype(np.float32)), cv2.INTER_LINEAR)[0]
        cb = cv2.remap(img, *(b.T[:, None, :].astype(np.float32)), cv2.INTER_LINEAR)[0]
        steps.append(np.linalg.norm(ca - cb, axis=1))
    return float(np.concatenate(steps).mean()) if steps else float("nan")


def _decide(
    img: np.ndarray,
    *,
    box: np.ndarray,
    reg: np.ndarray,
    claim: list[int],
    lines: Sequence[CrossingLine | None],
    origin: tuple[int, int],
    depth_at: dict[int, float],
) -> tuple[list[int], str, float]:
    """One overlap region -> (its claimants from the top down, what decided: "colour+edges" /
    "depth" / "none", the confidence 0..1 of the top one's place). box: (N, h, w) bool masks
    in the crop, reg: (h, w) bool region."""
    single = box.sum(0) == 1
    score = np.zeros(len(claim))
    colours = []
    for i, k in enumerate(claim):
        c = _own_colour(img, box[k] & single)
        colours.append(c)
        if c is not None:  # colour continuity: how unlike the region is this DLO's colour
            score[i] -= float(np.linalg.norm(img[reg] - c, axis=1).mean())
        ln = lines[k]
        if ln is not None:  # edge continuity: its borders show through the region
            e = _border_step(img, ln, reg, origin)
            score[i] += 0.5 * e if np.isfinite(e) else 0.0
    order = np.argsort(-score)
    best, second = int(order[0]), int(order[1])
    spread = abs(score[best]) + abs(score[second])
    conf = float(np.clip((score[best] - score[second]) / max(spread, 1e-6), 0.0, 1.0))
    alike = any(c is None for c in colours) or (
        float(np.linalg.norm(colours[best] - colours[second])) < ALIKE_RGB
    )
    if all(k in depth_at for k in claim) and (conf < DEPTH_BELOW or alike):
        z = np.array([depth_at[k] for k in claim])
        near = np.argsort(z)
        dz = float(z[near[1]] - z[near[0]]) if len(z) > 1 else 0.0
        # depth's confidence: 1 at a separation of a few mm
        return [claim[i] for i in near], "depth", float(np.clip(dz / 0.004, 0.0, 1.0))
    ranked = [claim[i] for i in order]
    if spread <= 1e-6:
        return ranked, "none", 0.0
    return ranked, "colour+edges", conf


def _is_crossing(thick: np.ndarray, claim: list[int], lines) -> bool:
    """Whether an overlap region is a crossing (one DLO across another: the region as thick
    as the thinner claimant, its inscribed radius (`thick`: the region's distance transform)
    at least 0.3 of that width) rather than a sliver two masks share along their sides."""
    widths = [float(np.median(np.asarray(lines[k].width, float))) for k in claim if lines[k]]
    return bool(widths) and float(thick.max()) >= 0.3 * min(widths)


def resolve_crossings(
    image: np.ndarray,
    masks: Sequence[np.ndarray],
    lines: Sequence[CrossingLine | None],
    *,
    image_f32: np.ndarray | None = None,
) -> tuple[list[np.ndarray], list[list[dict]]]:
    """(H, W, 3) uint8 image (image_f32: the same as float32, where the caller has it),
    N (H, W) bool masks, per mask its `CrossingLine` (or None) ->
    (disjoint masks, per mask its crossings [{with: index of the other mask, on_top: bool,
    by: what decided, confidence: 0..1, pixels: the region's size}]). Each crossing of two
    masks (an overlap region as thick as the DLOs, `_is_crossing`) goes whole to the one on
    top (`_decide`); the other overlaps (slivers along two masks' sides, three DLOs meeting)
    pixel by pixel to the claimant whose colour they show, else the nearer
    (`resolve_overlaps`), and are not listed."""
    if len(masks) != len(lines):
        raise ValueError("lines: expected one per mask")
    M = np.stack([np.asarray(m, bool) for m in masks]) if len(masks) else np.zeros((0, 1, 1))
    infos: list[list[dict]] = [[] for _ in masks]
    if len(M) < 2:
        return [m.copy() for m in M], infos
    img_all = np.asarray(image, np.float32) if image_f32 is None else image_f32
    count = M.sum(0, dtype=np.uint8)
    conflict = count > 1
    if not conflict.any():
        return [m.copy() for m in M], infos
    H, W = conflict.shape
    n_lab, lab, stats, thick = _conflict_regions(conflict)
    # pixel by pixel first (`resolve_overlaps`: each to the claimant whose colour it shows,
    # else the nearer): right where two masks share a sliver along their sides
    depths = [ln.depth if ln is not None and ln.depth is not None else 0.0 for ln in lines]
    out = np.stack(resolve_overlaps(list(M), depths, image=image))
    for c in range(1, n_lab):
        x, y, w, h, area = (int(v) for v in stats[c])
        pad = max(w, h) // 2 + 12
        y0, y1, x0, x1 = max(y - pad, 0), min(y + h + pad, H), max(x - pad, 0), min(x + w + pad, W)
        reg = lab[y0:y1, x0:x1] == c
        box = M[:, y0:y1, x0:x1]
        claim = [k for k in range(len(M)) if box[k][reg].any()]
        if len(claim) != 2 or not _is_crossing(thick[y0:y1, x0:x1][reg], claim, lines):
            # a sliver, or three DLOs meeting (one region, pairs on top of each other in
            # turn): pixel by pixel
            continue
        img = np.ascontiguousarray(img_all[y0:y1, x0:x1])
        depth_at = {}
        rv, ru = nonzero_2d(reg)
        for k in claim:
            d = lines[k].depth if lines[k] is not None else None
            if d is not None and len(d.z):
                z = d.at(rv + y0, ru + x0)
                if np.isfinite(z).any():
                    depth_at[k] = float(np.nanmean(z))
        ranked, by, conf = _decide(
            img, box=box, reg=reg, claim=claim, lines=lines, origin=(y0, x0), depth_at=depth_at
        )
        # each pixel to the highest of the claimants that claim it
        taken = np.zeros(reg.shape, bool)
        for k in ranked:
            mine = reg & box[k] & ~taken
            out[k, y0:y1, x0:x1][reg] = mine[reg]
            taken |= mine
        for k in claim:
            for j in (j for j in claim if j != k):
                infos[k].append(
                    {
                        "with": j,
                        "on_top": ranked.index(k) < ranked.index(j),
                        "by": by,
                        "confidence": round(conf, 3),
                        "pixels": area,
                    }
                )
    return list(out), infos


def _conflict_regions(conflict: np.ndarray):
    """(H, W) bool pixels several masks claim -> (their 8-connected regions' count + 1,
    (H, W) int32 labels, (count + 1, 5) stats (x, y, w, h, area), (H, W) float32 distance of
    each to the nearest unclaimed pixel), computed in the pixels' bounding box and a 1 px
    ring (unclaimed: the distances the same as over the whole image; ~7 ms less a call on
    896x672)."""
    H, W = conflict.shape
    vv, uu = nonzero_2d(conflict)
    y0, x0 = max(int(vv.min()) - 1, 0), max(int(uu.min()) - 1, 0)
    y1, x1 = min(int(vv.max()) + 2, H), min(int(uu.max()) + 2, W)
    box = np.ascontiguousarray(conflict[y0:y1, x0:x1], dtype=np.uint8)
    n_lab, lab_box, stats, _ = cv2.connectedComponentsWithStats(box, 8)
    stats[:, 0] += x0
    stats[:, 1] += y0
    lab = np.zeros((H, W), np.int32)
    lab[y0:y1, x0:x1] = lab_box
    thick = np.zeros((H, W), np.float32)
    thick[y0:y1, x0:x1] = cv2.distanceTransform(box, cv2.DIST_L2, 3)
    return n_lab, lab, stats, thick


def _samples(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 image, (K, 2) px points -> (K, 3) bilinear colours (border kept)."""
    p = pts.astype(np.float32)
    out = cv2.remap(img, p[None, :, 0], p[None, :, 1], cv2.INTER_LINEAR, None, cv2.BORDER_REPLICATE)
    return out[0]


def _running_median(x: np.ndarray, win: int) -> np.ndarray:
    """(K, C) samples -> their running median over win samples along K (ends held), taken on
    every q-th sample (q ~ win / 15) and interpolated back: a window of 12 widths over every
    ~1 px sample cost ~10 ms a DLO; the colour varies over widths, not pixels."""
    K = len(x)
    q = max(1, win // 15)
    sub = ndimage.median_filter(x[::q], size=(max(3, win // q) | 1, 1), mode="nearest")
    at = np.arange(0, K, q)
    k = np.arange(K)
    return np.stack([np.interp(k, at, sub[:, j]) for j in range(x.shape[1])], 1)


def _crosses_itself(P: np.ndarray, i: int, w: float) -> bool:
    """Whether the centreline (K, 2) px (~1 px spacing) passes within a width of its point i
    again, more than 3 widths of arc away from it: the DLO crossing itself there."""
    far = np.abs(np.arange(len(P)) - i) > 3.0 * w
    return bool(far.any() and np.min(np.linalg.norm(P[far] - P[i], axis=1)) < w)


def _nearest_in(
    tree, pixels: tuple[np.ndarray, np.ndarray], P: np.ndarray, s: int, e: int, *, reach: float
):
    """The mask pixels (rows, columns) whose nearest centreline point (`tree` of P
    (K, 2) px) is one of P[s:e] -> (rows, columns). Only the pixels within reach px of the
    stretch's bounding box are queried: a mask's pixels lie within half a width of its line,
    plus at most BAND_OUT_WIDTHS widths where it follows the photo's colours
    (`pixels.follow_colours`), so one farther from the stretch has a nearer point elsewhere;
    a query over every pixel of a long DLO cost ~6 ms on mBEST's 896x672 photos."""
    mv, mu = pixels
    lo, hi = P[s:e].min(0) - reach, P[s:e].max(0) + reach
    cand = np.flatnonzero((mu >= lo[0]) & (mu <= hi[0]) & (mv >= lo[1]) & (mv <= hi[1]))
    _, near = tree.query(np.stack([mu[cand], mv[cand]], 1).astype(float))
    sel = cand[(near >= s) & (near < e)]
    return mv[sel], mu[sel]


def hidden_by_unlabelled(
    image: np.ndarray,
    mask: np.ndarray,
    uv: np.ndarray,
    width: np.ndarray | float,
    *,
    min_rgb: float = 45.0,
    max_len: float = 6.0,
    known: np.ndarray | None = None,
) -> tuple[np.ndarray, list[dict]]:
    """(H, W, 3) uint8 image, (H, W) bool mask of one DLO, its centreline (K, 2) px and width
    -> (the mask without the stretches another DLO hides, [{at: (u, v) px, length_px}]).
    A hidden stretch: along the centreline the photo's colour (the middle third across the
    DLO) departs from the DLO's own (a running median over ~12 widths) by more than
    max(min_rgb, 4 x its usual scatter), for between half a width and max_len widths, with
    the DLO's own colour on both sides, and not where the DLO crosses itself (its own other
    pass, `_crosses_itself`) or the colour shown is the ground's beside the DLO (the line ran
    off its DLO); there the pixels unlike the DLO's colour and nearer the one shown go. known
    ((H, W) bool): the other masks' pixels; a stretch whose middle lies in them is a crossing
    of an annotated DLO (`resolve_crossings` decided it): left alone where this DLO is on top,
    else cleaned the same way (the upper mask may be narrower than the DLO it shows) but not
    reported."""
    m = np.asarray(mask, bool).copy()
    P = np.asarray(uv, float).reshape(-1, 2)
    if len(P) < 8:
        return m, []
    w = np.broadcast_to(np.asarray(width, float), (len(P),)).astype(float)
    P, w = resample_by_spacing(P, 1.0, values=w)
    wm = float(np.median(w))
    img = np.asarray(image, np.float32)
    tg = polyline_tangents(P)
    nrm = np.stack([tg[:, 1], -tg[:, 0]], 1)
    offs = np.linspace(-wm / 6, wm / 6, 5)
    pts = P[:, None, :] + offs[None, :, None] * nrm[:, None, :]
    prof = cv2.remap(
        img,
        pts[..., 0].astype(np.float32),
        pts[..., 1].astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    col = np.median(prof, axis=1)  # (K, 3)
    win = int(max(15, 12 * wm)) | 1
    own = _running_median(col, win)
    beside: list[np.ndarray] = []  # the ground's colour each side, where a stretch is found
    d = np.linalg.norm(col - own, axis=1)
    thr = max(min_rgb, 4.0 * float(np.median(d)))
    far = d > thr
    found = []
    edges = np.diff(np.concatenate([[0], far.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    tree = None
    for s, e in zip(starts, ends, strict=True):
        n = e - s
        if n < 0.5 * wm or n > max_len * wm or s == 0 or e == len(P):
            continue
        cu, cv = np.round(P[(s + e) // 2]).astype(int)
        inside = 0 <= cv < m.shape[0] and 0 <= cu < m.shape[1]
        annotated = known is not None and inside and bool(known[cv, cu])
        if annotated and m[cv, cu]:
            continue  # a crossing this DLO is on top of
        if _crosses_itself(P, (s + e) // 2, wm):
            continue  # the DLO crossing itself: its own other pass, not another DLO
        shown = np.median(col[s:e], axis=0)
        if not beside:
            ring = [P + t * (wm + 2.0) * nrm for t in (-1.0, 1.0)]
            beside = [_running_median(_samples(img, p), win) for p in ring]
        if min(np.linalg.norm(shown - b[(s + e) // 2]) for b in beside) < thr:
            continue  # the background's colour: the line ran off its DLO, nothing lies on it
        if tree is None:
            mv, mu = nonzero_2d(m)
            if len(mv) == 0:
                break
            tree = cKDTree(P)
        reach = (1.0 + BAND_OUT_WIDTHS) * float(w.max()) + 8.0
        pv, pu = _nearest_in(tree, (mv, mu), P, s, e, reach=reach)
        ref = own[(s + e) // 2]
        dref = np.linalg.norm(img[pv, pu] - ref, axis=1)
        # unlike the DLO's colour, and nearer the colour shown over the stretch than to it
        unlike = (dref > 0.5 * thr) & (np.linalg.norm(img[pv, pu] - shown, axis=1) < dref)
        m[pv[unlike], pu[unlike]] = False
        if annotated:
            continue  # what is left of a crossing another mask is on top of: not reported
        mid = P[(s + e) // 2]
        found.append(
            {"at": [round(float(mid[0]), 1), round(float(mid[1]), 1)], "length_px": int(n)}
        )
    return m, found


def visible_masks(
    image: np.ndarray,
    masks: Sequence[np.ndarray],
    lines: Sequence[CrossingLine | None],
) -> tuple[list[np.ndarray], list[dict]]:
    """The mask-building stage's last step: N (H, W) bool masks of one (H, W, 3) uint8 image
    and their `CrossingLine`s (None: no line known) -> (the pixels the photo shows of each,
    disjoint; per mask its info {crossings: [...] (`resolve_crossings`), hidden: [...]
    (`hidden_by_unlabelled`)}, keys only where there is something to say)."""
    img = np.asarray(image, np.float32)  # once for every mask (~2 ms a call on 896x672)
    out, crossings = resolve_crossings(image, masks, lines, image_f32=img)
    claims = np.sum([np.asarray(m, bool) for m in masks], axis=0, dtype=np.uint8) if masks else None
    infos: list[dict] = []
    for k, ln in enumerate(lines):
        info: dict = {}
        if crossings[k]:
            info["crossings"] = crossings[k]
        if ln is not None and out[k].any():
            known = claims > np.asarray(masks[k], bool)  # the other masks' pixels
            out[k], hidden = hidden_by_unlabelled(img, out[k], ln.uv, ln.width, known=known)
            if hidden:
                info["hidden"] = hidden
        infos.append(info)
    return out, infos
