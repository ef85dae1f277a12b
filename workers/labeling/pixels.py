"""A mask that follows the photo's pixels along a corrected line (issue 39).

A tube of the corrector's widths about a corrected centreline misses a strip ~1 px wide along
both edges wherever the silhouette is wider than the tube, claims ground where it is narrower
or a little off, and loses what the corrector's line cut short (a loop's crossing with
itself). `follow_colours` re-decides the pixels about the line from the photo, as GrabCut
follows the pixels, in ~10 ms: one colour for the DLO (samples across its core, within a
fifth of its width of the centreline) and one for the ground beside it (a ring 0.5 to 1.5
widths beyond each edge, less what falls in the tube); each pixel within `BAND_OUT_WIDTHS`
widths beyond the edge, the tube included, is placed on the line between the two colours
(alpha: 0 the ground's, 1 the DLO's) and is the DLO's where alpha > `ALPHA` (lowered, to
`MIN_ALPHA` at most, where that would leave the mask fewer such pixels than the tube: a dim
limb inside the silhouette). A pixel whose colour lies off that line (another DLO, a
highlight: further from it than `OFF_LINE` of the two colours' distance) keeps the tube's
decision, so the crossings stay for `crossings.visible_masks` to decide.

It is used only where the two colours separate well: at least `MIN_CONTRAST` apart, and the
photo just outside the tube's edge (`RIM_AT`) mostly the ground's colour (mean alpha under
`MAX_RIM_ALPHA`). The renders (workers.synth scenes and crops, GNN_DMLO), whose DLOs are
shaded dark at the rim and anti-aliased into the ground, mostly fail that test and keep the
tube: following their colours cost them 0.03-0.07 IoU (docs/MASKS.md). Shapes: (H, W, 3)
uint8 image, (H, W) bool masks, (K, 2) px lines.
"""

from __future__ import annotations

import cv2
import numpy as np

from models.polylines import polyline_tangents, resample_by_spacing
from workers.labeling.masks import nonzero_2d

__all__ = ["colour_models", "follow_colours"]

ALPHA = 0.4  # a pixel is the DLO's above this share of the way from background to DLO colour
BAND_OUT_WIDTHS = 2.0  # how far beyond the tube's edge a pixel may join, in widths
RIM_AT = (0.3, 0.7)  # where the rim is sampled, px beyond the tube's edge
OFF_LINE = 0.1  # off the background-DLO colour line by more: keeps the tube's decision
MIN_CONTRAST = 150.0  # least RGB distance between the two colours to follow them
MAX_RIM_ALPHA = 0.25  # most mean alpha of the pixels just outside the tube to follow them
MIN_ALPHA = 0.25  # least threshold the tube's floor may lower ALPHA to (`_tube_floor_alpha`)
_MIN_PX = 10  # least samples to estimate a colour


def _sampled(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 image, (..., 2) px points -> (..., 3) bilinear colours (border kept)."""
    p = np.asarray(pts, np.float32).reshape(1, -1, 2)
    out = cv2.remap(img, p[..., 0], p[..., 1], cv2.INTER_LINEAR, None, cv2.BORDER_REPLICATE)
    return out.reshape(*pts.shape[:-1], 3)


def _across(P: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Points across a centreline (K, 2) px at offsets off (K, T) px along its normal ->
    (K, T, 2) px."""
    tg = polyline_tangents(P)
    nrm = np.stack([tg[:, 1], -tg[:, 0]], 1)
    return P[:, None, :] + off[..., None] * nrm[:, None, :]


def _off_tube(tube: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(H, W) bool tube, (N, 2) px points -> (N,) bool: in the image and outside the tube."""
    H, W = tube.shape
    ij = np.rint(pts).astype(np.int64)
    on = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
    on[on] = ~tube[ij[on, 1], ij[on, 0]]
    return on


def colour_models(
    image: np.ndarray, tube: np.ndarray, P: np.ndarray, w: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The DLO's colour and the ground's beside it (3,) each, mean RGB, and the colours just
    outside its edges (N, 3): samples across the core (within a fifth of the width of the
    centreline P (K, 2) px, ~1 px spacing, widths w (K,)), across a ring 0.5 to 1.5 widths
    beyond each edge, and 0.3 / 0.7 px beyond each edge, less the outer samples that fall in
    the tube (H, W) bool (a loop's other pass); None where any has under _MIN_PX."""
    img = np.asarray(image, np.float32)
    fg = _sampled(img, _across(P, np.outer(w, np.linspace(-0.2, 0.2, 3)))).reshape(-1, 3)
    ring = np.array([1.0, 1.5, 2.0])
    out = _across(P, np.outer(w, np.concatenate([-ring, ring]))).reshape(-1, 2)
    out = out[_off_tube(tube, out)]
    at = np.asarray(RIM_AT, float)
    edge = 0.5 * w[:, None] + at[None, :]
    rim = _across(P, np.concatenate([-edge, edge], 1)).reshape(-1, 2)
    rim = rim[_off_tube(tube, rim)]
    if len(fg) < _MIN_PX or len(out) < _MIN_PX or len(rim) < _MIN_PX:
        return None
    bg = _sampled(img, out).mean(0).astype(np.float64)
    return fg.mean(0).astype(np.float64), bg, _sampled(img, rim).astype(np.float64)


def _tube_floor_alpha(alpha: np.ndarray, on_line: np.ndarray, in_tube: np.ndarray) -> float:
    """The threshold on alpha for the search zone's pixels: `ALPHA`, or lower (to `MIN_ALPHA`
    at least) where `ALPHA` would leave fewer pixels of the two colours than the tube holds.
    The tube's width is the corrector's measure of the silhouette, so it is a floor: a dim or
    shaded limb (mBEST's darker rods) sits below `ALPHA` but inside the silhouette. alpha,
    on_line, in_tube: (N,) per zone pixel (its alpha, whether its colour is on the line
    between the two, whether the tube holds it)."""
    need = int(in_tube.sum()) - int((~on_line & in_tube).sum())
    a = alpha[on_line]
    if need <= 0 or need > len(a) or int((a > ALPHA).sum()) >= need:
        return ALPHA
    kth = np.partition(a, len(a) - need)[len(a) - need]
    return max(float(kth) - 1e-6, MIN_ALPHA)


def follow_colours(
    image: np.ndarray, tube: np.ndarray, uv: np.ndarray, width: np.ndarray | float
) -> tuple[np.ndarray, dict]:
    """(H, W, 3) uint8 image, (H, W) bool tube mask drawn about the centreline uv (K, 2) px at
    width (K,) or scalar px -> (mask (H, W) bool whose outline follows the photo's colours,
    info {contrast: RGB distance of the DLO's and the ground's colours, rim_alpha: mean alpha
    just outside the tube, alpha: the threshold used (`_tube_floor_alpha`), followed: whether the
    colours were used}). Where they do not
    separate well the tube is returned unchanged (followed false)."""
    tube = np.asarray(tube, bool)
    P = np.asarray(uv, float).reshape(-1, 2)
    w = np.broadcast_to(np.asarray(width, float), (len(P),)).astype(float)
    info: dict = {"followed": False}
    if len(P) < 2 or not tube.any():
        return tube, info
    P, w = resample_by_spacing(P, 1.0, values=w)
    if len(P) < 2:
        return tube, info
    models = colour_models(image, tube, P, w)
    if models is None:
        return tube, info
    fg, bg, rim = models
    axis = fg - bg
    n2 = max(float(axis @ axis), 1.0)
    info["contrast"] = round(float(np.sqrt(n2)), 1)
    info["rim_alpha"] = round(float(((rim - bg) @ axis).mean() / n2), 3)
    if info["contrast"] < MIN_CONTRAST or info["rim_alpha"] >= MAX_RIM_ALPHA:
        return tube, info
    H, W = tube.shape
    # one width for the band (the widest, plus the reach): a search zone, drawn fast
    reach = max(BAND_OUT_WIDTHS * float(np.median(w)), 3.0)
    sparse = np.vstack([P[:: max(int(reach / 3), 1)], P[-1:]])  # ~reach/3 apart: the same
    r = 0.5 * float(w.max()) + reach
    x0, y0 = (max(int(np.floor(P[:, j].min() - r)) - 1, 0) for j in (0, 1))
    x1 = min(int(np.ceil(P[:, 0].max() + r)) + 2, W)
    y1 = min(int(np.ceil(P[:, 1].max() + r)) + 2, H)
    if x1 <= x0 or y1 <= y0:
        return tube, info
    zone = np.zeros((y1 - y0, x1 - x0), np.uint8)  # a search zone: cv2's thick line will do
    pts = np.rint((sparse - [x0, y0]) * 16).astype(np.int32)[None]
    cv2.polylines(zone, pts, False, 1, thickness=int(np.ceil(2.0 * r)), shift=4)
    vv, uu = nonzero_2d(zone)
    vv, uu = vv + y0, uu + x0
    rel = image[vv, uu].astype(np.float32) - bg.astype(np.float32)
    proj = rel @ axis.astype(np.float32)  # alpha * n2
    # on the line between the two colours: |rel|^2 - alpha^2 n2 <= OFF_LINE^2 n2
    on_line = (rel * rel).sum(1) * n2 - proj * proj <= (OFF_LINE * n2) ** 2
    out = tube.copy()
    t = _tube_floor_alpha(proj / n2, on_line, tube[vv, uu])
    info["alpha"] = round(t, 3)
    out[vv, uu] = np.where(on_line, proj > t * n2, tube[vv, uu])
    info["followed"] = True
    return out, info
