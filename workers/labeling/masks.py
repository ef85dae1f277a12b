"""Instance masks from centrelines: 3D tube (DLO-WSL polygon) and 2D polyline with width."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from models.polylines import resample_by_spacing
from workers.labeling.geometry import Intrinsics
from workers.labeling.projection import (
    camera_points,
    fov_limits,
    monotonic_radius,
    project_camera_points,
)

SHIFT = 4  # sub-pixel bits for cv2 drawing
_ONE = 1 << SHIFT


def _fx(p: np.ndarray) -> np.ndarray:
    """Float px -> cv2 fixed-point int32."""
    return np.round(np.asarray(p) * _ONE).astype(np.int32)


def _shape(shape: Sequence[int], name: str = "shape") -> tuple[int, int]:
    if len(shape) < 2 or int(shape[0]) <= 0 or int(shape[1]) <= 0:
        raise ValueError(f"{name}: expected (H, W) with positive sizes")
    return int(shape[0]), int(shape[1])


def nonzero_2d(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """np.nonzero of a 2D array (rows, columns, in the same order), from the flat indices:
    ~15x faster on a 960x540 mask (0.1 vs 2.2 ms), where np.nonzero's 2D path dominated the
    overlap resolution."""
    a = np.asarray(a)
    if a.ndim != 2:
        raise ValueError(f"a: expected a 2D array, got {a.ndim}D")
    return np.divmod(np.flatnonzero(a), a.shape[1])


def _claims(masks: np.ndarray) -> np.ndarray:
    """(N, H, W) bool -> (H, W) how many masks claim each pixel (summed in uint8 where N < 256:
    a tenth of the time of numpy's default int64 sum on 960x540)."""
    return masks.sum(0, dtype=np.uint8 if len(masks) < 256 else np.int64)


@dataclass(frozen=True, eq=False)
class LineDepth:
    """A mask's depth as its centreline carries it: (K, 2) px points, their (K,) depths m and
    the segments that join two runs (`breaks`, not part of the line). A pixel's depth is that
    of its nearest centreline point (`at`). Resolving overlaps needs the depth only where masks
    meet, a few hundred pixels: a KD query there instead of a depth map over every mask pixel."""

    uv: np.ndarray
    z: np.ndarray
    breaks: tuple[int, ...] = ()
    _tree: list = field(default_factory=list, repr=False, compare=False)

    def __post_init__(self) -> None:
        uv = np.asarray(self.uv, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(self.z, dtype=np.float64).reshape(-1)
        if len(uv) != len(z):
            raise ValueError("z: expected one depth per centreline point")
        keep = np.all(np.isfinite(uv), axis=1) & np.isfinite(z)
        if not keep.all():  # points without a position or depth left out, the breaks kept
            new = np.cumsum(keep) - 1
            breaks = {int(new[b]) for b in self.breaks if 0 <= new[b] < keep.sum() - 1}
            object.__setattr__(self, "breaks", tuple(sorted(breaks)))
            uv, z = uv[keep], z[keep]
        object.__setattr__(self, "uv", uv)
        object.__setattr__(self, "z", z)

    @classmethod
    def concat(cls, parts: Sequence[LineDepth]) -> LineDepth:
        """The runs of one instance as one depth (a pixel's nearest point on any run)."""
        parts = [p for p in parts if len(p.z)]
        if not parts:
            return cls(np.zeros((0, 2)), np.zeros(0))
        ends = np.cumsum([len(p.z) for p in parts])
        starts = ends - [len(p.z) for p in parts]
        breaks = [int(s0) + b for s0, p in zip(starts, parts, strict=True) for b in p.breaks]
        breaks += [int(n) - 1 for n in ends[:-1]]
        return cls(
            np.concatenate([p.uv for p in parts]),
            np.concatenate([p.z for p in parts]),
            tuple(sorted(breaks)),
        )

    def at(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Depths m at pixels (rows, cols) (same shape); NaN where the line has no point."""
        rows, cols = np.asarray(rows), np.asarray(cols)
        if len(self.z) == 0:
            return np.full(rows.shape, np.nan)
        if not self._tree:
            self._tree.append(cKDTree(self.uv))
        _, j = self._tree[0].query(np.stack([cols, rows], -1).astype(np.float64))
        return self.z[j]

    def mean(self) -> float | None:
        """The mean depth along the line, each sample weighted by the length it stands for."""
        if len(self.z) == 0:
            return None
        seg = np.linalg.norm(np.diff(self.uv, axis=0), axis=1)
        seg[list(self.breaks)] = 0.0
        wt = np.concatenate([seg, [0.0]]) + np.concatenate([[0.0], seg])
        return float(np.average(self.z, weights=wt)) if wt.sum() > 0 else float(self.z.mean())


def _ranges(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M,) counts -> (owner (sum n,), position within its own range (sum n,)): the ranges
    0..n_i-1 of every i laid end to end, as flat arrays."""
    owner = np.repeat(np.arange(len(n)), n)
    return owner, np.arange(len(owner)) - np.repeat(np.cumsum(n) - n, n)


def _subdivide(P: np.ndarray, attrs: np.ndarray, step_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) polyline and (M, A) per-vertex attributes -> the same polyline with every segment
    cut into equal parts of at most step_px (the vertices kept, corners exact), attributes
    interpolated linearly along each segment."""
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    parts = np.maximum(np.ceil(seg / step_px), 1).astype(np.int64)
    i, j = _ranges(parts)
    f = j / parts[i]
    Q = np.concatenate([P[i] + f[:, None] * (P[i + 1] - P[i]), P[-1:]])
    X = np.concatenate([attrs[i] + f[:, None] * (attrs[i + 1] - attrs[i]), attrs[-1:]])
    return Q, X


def _row_ranges(
    P: np.ndarray, r: np.ndarray, rows: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The exact row intervals of the union of the discs (vertex j, radius r_j) and rectangles
    (segment j -> j+1, half-width the ends' mean radius) of a polyline: (row, x_lo, x_hi, part)
    per interval (float x bounds; part j >= 0 a disc, -1 - j a segment's rectangle), rows
    [0, rows) only. Together: the pixel centres within r of the polyline (round joins and caps)."""
    eps = 1e-9

    def spans(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per part the integer rows [lo, hi] it covers -> (part index, row) per pair."""
        a = np.maximum(np.ceil(lo - eps), 0).astype(np.int64)
        n = np.maximum(np.minimum(np.floor(hi + eps), rows - 1).astype(np.int64) - a + 1, 0)
        k, j = _ranges(n)
        return k, a[k] + j

    # discs
    k, v = spans(P[:, 1] - r, P[:, 1] + r)
    half = np.sqrt(np.maximum(r[k] ** 2 - (v - P[k, 1]) ** 2, 0.0))
    out = [(v, P[k, 0] - half, P[k, 0] + half, k)]
    # rectangles: 0 <= (x - Ax) ux + dy uy <= L and |(x - Ax) nx + dy ny| <= r on row v
    d = np.diff(P, axis=0)
    L = np.linalg.norm(d, axis=1)
    seg = np.flatnonzero(L > 1e-12)
    if len(seg):
        A, L = P[seg], L[seg]
        u = d[seg] / L[:, None]
        rs = 0.5 * (r[seg] + r[seg + 1])
        reach = rs * np.abs(u[:, 0])  # the rectangle's half-extent in y from the segment
        k, v = spans(
            np.minimum(A[:, 1], P[seg + 1, 1]) - reach, np.maximum(A[:, 1], P[seg + 1, 1]) + reach
        )
        dy = v - A[k, 1]
        lo = np.full(len(k), -np.inf)
        hi = np.full(len(k), np.inf)
        for slope, c0, c1 in (
            (u[k, 0], -dy * u[k, 1], L[k] - dy * u[k, 1]),
            (-u[k, 1], -rs[k] - dy * u[k, 0], rs[k] - dy * u[k, 0]),
        ):  # c0 <= (x - Ax) slope <= c1
            flat = np.abs(slope) <= 1e-12
            s = np.where(flat, 1.0, slope)
            a, b = np.minimum(c0 / s, c1 / s), np.maximum(c0 / s, c1 / s)
            inside = (c0 <= eps) & (c1 >= -eps)  # a flat slab holds the whole row or none of it
            lo = np.maximum(lo, np.where(flat, np.where(inside, -np.inf, np.inf), a))
            hi = np.minimum(hi, np.where(flat, np.where(inside, np.inf, -np.inf), b))
        out.append((v, A[k, 0] + lo, A[k, 0] + hi, -1 - seg[k]))
    return tuple(np.concatenate(c) for c in zip(*out, strict=True))


# covered pixels counted with their overlaps up to this many times the line's bounding box are
# laid out one by one (thin DLOs: the fast way); beyond it, each row's intervals are summed
_EXPAND_FACTOR = 4


def polyline_mask_2d(
    uv: np.ndarray,
    width_px: float | np.ndarray,
    shape: Sequence[int],
    *,
    sample_px: float = 1.0,
    values: np.ndarray | None = None,
):
    """(M, 2) px centreline, width px (scalar or (M,)) -> (H, W) bool mask.

    With values (M,), returns (mask, value_map (H, W) float32, NaN off-mask): each mask pixel
    gets the mean value of the centreline parts that cover it, the value near its nearest
    centreline point (e.g. depth in m; the mean of the two where a line crosses itself).

    A pixel belongs to the mask when its centre lies within width/2 of the centreline
    (round joins and caps): the exact pixel-centre coverage of the swept disc, computed row by
    row (`_row_ranges`). Where the width or the values vary, the segments are first cut to at
    most `sample_px` (the width within a segment: the mean of its ends; error << 0.1 px)."""
    H, W = _shape(shape)
    P = np.asarray(uv, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 2 or P.shape[0] < 1:
        raise ValueError(f"uv: expected shape (M, 2), got {P.shape}")
    w = np.asarray(width_px, dtype=np.float64)
    if w.ndim == 0:
        w = np.full(len(P), float(w))
    if w.shape != (len(P),):
        raise ValueError("width_px: expected a scalar or shape (M,)")
    vals = None
    if values is not None:
        vals = np.asarray(values, dtype=np.float64).reshape(-1)
        if vals.shape != (len(P),):
            raise ValueError("values: expected shape (M,)")
    good = np.all(np.isfinite(P), axis=1) & np.isfinite(w)
    P, w = P[good], np.maximum(w[good], 0.0)
    mask = np.zeros((H, W), dtype=bool)
    vmap = None
    if vals is not None:
        vals = vals[good]
        vmap = np.full((H, W), np.nan, dtype=np.float32)
    if len(P) == 0 or w.max() <= 0:
        return mask if vmap is None else (mask, vmap)
    r = w / 2.0
    if len(P) > 1 and (vals is not None or np.ptp(r) > 1e-9):
        X = np.stack([r] if vals is None else [r, vals], 1)
        P, X = _subdivide(P, X, sample_px)
        r, vals = X[:, 0], (None if vals is None else X[:, 1])
    row, x_lo, x_hi, part = _row_ranges(P, r, H)
    a = np.maximum(np.ceil(x_lo - 1e-9), 0).astype(np.int64)
    n = np.minimum(np.floor(x_hi + 1e-9), W - 1).astype(np.int64) - a + 1
    keep = n > 0
    row, a, n, part = row[keep], a[keep], n[keep], part[keep]
    if len(row) == 0:
        return mask if vmap is None else (mask, vmap)
    v0, u0 = int(row.min()), int(a.min())
    bw = int((a + n).max()) - u0
    box = (slice(v0, int(row.max()) + 1), slice(u0, u0 + bw))
    size = (box[0].stop - v0) * bw
    start = (row - v0) * bw + (a - u0)  # each interval's first pixel, flat in the box
    pv = None
    if vmap is not None:
        # a disc carries its vertex's value, a rectangle the mean of its segment's ends
        seg = np.maximum(-1 - part, 0)
        pv = np.where(
            part >= 0,
            vals[np.maximum(part, 0)],
            0.5 * (vals[seg] + vals[np.minimum(seg + 1, len(vals) - 1)]),
        )
    if int(n.sum()) <= _EXPAND_FACTOR * size:
        # every covered pixel of every interval, as flat indices into the line's bounding box
        owner, j = _ranges(n)
        idx = start[owner] + j
        if pv is None:
            cnt = np.zeros(size, dtype=bool)  # (covered or not: all a mask needs)
            cnt[idx] = True
            tot = None
        else:
            cnt = np.bincount(idx, minlength=size)
            tot = np.bincount(idx, weights=pv[owner], minlength=size)
    else:
        # the intervals overlap many times over (a wide DLO, its discs ~1 px apart: ~width
        # deep): their starts and ends counted, and summed along each row, the same counts
        # without laying out every pixel (a 999 px wide line took 14 s and GBs that way)
        start = start + (row - v0)  # in rows of bw + 1: an interval ends within its row
        end = start + n
        wide = size + (box[0].stop - v0)

        def summed(weights: np.ndarray | None) -> np.ndarray:
            d = np.bincount(start, weights, minlength=wide) - np.bincount(end, weights, wide)
            return np.cumsum(d).reshape(-1, bw + 1)[:, :bw].ravel()

        cnt = summed(None)
        tot = None if pv is None else summed(pv)
    flat = cnt > 0
    mask[box] = flat.reshape(-1, bw)
    if vmap is not None:
        with np.errstate(invalid="ignore", divide="ignore"):
            vb = (tot / cnt).astype(np.float32)
        vmap[box] = np.where(flat, vb, np.nan).reshape(-1, bw)
    return mask if vmap is None else (mask, vmap)


def _tube_borders(C: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) camera-frame centreline -> (left, right) (N, 3) borders offset by +-radius
    perpendicular to the DLO direction and to the viewing ray."""
    tng = np.gradient(C, axis=0) if len(C) > 1 else np.array([[1.0, 0.0, 0.0]])
    n = np.cross(tng, C)  # C is the viewing ray (camera centre at origin)
    nn = np.linalg.norm(n, axis=1, keepdims=True)
    fallback = np.cross(tng, [0.0, 0.0, 1.0])
    n = np.where(
        nn > 1e-12,
        n / np.maximum(nn, 1e-300),
        fallback / np.maximum(np.linalg.norm(fallback, axis=1, keepdims=True), 1e-12),
    )
    return C + radius * n, C - radius * n


def tube_mask_3d(
    centreline_robot: np.ndarray,
    diameter_m: float,
    T_robot_camera: np.ndarray,
    intr: Intrinsics,
    *,
    spacing_px: float = 3.0,
    shrink_px: float = 0.5,
    depth_map: bool = True,
) -> tuple[np.ndarray, np.ndarray | LineDepth]:
    """(N, 3) robot m centreline, diameter m -> (mask (H, W) bool, depth (H, W) float32 m, NaN off;
    with depth_map False the depth as the projected centreline carries it, a `LineDepth`).

    DLO-WSL polygon: the centreline is resampled (about spacing_px in the image), offset by
    +-diameter/2 perpendicular to its direction and to the viewing ray, both borders projected
    and the quads between them filled (cv2 sub-pixel fill, borders moved in by shrink_px to
    undo cv2's inclusive edges), plus round caps. Out-of-view (and distortion-folded) parts are
    split off, never bridged."""
    C = np.asarray(centreline_robot, dtype=np.float64)
    if C.ndim != 2 or C.shape[1] != 3 or len(C) < 1:
        raise ValueError(f"centreline_robot: expected shape (N, 3), got {C.shape}")
    if not np.all(np.isfinite(C)):
        raise ValueError("centreline_robot: contains non-finite values")
    if not (np.isfinite(diameter_m) and diameter_m > 0):
        raise ValueError("diameter_m: must be > 0")
    H, W = intr.height, intr.width
    mask8 = np.zeros((H, W), dtype=np.uint8)
    depth = np.full((H, W), np.nan, dtype=np.float32) if depth_map else None
    Cc = camera_points(C, T_robot_camera)
    zpos = Cc[:, 2][Cc[:, 2] > 0]
    if len(zpos) == 0:
        return mask8.view(bool), depth if depth_map else LineDepth(np.zeros((0, 2)), [])
    # resample in 3D so that consecutive samples are ~spacing_px apart in the image
    step_m = spacing_px * max(float(zpos.min()), 1e-3) / max(intr.fx, intr.fy)
    if len(Cc) > 1:
        Cc = resample_by_spacing(Cc, max(step_m, 1e-5))
    radius = diameter_m / 2.0
    left, right = _tube_borders(Cc, radius)
    uvc, z = project_camera_points(Cc, intr)
    uvl, _ = project_camera_points(left, intr)
    uvr, _ = project_camera_points(right, intr)
    # visibility: in front, inside the (enlarged) FOV so distortion cannot fold points in,
    # and within a margin of the image
    xmin, xmax, ymin, ymax = fov_limits(intr)
    with np.errstate(invalid="ignore", divide="ignore"):
        xn, yn = Cc[:, 0] / Cc[:, 2], Cc[:, 1] / Cc[:, 2]
        margin = 0.25 * max(H, W)
        ok = (z > 1e-6) & (xn >= xmin) & (xn <= xmax) & (yn >= ymin) & (yn <= ymax)
        ok &= np.hypot(xn, yn) < monotonic_radius(intr.dist_coeffs)
        ok &= (uvc[:, 0] > -margin) & (uvc[:, 0] < W + margin)
        ok &= (uvc[:, 1] > -margin) & (uvc[:, 1] < H + margin)
        ok &= np.all(np.isfinite(uvl), 1) & np.all(np.isfinite(uvr), 1)
    # move borders in by shrink_px (cv2 fills edge pixels inclusively)
    half = 0.5 * (uvl - uvr)
    hl = np.linalg.norm(half, axis=1, keepdims=True)
    scale = np.maximum(hl - shrink_px, 0.0) / np.maximum(hl, 1e-12)
    Lb = uvc + half * scale
    Rb = uvc - half * scale
    rad_px = hl[:, 0] * scale[:, 0]
    # run boundaries
    d = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    Lf, Rf = _fx(Lb), _fx(Rb)
    for s, e in zip(starts, ends, strict=True):
        for i in range(s, e - 1):
            quad = np.array([Lf[i], Lf[i + 1], Rf[i + 1], Rf[i]], dtype=np.int32)
            cv2.fillConvexPoly(mask8, quad, 1, cv2.LINE_8, SHIFT)
            if depth is not None:
                cv2.fillConvexPoly(depth, quad, float(0.5 * (z[i] + z[i + 1])), cv2.LINE_8, SHIFT)
        for i in {s, e - 1}:
            # round caps (a sphere projects to a disc)
            c = tuple(int(v) for v in _fx(uvc[i]))
            rr = int(round(rad_px[i] * _ONE))
            if rr > 0:
                cv2.circle(mask8, c, rr, 1, -1, cv2.LINE_8, SHIFT)
                if depth is not None:
                    cv2.circle(depth, c, rr, float(z[i]), -1, cv2.LINE_8, SHIFT)
    if depth is None:
        return mask8.view(bool), LineDepth.concat(
            [LineDepth(uvc[s:e], z[s:e]) for s, e in zip(starts, ends, strict=True)]
        )
    # (the depth map was drawn with the mask's own calls: NaN exactly off the mask)
    return mask8.view(bool), depth


def resolve_overlaps(
    masks: Sequence[np.ndarray],
    depths: Sequence[np.ndarray | float | LineDepth],
    *,
    image: np.ndarray | None = None,
    min_margin: float = 12.0,
) -> list[np.ndarray]:
    """Give each pixel claimed by several masks to the nearest one.

    masks: list of (H, W) bool; depths: per mask a scalar m, an (H, W) depth map (NaN where
    unknown -> the mask's mean depth) or a `LineDepth`. Returns new (H, W) bool masks, disjoint.

    image (H, W, 3) uint8: where the masks lie on their DLOs (corrected centrelines), a pixel
    of an overlap (a crossing) first goes to the claimant whose colour its neighbourhood shows
    (`owners_by_appearance`); the depths decide only where the colours do not (same-coloured
    DLOs). Depth from a calibrated geometry is a few mm off, about what one DLO lying on
    another lifts it: at a shallow crossing it gives long stretches to the DLO underneath."""
    if len(masks) != len(depths):
        raise ValueError("depths: must have one entry per mask")
    if not masks:
        return []
    M = np.stack([np.asarray(m, dtype=bool) for m in masks])
    count = _claims(M)
    if not np.any(count > 1):
        return [m.copy() for m in M]
    conflict = count > 1
    cv_, cu_ = nonzero_2d(conflict)
    Z = np.full((len(masks), len(cv_)), np.inf)
    for k, (m, dk) in enumerate(zip(M, depths, strict=True)):
        if isinstance(dk, LineDepth):  # queried at this mask's own contested pixels only
            own = m[cv_, cu_]
            z = dk.at(cv_[own], cu_[own])
            Z[k, own] = np.where(np.isnan(z), np.inf, z)  # a line with no points: last
            continue
        dk = np.asarray(dk, dtype=np.float64)
        if dk.ndim == 0:
            vals = np.full(len(cv_), float(dk))
        else:
            vals = dk[cv_, cu_]
            if np.any(~np.isfinite(vals)):
                fin = dk[m & np.isfinite(dk)]
                mean = float(fin.mean()) if fin.size else np.inf
                vals = np.where(np.isfinite(vals), vals, mean)
        Z[k] = np.where(m[cv_, cu_], vals, np.inf)
    owner = np.argmin(Z, axis=0)
    if image is not None:
        by_colour = owners_by_appearance(image, M, conflict, min_margin=min_margin)
        owner = np.where(by_colour[cv_, cu_] >= 0, by_colour[cv_, cu_], owner)
    out = []
    for k in range(len(masks)):
        mk = M[k].copy()
        mk[cv_, cu_] = owner == k
        out.append(mk)
    return out


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two bool masks (1.0 when both are empty)."""
    a = np.asarray(a, dtype=bool)
    b = np.asarray(b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"b: shape {b.shape} differs from a {a.shape}")
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else float(np.count_nonzero(a & b) / union)


_FAR = 1e9  # colour distance of a claimant that does not claim a pixel


def owners_by_appearance(
    image: np.ndarray, masks: np.ndarray, conflict: np.ndarray, *, min_margin: float = 12.0
) -> np.ndarray:
    """(H, W, 3) uint8 image, (N, H, W) bool masks, (H, W) bool pixels claimed by several ->
    (H, W) int: each such pixel's claimant whose own colour (the median over its unshared
    pixels near that overlap region) the pixel's neighbourhood (5x5 mean colour distance) is
    closest to, -1 where no claimant wins by min_margin (RGB units) or one shows too few
    pixels of its own."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[:2] != conflict.shape:
        raise ValueError("image: expected (H, W, 3) of the masks' size")
    out = np.full(conflict.shape, -1, np.int64)
    vv, uu = nonzero_2d(conflict)
    if len(vv) == 0:
        return out
    # the overlap regions' components, labelled in their bounding box only
    by, bx = int(vv.min()), int(uu.min())
    n_lab, lab_box, stats, _ = cv2.connectedComponentsWithStats(
        np.ascontiguousarray(conflict[by : vv.max() + 1, bx : uu.max() + 1], dtype=np.uint8), 8
    )
    H, W = conflict.shape
    lab = np.zeros(conflict.shape, np.int32)
    lab[by : vv.max() + 1, bx : uu.max() + 1] = lab_box
    stats[:, 0] += bx
    stats[:, 1] += by
    for c in range(1, n_lab):
        x, y, w, h, area = (int(v) for v in stats[c])
        # a neighbourhood of the region: the claimants' own colour near the crossing (shading
        # changes along a DLO)
        pad = max(w, h) // 2 + 12
        y0, y1, x0, x1 = max(y - pad, 0), min(y + h + pad, H), max(x - pad, 0), min(x + w + pad, W)
        reg = lab[y0:y1, x0:x1] == c
        sub = img[y0:y1, x0:x1].astype(np.float32)
        box = masks[:, y0:y1, x0:x1]
        single = _claims(box) == 1
        claim = [k for k in range(len(masks)) if box[k][reg].any()]
        dist = np.full((len(claim), *reg.shape), _FAR, np.float32)
        for i, k in enumerate(claim):
            own = sub[box[k] & single]
            if len(own) < max(10, area // 4):
                dist = None
                break
            e = sub - np.median(own, axis=0)
            d = np.sqrt(np.einsum("ijk,ijk->ij", e, e))  # = np.linalg.norm, ~3x faster
            dist[i] = np.where(box[k], cv2.blur(d, (5, 5)), _FAR)
        if dist is None:
            continue
        if len(claim) == 2:  # (most crossings) the two distances ordered without a sort
            lo, hi = np.minimum(dist[0], dist[1]), np.maximum(dist[0], dist[1])
            best = (dist[1] < dist[0]).astype(np.intp)  # np.argmin's first on a tie
        else:
            srt = np.sort(dist, axis=0)
            lo, hi, best = srt[0], srt[1], np.argmin(dist, axis=0)
        win = reg & (hi < _FAR) & (hi - lo >= min_margin)
        out[y0:y1, x0:x1][win] = np.asarray(claim)[best[win]]
    return out
