"""Masks whose outline follows the DLO's silhouette in the photo (issue 39).

A tube of one width around a centreline misses a strip along both edges wherever the DLO is
wider than its mean width, and claims background where it is narrower. `edge_offsets`
measures, at every ~1 px sample of a (corrected) centreline, where the photo shows the DLO's
two edges: across the DLO the colour's distance from the DLO's own colour at that sample
rises at each edge; the steepest rise within [0.5, 1.6] x w/2 of the centre on each side,
to sub-pixel (a parabola through the peak). Samples without a clear edge (a crossing, the
image border, a faint edge) take their neighbours' edges; both sides are smoothed along the
DLO by a running median. `silhouette_mask` draws the region between the two edges
(`polyline_mask_2d` about the edges' midline at their separation). Ends: the corrector puts
each end half a width before the tip and the mask's round cap stops at it; where the photo
shows a cut end (the DLO's colour stops along a straight line across it,
`flat_end`), the cap is cut square at the tip.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from scipy import ndimage

from models.polylines import polyline_tangents, resample_by_spacing
from workers.labeling.masks import polyline_mask_2d

__all__ = ["edge_offsets", "flat_end", "silhouette_mask"]

_DT = 0.25  # profile step across the DLO, px
_MIN_CONTRAST = 20.0  # least colour difference between a DLO and its background, levels


def _profiles(img: np.ndarray, uv: np.ndarray, nrm: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """(H, W, C) float32, K points (K, 2) and normals (K, 2), offsets (S,) -> (K, S, C)
    bilinear samples at uv + offs * nrm (replicated border)."""
    pts = uv[:, None, :] + offs[None, :, None] * nrm[:, None, :]
    mx, my = pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(*mx.shape, -1)


def edge_offsets(
    image: np.ndarray, uv: np.ndarray, width: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 image, (K, 2) px centreline (~1 px spacing), width (K,) or scalar px
    -> (left (K,), right (K,), found (K,) bool): the distances px from each point to the DLO's
    edge along -normal and +normal (normal = tangent turned by -90 degrees), and where both
    edges were measured (elsewhere the edges come from the neighbours, or w/2).

    Across the DLO each colour is placed between the DLO's own (the core's) and the
    background's beside it on that side (s = 1 on the DLO, 0 off it, along the line between
    the two colours: a tube's shading darkens its edges but keeps them nearer its own colour
    than the background's); the edge is where s falls through 1/2 most steeply, within
    [0.5, 1.6] x w/2 of the centre, to sub-pixel (linear between the two samples)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    K = len(uv)
    w = np.broadcast_to(np.asarray(width, float), (K,)).astype(float)
    half = 0.5 * w
    if K < 3:
        return half.copy(), half.copy(), np.zeros(K, bool)
    tg = polyline_tangents(uv)
    nrm = np.stack([tg[:, 1], -tg[:, 0]], 1)
    hm = float(np.median(half))
    offs = np.arange(-2.0 * hm - 2.0, 2.0 * hm + 2.0 + 1e-9, _DT)
    img = cv2.GaussianBlur(np.asarray(image, np.float32), (0, 0), 0.6)
    prof = _profiles(img, uv, nrm, offs)  # (K, S, 3)
    along = int(max(5, 2 * round(hm) + 1))
    out = []
    rows = np.arange(K)
    for side in (-1.0, 1.0):
        t = side * offs  # outward distance from the centre
        beside = (t >= 1.25 * hm + 1.0) & (t <= 1.25 * hm + 3.0)
        bg = np.median(prof[:, beside], axis=1)
        bg = ndimage.median_filter(bg, size=(along, 1), mode="nearest")
        rim = (t >= 0.45 * hm) & (t <= 0.7 * hm)  # the DLO's colour towards this edge
        fg = ndimage.median_filter(np.median(prof[:, rim], axis=1), size=(along, 1), mode="nearest")
        axis = fg - bg
        n2 = np.maximum((axis**2).sum(1), 1e-6)
        s = np.einsum("ksc,kc->ks", prof - bg[:, None, :], axis) / n2[:, None]
        order = np.argsort(t)  # outward
        s, to = s[:, order], t[order]
        a, b = s[:, :-1], s[:, 1:]
        tm = 0.5 * (to[:-1] + to[1:])
        # half way between the background and the DLO's colour just inside the edge (a
        # blurred dark rim's half-way point lies further out than its core's)
        inner = (to >= 0.45 * hm) & (to <= 0.95 * hm)
        thr = 0.5 * np.clip(s[:, inner].max(axis=1), 1.0, 3.0)[:, None]
        cross = (a >= thr) & (b < thr)
        cross &= (tm[None, :] >= 0.5 * half[:, None]) & (tm[None, :] <= 1.6 * half[:, None])
        slope = np.where(cross, a - b, -np.inf)
        j = np.argmax(slope, axis=1)
        ok = np.isfinite(slope[rows, j]) & (np.sqrt(n2) >= _MIN_CONTRAST)
        aj, bj = a[rows, j], b[rows, j]
        frac = np.clip((aj - thr[:, 0]) / np.maximum(aj - bj, 1e-9), 0, 1)
        at = to[j] + frac * _DT
        out.append((at, ok))
    (lt, lok), (rt, rok) = out
    found = lok & rok
    left = _along(lt, lok, half)
    right = _along(rt, rok, half)
    return left, right, found


def _along(x: np.ndarray, ok: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """(K,) measured edge distances, (K,) bool measured, (K,) fallback -> the measured ones
    with their outliers (off a running median by > 25 %) dropped, the gaps interpolated, and
    a running median over ~ one width then a short mean."""
    K = len(x)
    if ok.sum() < max(3, K // 10):
        return fallback.copy()
    k = np.arange(K)
    filled = np.interp(k, k[ok], x[ok])
    size = int(max(5, 2 * round(float(np.median(fallback))) + 1))
    med = ndimage.median_filter(filled, size=size, mode="nearest")
    good = ok & (np.abs(x - med) <= 0.25 * np.maximum(med, 1.0))
    if good.sum() < 3:
        return fallback.copy()
    filled = np.interp(k, k[good], x[good])
    med = ndimage.median_filter(filled, size=size, mode="nearest")
    return ndimage.uniform_filter1d(med, 3, mode="nearest")


def flat_end(
    image: np.ndarray, uv: np.ndarray, left: float, right: float, *, at_start: bool
) -> bool:
    """Whether the photo shows a cut (flat) end at one end of a centreline (K, 2) px whose
    last point lies half a width before the tip: the DLO's colour, along lines beside the
    axis at 0.7 x each half-width, still reaches at least 0.8 of the way to the tip, where a
    round end's has stopped (at 0.7 of a half-width off the axis a rounded cap recedes by
    ~0.29 of a half-width)."""
    uv = np.asarray(uv, float)
    if len(uv) < 4:
        return False
    p = uv[::-1] if at_start else uv
    tg = p[-1] - p[-4]
    tg = tg / max(float(np.linalg.norm(tg)), 1e-9)
    nrm = np.array([tg[1], -tg[0]])
    hm = 0.5 * (left + right)
    if hm < 2.5:  # too thin to tell
        return False
    img = np.asarray(image, np.float32)
    steps = np.arange(-hm, 2.0 * hm + 1e-9, 0.5)  # along the axis from the last point
    reach = []
    for lat in (0.0, -0.7 * left, 0.7 * right):
        pts = p[-1] + lat * nrm + steps[:, None] * tg
        prof = cv2.remap(
            img,
            pts[:, 0].astype(np.float32)[None],
            pts[:, 1].astype(np.float32)[None],
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )[0]
        own, beyond = prof[: int(0.5 * hm / 0.5) + 1].mean(0), prof[-4:].mean(0)
        contrast = float(np.linalg.norm(own - beyond))
        if contrast < 25:
            return False
        d = np.linalg.norm(prof - own, axis=1)
        out = np.flatnonzero(d > 0.5 * contrast)
        reach.append(steps[out[0]] if len(out) else steps[-1])
    tip = reach[0]
    if tip < 0.5 * hm:
        return False
    return min(reach[1], reach[2]) >= tip - 0.1 * hm - 0.5


def silhouette_mask(
    image: np.ndarray,
    uv: np.ndarray,
    width: np.ndarray | float,
    shape: Sequence[int],
) -> tuple[np.ndarray, dict]:
    """(H, W, 3) uint8 image, (K, 2) px centreline, width (K,) or scalar px, (H, W) -> (mask
    (H, W) bool between the photo's two edges of the DLO, with round caps or, where the
    photo shows a cut end, square ones; info {edges_found: fraction of samples with both
    edges measured, width_px: median edge separation, ends: [start, end] "flat"/"round"})."""
    P = np.asarray(uv, float).reshape(-1, 2)
    H, W = int(shape[0]), int(shape[1])
    w = np.broadcast_to(np.asarray(width, float), (len(P),)).astype(float)
    if len(P) < 3:
        return polyline_mask_2d(P, w, (H, W)), {"edges_found": 0.0}
    P, w = resample_by_spacing(P, 1.0, values=w)
    left, right, found = edge_offsets(image, P, w)
    tg = polyline_tangents(P)
    nrm = np.stack([tg[:, 1], -tg[:, 0]], 1)
    mid = P + (0.5 * (right - left))[:, None] * nrm
    sep = left + right
    mask = polyline_mask_2d(mid, sep, (H, W))
    ends = []
    for at_start in (True, False):
        i = 0 if at_start else -1
        flat = flat_end(image, P, float(left[i]), float(right[i]), at_start=at_start)
        ends.append("flat" if flat else "round")
        if flat:
            _square_end(mask, mid, sep, at_start=at_start)
    info = {
        "edges_found": round(float(found.mean()), 3),
        "width_px": round(float(np.median(sep)), 2),
        "ends": ends,
    }
    return mask, info


def _square_end(mask: np.ndarray, mid: np.ndarray, sep: np.ndarray, *, at_start: bool) -> None:
    """Turn one round cap of `mask` (H, W) bool (drawn about centreline mid (K, 2), widths
    sep (K,)) into a square one at the tip, half a width beyond the last point: the pixels
    within the cap's disc beyond the last point are replaced by the square's."""
    p = mid[::-1] if at_start else mid
    end, r = p[-1], 0.5 * float(sep[0] if at_start else sep[-1])
    tg = p[-1] - p[-4] if len(p) >= 4 else p[-1] - p[0]
    tg = tg / max(float(np.linalg.norm(tg)), 1e-9)
    H, W = mask.shape
    x0, x1 = int(max(end[0] - 2 * r - 2, 0)), int(min(end[0] + 2 * r + 3, W))
    y0, y1 = int(max(end[1] - 2 * r - 2, 0)), int(min(end[1] + 2 * r + 3, H))
    if x1 <= x0 or y1 <= y0:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1]
    dx, dy = xx - end[0], yy - end[1]
    along = dx * tg[0] + dy * tg[1]
    across = np.abs(-dx * tg[1] + dy * tg[0])
    beyond = along > 0
    square = beyond & (along <= r) & (across <= r)
    sub = mask[y0:y1, x0:x1]
    sub[beyond & (np.hypot(dx, dy) <= r + 0.5)] = False
    sub[square] = True
