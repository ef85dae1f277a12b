"""CNN-based centreline correction of projected / clicked DLO keypoints (DLO-WSL sec. 2.4).

`CnnCorrector(net)(image, centreline_px, width_px) -> (centreline_px, width_px, confidence)`
(`.correct_many(image, lines)`: every line of one image at once, one batch of crops per pass):
densify the (spline) centreline, cut tangent-aligned crops around every sample point (the DLO runs
vertically in the crop), let the column network predict where the centreline crosses the centre
row, move every point along its normal by that offset (low-confidence / inconsistent points keep
their position), iterate, smooth + resample, and extend both ends while the network stays confident.
Lines corrected together keep to their own DLOs: a detection one line takes from a neighbour of
another colour moves to its crop's best column off that neighbour (`_contested`).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import threading
import warnings
import weakref
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree

from models.corrector import (
    DEFAULT_WEIGHTS,
    ColumnCorrector,
    CorrectorConfig,
    Int8Encoder,
    decode_columns,
    fold_batchnorm,
    int8_engine,
    load_corrector,
)
from workers.hardware import corrector_precision, cpu_has_native_bf16

__all__ = [
    "CnnCorrector",
    "extract_crops",
    "snap_to_edges",
    "silhouette",
    "load_default_corrector",
    "correct_clicks",
    "resample_polyline",
    "smooth_resample",
    "polyline_tangents",
]


# ----------------------------------------------------------------------------- geometry helpers


def resample_polyline(
    uv_px: np.ndarray, step_px: float, *, values: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """(M, 2) px polyline -> (K, 2) px points every `step_px` of arc (ends kept), + values (K,)."""
    uv = np.asarray(uv_px, float)
    seg = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    uv = uv[keep]
    vals = None if values is None else np.asarray(values, float)[keep]
    if len(uv) < 2:
        return uv.copy(), vals
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))])
    n = max(int(np.ceil(s[-1] / max(step_px, 1e-3))), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    out = np.stack([np.interp(t, s, uv[:, 0]), np.interp(t, s, uv[:, 1])], axis=1)
    out_v = None if vals is None else np.interp(t, s, vals)
    return out, out_v


def polyline_tangents(uv_px: np.ndarray) -> np.ndarray:
    """(K, 2) px polyline -> (K, 2) unit tangents (central differences)."""
    uv = np.asarray(uv_px, float)
    if len(uv) < 2:
        return np.tile([[0.0, 1.0]], (len(uv), 1))
    d = np.gradient(uv, axis=0)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.maximum(n, 1e-9)


def smooth_resample(
    uv_px: np.ndarray,
    width_px: np.ndarray,
    *,
    step_px: float = 1.0,
    sigma_px: float = 3.0,
    conf: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Smooth a (K, 2) px polyline by arc-length gaussian filtering (ends pinned), resample at
    `step_px`; widths (K,) and optional confidences (K,) are interpolated alongside."""
    uv, w = resample_polyline(uv_px, step_px, values=width_px)
    c = None
    if conf is not None:
        _, c = resample_polyline(uv_px, step_px, values=conf)
    if len(uv) >= 5 and sigma_px > 0:
        sig = sigma_px / step_px
        r = int(np.ceil(3 * sig))
        k = np.exp(-0.5 * (np.arange(-r, r + 1) / sig) ** 2)
        k /= k.sum()
        # reflect-odd padding keeps the end points and end tangents (no shrinking at the ends)
        pad_l = 2 * uv[0] - uv[1 : r + 1][::-1]
        pad_r = 2 * uv[-1] - uv[-r - 1 : -1][::-1]
        if len(uv) > r + 1:
            ext = np.concatenate([pad_l, uv, pad_r])
            uv = np.stack([np.convolve(ext[:, i], k, mode="valid") for i in range(2)], axis=1)
    return uv, w, c


def _smooth3(line: tuple[np.ndarray, np.ndarray, np.ndarray]):
    """`smooth_resample` of a (centreline, width, confidence) line at 1 px, sigma 1 px."""
    return smooth_resample(line[0], line[1], step_px=1.0, sigma_px=1.0, conf=line[2])


def _wide_tangents(uv: np.ndarray, r: int) -> np.ndarray:
    """(K, 2) polyline -> (K, 2) unit tangents from points +-r samples away (clamped at ends)."""
    k = len(uv)
    if k < 2:
        return np.tile([[0.0, 1.0]], (k, 1))
    i = np.arange(k)
    d = uv[np.minimum(i + r, k - 1)] - uv[np.maximum(i - r, 0)]
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def _sample_colours(blurred: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(H, W, 3) 3x3-box-blurred image (see `_blurred`), (N, 2) px -> (N, 3) float colours
    (bilinear)."""
    p = np.asarray(pts, np.float32).reshape(-1, 2)
    return cv2.remap(
        blurred,
        p[:, 0][None],
        p[:, 1][None],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT101,
    )[0].astype(float)


def _blurred(image: np.ndarray) -> np.ndarray:
    """float32 3x3 box mean of an image, for colour sampling."""
    return cv2.blur(image, (3, 3)).astype(np.float32)


def _local_median(x: np.ndarray, ok: np.ndarray, r: int) -> np.ndarray:
    """(N,) median of the `ok` values of x within +-r samples of each sample (0 where none)."""
    pad = np.pad(np.where(ok, x, np.nan), r, constant_values=np.nan)
    # each window sorted (NaNs last), the median of its n finite values picked by index: what
    # np.nanmedian gives, ~3.7x faster on these short windows (0.12 vs 0.45 ms, 250 samples)
    win = np.sort(np.lib.stride_tricks.sliding_window_view(pad, 2 * r + 1), axis=1)
    n = np.isfinite(win).sum(axis=1)
    rows = np.flatnonzero(n > 0)
    lo = win[rows, (n[rows] - 1) // 2]
    hi = win[rows, n[rows] // 2]
    out = np.zeros(len(x))
    out[rows] = np.where(n[rows] % 2 == 1, hi, (lo + hi) / 2)
    return out


def _contested(
    samples,
    offs: list[np.ndarray],
    confs: list[np.ndarray],
    blurred: np.ndarray,
    *,
    min_confidence: float,
    dist_factor: float = 0.5,
    min_cos: float = 0.85,
    colour_margin: float = 12.0,
) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """One pass's detections on the lines of one image -> per line, the samples that took a
    neighbour's DLO, and where that neighbour lies there.

    samples: per line `CnnCorrector._samples`; offs / confs: per line the net's (S,) offsets
    and confidences. A sample is contested where its detection lies within dist_factor x the
    thinner width across another line's confident detection, the two running the same way
    (|cos| >= min_cos: a crossing at a steeper angle shares pixels legitimately). Its line
    loses it where the colour there (`blurred`, 3x3 mean) is farther from the line's own
    colour (the median at its uncontested confident detections) than from the neighbour's, by
    more than colour_margin (RGB distance). Lines of one colour never lose: which of them owns
    the band, no colour tells.

    Returns (lost, taken): per line (S,) bool, and ((S, 2) px the neighbour's detection, (S,)
    its width), NaN / 0 where not lost."""
    n_l = len(samples)
    det, tan, wid, good = [], [], [], []
    for (dense, wd, tg, si, _), o, c in zip(samples, offs, confs, strict=True):
        t = tg[si]
        det.append(dense[si] + o[:, None] * np.stack([t[:, 1], -t[:, 0]], 1))
        tan.append(t)
        wid.append(wd[si])
        good.append(c >= min_confidence)
    trees = [cKDTree(d[g]) if g.any() else None for d, g in zip(det, good, strict=True)]
    close: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    any_close = [np.zeros(len(d), bool) for d in det]
    for i in range(n_l):
        for j in range(n_l):
            if i == j or trees[j] is None:
                continue
            reach = 2.0 * float(np.max(wid[i]))
            dist, idx = trees[j].query(det[i], distance_upper_bound=reach)
            hit = np.isfinite(dist)
            if not hit.any():
                continue
            k = np.flatnonzero(good[j])[np.where(hit, idx, 0)]
            # the distance across j's line (its samples lie a few px apart along it)
            dv = det[i] - det[j][k]
            across = np.abs(dv[:, 0] * tan[j][k, 1] - dv[:, 1] * tan[j][k, 0])
            cl = hit & (across < dist_factor * np.minimum(wid[i], wid[j][k]))
            cl &= np.abs((tan[i] * tan[j][k]).sum(1)) >= min_cos
            if cl.any():
                close[i, j] = (cl, k)
                any_close[i] |= cl
    lost = [np.zeros(len(d), bool) for d in det]
    taken = [(np.full_like(d, np.nan), np.zeros(len(d))) for d in det]
    if not close:
        return lost, taken
    cols = [_sample_colours(blurred, d) for d in det]
    own = [
        np.median(c[g & ~a], axis=0) if (g & ~a).sum() >= 3 else None
        for c, g, a in zip(cols, good, any_close, strict=True)
    ]
    for (i, j), (cl, k) in close.items():
        if own[i] is None or own[j] is None:
            continue
        d_own = np.linalg.norm(cols[i] - own[i], axis=1)
        d_other = np.linalg.norm(cols[i] - own[j], axis=1)
        lose = cl & (d_own > d_other + colour_margin) & ~lost[i]
        lost[i] |= lose
        taken[i][0][lose] = det[j][k[lose]]
        taken[i][1][lose] = wid[j][k[lose]]
    return lost, taken


def _bridge_gaps(uv: np.ndarray, si: np.ndarray, ok: np.ndarray, max_len_px: float) -> np.ndarray:
    """Short runs of rejected samples between accepted ones -> a cubic Hermite bridge from the
    corrected point and tangent before the run to those after it.

    uv: (K, 2) corrected 1 px polyline; si: (S,) its sample indices; ok: (S,) accepted samples.
    Interpolated offsets keep whatever bump the input line had there, and the next pass's crops,
    rotated by that bump's tangent, see the DLO askew and fail again: the bridge follows the
    DLO's own direction on both sides. Runs whose ends lie over max_len_px apart, or turning by
    more than 60 degrees, are left as they are."""
    acc = np.flatnonzero(ok)
    if len(acc) < 2 or len(uv) < 8:
        return uv
    out = uv.copy()
    cos60 = 0.5
    r = max(int(round(0.25 * max_len_px)), 3)  # tangents from the accepted side only
    for i0, i1 in zip(acc[:-1], acc[1:], strict=True):
        if i1 - i0 < 2:
            continue
        a, b = int(si[i0]), int(si[i1])
        pa, pb = uv[a], uv[b]
        chord = pb - pa
        c = float(np.linalg.norm(chord))
        if b - a < 3 or c > max_len_px or c < 1e-6:
            continue
        ta, tb = pa - uv[max(a - r, 0)], uv[min(b + r, len(uv) - 1)] - pb
        if min(np.linalg.norm(ta), np.linalg.norm(tb)) < 2.0:
            continue
        ta, tb = ta / np.linalg.norm(ta), tb / np.linalg.norm(tb)
        ch = chord / c
        if min(float(ta @ ch), float(tb @ ch), float(ta @ tb)) < cos60:
            continue
        s = np.linspace(0.0, 1.0, b - a + 1)[:, None]
        h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        out[a : b + 1] = h00 * pa + h10 * c * ta + h01 * pb + h11 * c * tb
    return out


# widths over which the silhouette centring fades in: (9, 14) px while the edges had to step
# in opposite directions; since they need not (and cast shadows are told apart), (7, 12) on the
# selection seeds 72000-72004 / 73000-73009: polished 0.9570 -> 0.9601 ((6, 10): 0.9598)
SNAP_FADE_PX = (7.0, 12.0)


def snap_to_edges(
    image_f32: np.ndarray, uv: np.ndarray, w: np.ndarray, **options: Any
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel silhouette centring (`silhouette`) -> (moved uv (K, 2), (K,) bool: moved)."""
    out, moved, _ = silhouette(image_f32, uv, w, **options)
    return out, moved


def silhouette(
    image_f32: np.ndarray,
    uv: np.ndarray,
    w: np.ndarray,
    *,
    step_px: float = 1.0,
    search: float = 0.2,
    width_tol: float = 0.12,
    shift_tol: float = 0.1,
    min_grad: float = 4.0,
    smooth_factor: float = 0.25,
    dt: float = 0.25,
    fade_in_px: tuple[float, float] = SNAP_FADE_PX,
    max_spread: float = 0.06,
    outer_fraction: float = 0.15,
    shadow_chroma_tol: float = 0.04,
    shadow_probe_px: float = 1.25,
    limb_chroma_tol: float = 0.04,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Sub-pixel silhouette centring of a dense (~1 px) centreline already within ~0.1 width of
    the DLO: across the DLO at every step_px, the colour-gradient peaks within search * w of
    -w/2 and +w/2 are its two edges (on each side the strongest peak or the outermost one of
    at least outer_fraction x the strongest, the pair whose separation is nearest w: a dim limb
    beside a highlight is often the stronger step, inside the DLO, and a cast shadow adds an
    outer one beyond it; outer_fraction 0: the strongest. A pale DLO's shaded limb on a dark
    table steps down to it by a fifth of its highlight's step or less: 0.3 missed it and left
    seed 74008's mask ~1 px towards the lit side, 0.876 mean IoU polished, 0.895 at 0.15);
    a peak is no edge of the DLO where it is a cast shadow's (`_shadow_edges`: the colour just
    inside it is the colour just outside it, darker, and the DLO's own colour is another; a
    shadow_chroma_tol of 0 turns this off);
    where both are found, with a separation within width_tol of w and a midpoint within
    shift_tol * w (+0.5 px), the point moves to the midpoint (robust local
    median, smoothed over smooth_factor * w; elsewhere it stays). The network sees every DLO 6
    crop px wide, so past ~12 px one crop px is 2 image px or more, and it follows the shading
    (an off-centre highlight, a dark limb) by up to ~2 px; the silhouette does not move with the
    lighting. The two edges' colour steps need not be opposite: a lit side brighter than the
    table and a shaded limb darker than it step the same way (requiring opposite steps, as
    before 2026-12-17, left such DLOs to the network: selection seeds 72000-72004 / 73000-73009
    polished 0.9511 -> 0.9570 mean together with the shadow rule, 0.9564 without it).
    Thin DLOs, whose two blurred edges and dark limbs bias the gradient peaks, keep the
    network's position: the move fades in over widths fade_in_px.

    Also measures the DLO's width: the median ratio of the two edges' separation to w over
    the accepted points, clipped to [0.85, 1.15] and faded in like the move (the width
    factor; NaN where it was not measured: fewer than max(5, 30 %) of the points accepted,
    their ratios spread wider than max_spread (interquartile range), or a DLO thinner than
    the fade-in).

    image_f32: (H, W, 3) float32, lightly blurred. Returns (moved uv (K, 2), (K,) bool: moved,
    width factor)."""
    K = len(uv)
    moved = np.zeros(K, bool)
    if K < 5 or float(np.max(w)) <= fade_in_px[0]:
        return uv, moved, float("nan")
    tg = _wide_tangents(uv, 3)
    nrm = np.stack([tg[:, 1], -tg[:, 0]], 1)
    si = np.unique(np.round(np.linspace(0, K - 1, max(int((K - 1) / step_px), 1) + 1)).astype(int))
    ww = np.asarray(w, float)[si]
    wm = float(np.median(ww))
    half = 0.5 * wm + max(search * wm, 1.5) + 2 * dt
    ts = np.arange(-half, half + 1e-9, dt)
    along = np.array([-1.5, 0.0, 1.5])  # profiles averaged over 3 px along the DLO
    p, n, t = uv[si], nrm[si], tg[si]
    N, L = len(si), len(ts)
    X = p[:, None, None, 0] + along[None, :, None] * t[:, None, None, 0] + ts * n[:, None, None, 0]
    Y = p[:, None, None, 1] + along[None, :, None] * t[:, None, None, 1] + ts * n[:, None, None, 1]
    three = cv2.remap(
        image_f32,
        X.reshape(N * 3, L).astype(np.float32),
        Y.reshape(N * 3, L).astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    ).reshape(N, 3, L, -1)
    prof = (three[:, 0] + three[:, 1] + three[:, 2]) / np.float32(3)
    grad = np.zeros_like(prof)
    grad[:, 1:-1] = (prof[:, 2:] - prof[:, :-2]) / (2 * dt)
    gmag = np.sqrt(np.einsum("nlc,nlc->nl", grad, grad))
    r = np.maximum(search * ww, 1.5)[:, None]
    rows = np.arange(N)
    # the DLO's own colour: the mean of its central 60 % (`_step_colours`)
    core = prof[:, np.abs(ts) <= max(0.3 * wm, ts[1] - ts[0])].mean(1)

    def _refine(g: np.ndarray, j: np.ndarray):
        """Sub-pixel position and magnitude of the peaks at columns j."""
        g0, g1, g2 = g[rows, j - 1], g[rows, j], g[rows, j + 1]
        den = g0 - 2 * g1 + g2
        sub = np.where(
            (den < 0) & (g0 >= 0) & (g2 >= 0), 0.5 * (g0 - g2) / np.minimum(den, -1e-9), 0
        )
        return ts[j] + np.clip(sub, -0.5, 0.5) * dt, g1

    probe = int(round(shadow_probe_px / dt))

    def _peaks(centre: np.ndarray, side: int):
        """The strongest and the outermost gradient peak near `centre` (one per sample) that
        are not a cast shadow's edge nor a shaded limb's inside the DLO (side: -1 left, +1
        right of the centreline), and (N,) bool: the side shows only a limb's peaks."""
        g = np.where(np.abs(ts[None, :] - centre[:, None]) <= r, gmag, -1.0)
        j = np.clip(np.argmax(g, 1), 1, L - 2)
        loc = np.zeros_like(g, bool)
        loc[:, 1:-1] = (g[:, 1:-1] >= g[:, :-2]) & (g[:, 1:-1] >= g[:, 2:])
        loc &= g >= outer_fraction * g[rows, j][:, None]
        at = loc.copy()
        at[rows, j] = True
        drop = np.zeros_like(loc)
        limb = np.zeros_like(loc)
        if shadow_chroma_tol > 0 or limb_chroma_tol > 0:
            steps = _step_colours(prof, side, core, at, probe)
            if shadow_chroma_tol > 0:
                drop |= _shadow_edges(steps, at.shape, tol=shadow_chroma_tol)
            if limb_chroma_tol > 0:
                limb = _limb_steps(steps, at.shape, tol=limb_chroma_tol)
                drop |= limb
        loc &= ~drop
        # a dropped peak that is the strongest gives way to the strongest other peak
        alt = np.clip(np.argmax(np.where(loc, g, -1.0), 1), 1, L - 2)
        j = np.where(drop[rows, j] & loc.any(1), alt, j)
        only_limb = ~loc.any(1) & limb[rows, j]
        j_out = j
        if outer_fraction > 0:  # the outermost local maximum of >= outer_fraction x the peak
            outward = np.where(loc, side * ts[None, :], -np.inf)
            j_out = np.where(loc.any(1), np.clip(np.argmax(outward, 1), 1, L - 2), j)
        return _refine(g, j), _refine(g, j_out), only_limb

    # each side's edge: its strongest or its outermost peak, the pair whose separation is
    # nearest the expected width (a dim limb inside the silhouette makes the strongest pair
    # too narrow, a cast shadow beside it the outermost pair too wide)
    *left, limb_l = _peaks(-0.5 * ww, -1)
    *right, limb_r = _peaks(0.5 * ww, 1)
    pairs = [(lp, rp) for lp in left for rp in right]  # the strongest pair first: ties
    pick = np.argmin(np.stack([np.abs(rp[0] - lp[0] - ww) for lp, rp in pairs]), 0)

    def _chosen(side: int, item: int) -> np.ndarray:
        return np.stack([pair[side][item] for pair in pairs])[pick, rows]

    (tl, gl), (tr, gr) = ([_chosen(sd, i) for i in range(2)] for sd in (0, 1))
    # a side that shows only a shaded limb's step (its edge fades into a shadow or a dark
    # table unseen): the edge of the other side and the expected width place the DLO
    one_sided = limb_l ^ limb_r
    tl = np.where(one_sided & limb_l, tr - ww, tl)
    tr = np.where(one_sided & limb_r, tl + ww, tr)
    gl = np.where(one_sided & limb_l, gr, gl)
    gr = np.where(one_sided & limb_r, gl, gr)
    mid, sep = 0.5 * (tl + tr), tr - tl
    ok = (gl >= min_grad) & (gr >= min_grad)
    ok &= (np.abs(sep - ww) <= width_tol * ww + 1.0) & (np.abs(mid) <= shift_tol * ww + 0.5)
    if ok.sum() < 3:
        return uv, moved, float("nan")
    # robust local median of the accepted midpoints (+-3 samples); outliers are dropped
    ok &= np.abs(mid - _local_median(mid, ok, 3)) <= 0.1 * ww + 0.5
    if ok.sum() < 3:
        return uv, moved, float("nan")
    fade = float(np.clip((wm - fade_in_px[0]) / max(fade_in_px[1] - fade_in_px[0], 1e-9), 0, 1))
    width_factor = float("nan")
    two = ok & ~one_sided  # one-sided pairs have the expected width by construction
    if two.sum() >= max(5, 0.3 * N) and fade > 0:
        q25, q50, q75 = np.percentile(sep[two] / ww[two], [25, 50, 75])
        # one DLO has one width: a spread of ratios means some accepted pairs are other
        # edges (shading inside a pale DLO, a neighbour), and their median means nothing
        if q75 - q25 <= max_spread:
            width_factor = 1.0 + fade * (float(np.clip(q50, 0.85, 1.15)) - 1.0)
    arc = np.arange(K, dtype=float)
    off = np.interp(arc, si[ok].astype(float), mid[ok])
    gain = np.clip((ww - fade_in_px[0]) / max(fade_in_px[1] - fade_in_px[0], 1e-9), 0.0, 1.0)
    okd = np.interp(arc, si.astype(float), ok.astype(float))
    gd = np.interp(arc, si.astype(float), gain)
    sig = max(smooth_factor * wm, 2.0)
    rad = int(np.ceil(2.5 * sig))
    k = np.exp(-0.5 * (np.arange(-rad, rad + 1) / sig) ** 2)
    k /= k.sum()
    num = np.convolve(np.pad(off * okd, rad, mode="edge"), k, "valid")
    den = np.convolve(np.pad(okd, rad, mode="edge"), k, "valid")
    # fades out over stretches without an edge pair (they keep the network's position)
    off = np.where(den > 0.2, num / np.maximum(den, 1e-9), 0.0) * np.clip(den / 0.5, 0.0, 1.0) * gd
    moved = (den > 0.2) & (gd > 0)
    return uv + off[:, None] * nrm, moved, width_factor


def _step_colours(
    prof: np.ndarray, side: int, core: np.ndarray, at: np.ndarray, probe: int
) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """The colours around the steps `at` (N, L) of the profiles `prof` (N, L, 3) across a DLO
    (side -1 / +1: the left / right edge's side, inwards towards the profile's centre), for
    `_shadow_edges` and `_limb_steps`: the steps' rows n and columns j, and per step
    (chromaticity rgb / sum, brightness sum) of the colour `probe` columns inside it, `probe`
    columns outside it, of the DLO's core (core (N, 3): its colour per profile) and of the
    profile's outer end on the step's side."""
    L = prof.shape[1]
    n, j = np.nonzero(at)
    picks = (
        prof[n, np.clip(j - side * probe, 0, L - 1)],
        prof[n, np.clip(j + side * probe, 0, L - 1)],
        core[n],
        prof[n, 0 if side < 0 else L - 1],
    )
    out = []
    for c in picks:
        total = c.sum(-1)
        out.append((c / np.maximum(total, 1e-6)[:, None], total))
    return n, j, out


def _shadow_edges(steps, shape: tuple[int, int], *, tol: float) -> np.ndarray:
    """(N, L) bool: the steps (`_step_colours` of the profile columns at which they lie) that
    are a cast shadow's edge, not the DLO's.

    A shadow darkens the table it falls on without changing its hue: a step is a shadow's edge
    where the colour `probe` columns inside it has the chromaticity (rgb / sum, L1 within tol)
    of the colour `probe` columns outside it, at 30-93 % of its brightness, and the DLO's own
    colour (the mean of its central 60 %) differs from both by at least 2 tol: a grey DLO on a
    grey table cannot be told from a shadow this way, and nothing is taken for one there."""
    n, j, ((c_in, s_in), (c_out, s_out), (c_dlo, _), _) = steps
    same_hue = np.abs(c_in - c_out).sum(-1) <= tol
    darker = (s_in >= 0.3 * s_out) & (s_in <= 0.93 * s_out) & (s_out >= 30.0)
    # the inside is not the DLO's own colour in shade (a dim limb keeps the DLO's hue)
    not_dlo = (np.abs(c_dlo - c_out).sum(-1) >= 2 * tol) & (np.abs(c_dlo - c_in).sum(-1) >= 2 * tol)
    out = np.zeros(shape, bool)
    out[n, j] = same_hue & darker & not_dlo
    return out


def _crossing(s: np.ndarray, d: np.ndarray, thr: float) -> float | None:
    """The first position s (sub-sample, linear) where the distances d (one per s) reach thr;
    None where they start at or above it, or never reach it."""
    above = np.flatnonzero(d >= thr)
    if len(above) == 0 or d[0] >= thr:
        return None
    i = int(above[0])
    f = (thr - d[i - 1]) / max(d[i] - d[i - 1], 1e-9)
    return float(s[i - 1] + f * (s[i] - s[i - 1]))


def _extension_px(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    """(start, end) px of arc that `CnnCorrector._extend` added to a line `before` (K, 2) to
    make `after` (points prepended and appended, the rest unchanged)."""
    if len(after) <= len(before):
        return 0.0, 0.0
    head = int(np.argmin(np.linalg.norm(after - before[0], axis=1)[: len(after) - len(before) + 1]))
    tail = head + len(before) - 1

    def _arc(p: np.ndarray) -> float:
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0

    return _arc(after[: head + 1]), _arc(after[tail:])


def _limb_steps(steps, shape: tuple[int, int], *, tol: float) -> np.ndarray:
    """(N, L) bool: the steps (`_step_colours` of the profile columns at which they lie) that
    lie inside the DLO, from its lit part down to its own shaded limb: the colour `probe`
    columns outside the step has the DLO's own chromaticity (the mean of its central 60 %;
    rgb / sum, L1 within tol), at 30-85 % of the brightness inside it, and the table beyond the
    DLO (the profile's outer end) differs from the DLO's hue by at least 3 tol (a DLO of the
    table's hue: nothing is taken for a limb). On a dark table or a shadow the limb's own edge
    is often no step at all."""
    n, j, ((c_in, s_in), (c_out, s_out), (c_dlo, _), (c_far, _)) = steps
    dlo_hue = np.abs(c_out - c_dlo).sum(-1) <= tol
    darker = (s_out >= 0.3 * s_in) & (s_out <= 0.85 * s_in) & (s_in >= 30.0)
    table_other = np.abs(c_far - c_dlo).sum(-1) >= 3 * tol
    out = np.zeros(shape, bool)
    out[n, j] = dlo_hue & darker & table_other
    return out


def _edge_image(image: np.ndarray) -> np.ndarray:
    """float32 lightly blurred image for `snap_to_edges` (sigma 0.7 px: noise, not the edges)."""
    return cv2.GaussianBlur(image.astype(np.float32), (0, 0), 0.7)


# ----------------------------------------------------------------------------- crops


def _pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    pyr = [image]
    for _ in range(levels):
        if min(pyr[-1].shape[:2]) < 8:
            break
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def extract_crops(
    image: np.ndarray,
    points_px: np.ndarray,
    tangents: np.ndarray,
    window_px: np.ndarray,
    *,
    crop_size: int = 48,
    rows: int | None = None,
    pyramid: list[np.ndarray] | None = None,
) -> np.ndarray:
    """Tangent-aligned crops: image (H, W, 3) uint8, points (N, 2) px, unit tangents (N, 2), window
    sides (N,) px -> (N, rows, crop_size, 3) uint8 (rows defaults to crop_size). Crop row axis =
    tangent, column axis = normal n = (t_y, -t_x); crop pixel (c, r) samples
    p + ((c - h) n + (r - hr) t) * window / crop_size
    with h = (crop_size - 1) / 2, hr = (rows - 1) / 2: the centre rows of the square crop. A
    pyramid level is used so the sampling step stays <= 1.5 px."""
    pts = np.asarray(points_px, float).reshape(-1, 2)
    tg = np.asarray(tangents, float).reshape(-1, 2)
    win = np.broadcast_to(np.asarray(window_px, float), (len(pts),))
    n_lev = int(np.ceil(np.log2(max(float(win.max(initial=1.0)) / crop_size / 1.5, 1.0)))) + 1
    pyr = pyramid if pyramid is not None else _pyramid(image, n_lev)
    n_rows = crop_size if rows is None else int(rows)
    out = np.empty((len(pts), n_rows, crop_size, 3), np.uint8)
    step = win / crop_size
    # each crop's pyramid level: the finest whose sampling step is <= 1.5 px (or the coarsest)
    lev = np.clip(np.ceil(np.log2(np.maximum(step / 1.5, 1.0)) - 1e-9), 0, len(pyr) - 1)
    # crop pixel (c, r) offsets from the centre in crop px, across (c) and along (r); float32
    # maps (~1e-4 px at 4000 px; remap interpolates in 1/32 px)
    f32 = np.float32
    dc = (np.arange(crop_size) - (crop_size - 1) / 2.0).astype(f32)[None, None, :]
    dr = (np.arange(n_rows) - (n_rows - 1) / 2.0).astype(f32)[None, :, None]
    per_call = max(1, 32000 // n_rows)  # cv2.remap takes maps of fewer than 32767 rows
    for level in np.unique(lev).astype(int):
        on = np.flatnonzero(lev == level)
        for idx in np.array_split(on, -(-len(on) // per_call)):
            # the crops of one level as one remap: sampling maps (n * rows, crop_size); the
            # tangent t scaled to one crop px, the normal n = (t_y, -t_x)
            tx, ty = (tg[idx] * (step[idx] / 2.0**level)[:, None]).astype(f32).T[:, :, None, None]
            px, py = (pts[idx] / 2.0**level).astype(f32).T[:, :, None, None]
            out[idx] = cv2.remap(
                pyr[level],
                (px + ty * dc + tx * dr).reshape(-1, crop_size),
                (py - tx * dc + ty * dr).reshape(-1, crop_size),
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REFLECT101,
            ).reshape(len(idx), n_rows, crop_size, 3)
    return out


def crops_to_tensor(crops: np.ndarray) -> torch.Tensor:
    """(N, R, S, 3) uint8 -> (N, 3, R, S) float32 (channels-last memory), normalised as
    `models.corrector.normalise_crops` does (per-crop per-channel mean, per-crop std), computed
    on the contiguous (N, R*S, 3) layout: 2.3x faster than the strided reductions."""
    t = torch.from_numpy(np.ascontiguousarray(crops)).float()
    n, r, c, _ = t.shape
    pix = t.view(n, r * c, 3)
    flat = t.view(n, r * c * 3)
    var = (flat - flat.mean(1, keepdim=True)).square_().sum(1) / max(flat.shape[1] - 1, 1)
    std = var.sqrt_().clamp_min_(4.0).view(n, 1, 1)
    return ((pix - pix.mean(1, keepdim=True)) / std).view(t.shape).permute(0, 3, 1, 2)


# ----------------------------------------------------------------------------- corrector


class _Frozen:
    """A frozen TorchScript module run by the plain interpreter: the profiling executor's
    first calls per batch shape cost 3-5x a call (161 ms at batch 64, against 48 ms with
    `optimized_execution(False)`), and it made later calls no faster."""

    def __init__(self, module: torch.jit.ScriptModule) -> None:
        self.module = module

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        with torch.jit.optimized_execution(False):
            return self.module(x)


class CnnCorrector:
    """Callable centreline corrector around a trained `ColumnCorrector` network."""

    def __init__(
        self,
        net: ColumnCorrector,
        *,
        manifest: dict[str, Any] | None = None,
        step_factor: float = 1.5,
        later_step_factor: float | None = 0.7,
        single_step_factor: float | None = 1.0,
        min_step_px: float = 2.0,
        iterations: int = 2,
        min_confidence: float = 0.35,
        max_offset_factor: float = 1.5,
        max_offset_px: float = 12.0,
        neighbour_tol_factor: float = 0.5,
        extend_max_px: float = 50.0,
        extend_max_factor: float = float("inf"),
        extend_min_confidence: float = 0.6,
        smooth_sigma_factor: float = 1.0,
        batch_size: int = 64,
        flip_tta: bool = False,
        colour_tol: float = 30.0,
        locate_ends: bool = True,
        end_contrast: float = 25.0,
        end_band: float = 0.25,
        edge_snap: bool = True,
        dtype: str = "auto",
        snap_width: bool = True,
        bridge_factor: float = 6.0,
        frozen: bool = True,
        exclusive: bool = True,
        window_max_px: float = 1024.0,
    ) -> None:
        """Wrap `net`; options are in units of the DLO width (factor) or px. dtype: the
        network encoder's precision, "float32", "bfloat16", "int8" or "auto"
        (`corrector_precision`; int8 needs the manifest's "int8" calibration).
        edge_snap: end with the silhouette centring (`silhouette`); snap_width: also take the
        width of DLOs wider than ~7 px from their silhouette (the given width comes from the
        calibrated geometry, whose depth can be off by a few %; a 5 % narrow mask of a 15 px
        DLO costs ~0.05 IoU). bridge_factor: runs of rejected samples whose accepted ends lie
        within max(bridge_factor x width, 40) px are bridged for the next pass
        (`_bridge_gaps`); 0 turns it off. frozen: run the network as a frozen TorchScript
        trace of itself (`_freeze`; same outputs). exclusive: where lines of one image are
        corrected together, a line's detections on a neighbour of another colour move to the
        crop's next best column away from it (`_exclusive`). single_step_factor: the sample
        spacing of a `single_pass()` (None: later_step_factor). end_band: the ends are also
        sought along lines this fraction of the width to either side of the axis
        (`_locate_ends`); 0: along the axis only. window_max_px: the largest crop window (px;
        the network's own cap where that is larger)."""
        if not 0.0 <= end_band < 0.5:
            raise ValueError(f"end_band: expected 0 <= end_band < 0.5, got {end_band}")
        self.manifest = dict(manifest or {})
        # Inference copy: BatchNorm folded into the convs, channels-last activations (1.5x on CPU).
        self.net = fold_batchnorm(net.eval()).to(memory_format=torch.channels_last)
        # bfloat16 / int8: the 2D encoder only (nearly all the compute); the row-pooled
        # features, the 1D decoder and the logits stay float32 (in full bfloat16 the rounded
        # logits move some ambiguous peaks: 0.03 crop px mean vs float32; encoder-only: 0.0014)
        self.precision = corrector_precision(
            dtype, int8_calibrated=isinstance(self.manifest.get("int8"), dict)
        )
        # the network's input dtype (int8: float32, quantised inside the encoder)
        self.dtype = torch.bfloat16 if self.precision == "bfloat16" else torch.float32
        if self.precision == "int8":  # (int8 modules do not pickle: `__getstate__`)
            self._float_enc = self.net.enc
            try:
                self.net.enc = Int8Encoder(self._float_enc, self.manifest["int8"])
                works = self._int8_agrees()
            except (RuntimeError, NotImplementedError):  # no int8 kernels here after all
                if dtype != "auto":
                    raise
                works = False
            if dtype == "auto" and not works:
                # a CPU whose int8 kernels fail or misbehave: the next precision auto takes
                self.precision = "bfloat16" if cpu_has_native_bf16() else "float32"
                self.dtype = getattr(torch, self.precision)
                self.net.enc = self._float_enc.to(self.dtype)
                del self._float_enc
        else:
            getattr(self.net, "enc", self.net).to(self.dtype)
        # The crop window is window_factor x the width, so that the DLO spans the same crop
        # columns whatever its width, as in training. Training capped it at 192 px (DLO-WSL's
        # window), reached only by DLOs wider than 24 px, which it hardly had. Capped so, a
        # wider DLO filled more of the crop than the network ever saw, and its corrected mask
        # came out worse than the spline's. The cap here is window_max_px instead (1024: DLOs
        # up to 128 px wide).
        self.config: CorrectorConfig = dataclasses.replace(
            net.config, window_max_px=max(float(net.config.window_max_px), float(window_max_px))
        )
        self.frozen = frozen
        self._run = self._freeze()
        self.model_name = str(self.manifest.get("model_name", "dlolab-column-corrector"))
        self.weights_sha256 = str(self.manifest.get("weights_sha256", ""))
        self.step_factor = step_factor
        # passes after the first start close to the DLO: their samples may be sparser
        self.later_step_factor = step_factor if later_step_factor is None else later_step_factor
        self.single_step_factor = (
            self.later_step_factor if single_step_factor is None else single_step_factor
        )
        # the ends' extension steps (`_extend`): step_factor x the width, a single pass's
        # later_step_factor
        self.extend_step_factor = step_factor
        self.min_step_px = min_step_px
        self.iterations = iterations
        self.min_confidence = min_confidence
        self.max_offset_factor = max_offset_factor
        self.max_offset_px = max_offset_px
        self.neighbour_tol_factor = neighbour_tol_factor
        self.extend_max_px = extend_max_px
        self.extend_max_factor = extend_max_factor
        self.extend_min_confidence = extend_min_confidence
        self.smooth_sigma_factor = smooth_sigma_factor
        self.batch_size = batch_size
        self.flip_tta = flip_tta
        self.colour_tol = colour_tol
        self.locate_ends = locate_ends
        # per thread (views are corrected in parallel threads): {key: (weakref(image), value)}
        self._local = threading.local()
        self.end_contrast = end_contrast
        self.edge_snap = edge_snap
        self.snap_width = snap_width
        self.bridge_factor = bridge_factor
        self.exclusive = exclusive
        # `_locate_ends` may trim the lines as given (off in a polish: `limited`)
        self.trim_ends = True
        self.end_band = end_band

    @torch.inference_mode()
    def _int8_agrees(self, tol_crop_px: float = 0.3) -> bool:
        """Whether the int8 encoder finds the centre columns of 8 plain bands (dark on light,
        3-8 px wide, across the crop) where the float32 one does, within tol_crop_px (the
        shipped network: within 0.04). A ~6 ms check that this CPU's int8 kernels work."""
        cfg = self.net.config
        j = np.arange(cfg.crop_size)
        centres = np.linspace(0.3, 0.7, 8) * (cfg.crop_size - 1)
        widths = np.array([3, 4, 5, 6, 7, 8, 5, 4])
        a = np.clip(widths[:, None] / 2 + 0.5 - np.abs(j[None, :] - centres[:, None]), 0, 1)
        crops = np.broadcast_to((200 - 150 * a)[:, None, :, None], (8, cfg.rows, cfg.crop_size, 3))
        x = crops_to_tensor(crops.astype(np.uint8)).contiguous(memory_format=torch.channels_last)
        cols_int8, conf = decode_columns(self.net(x))
        int8_enc, self.net.enc = self.net.enc, self._float_enc
        try:
            cols_float, _ = decode_columns(self.net(x))
        finally:
            self.net.enc = int8_enc
        return bool(((cols_int8 - cols_float).abs() < tol_crop_px).all() and (conf > 0.5).all())

    # -- network on a set of points ------------------------------------------------------
    @torch.inference_mode()
    def predict_offsets(
        self,
        image: np.ndarray,
        points_px: np.ndarray,
        tangents: np.ndarray,
        width_px: np.ndarray,
        *,
        pyramid: list[np.ndarray] | None = None,
        logits_out: list | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) px points, (N, 2) tangents, (N,) widths -> signed offsets (N,) px along the
        normal n = (t_y, -t_x) to the predicted centreline, confidences (N,) in [0, 1].
        logits_out: a list that receives the (N, S) float32 column logits."""
        if len(points_px) == 0:
            if logits_out is not None:
                logits_out.append(np.zeros((0, self.config.crop_size), np.float32))
            return np.zeros(0), np.zeros(0)
        cfg = self.config
        win = np.asarray(cfg.window_px(np.asarray(width_px, float)), float)
        crops = extract_crops(
            image, points_px, tangents, win, crop_size=cfg.crop_size, rows=cfg.rows, pyramid=pyramid
        )
        x_all = crops_to_tensor(crops)
        cols, confs = [], []
        for b in range(0, len(crops), self.batch_size):
            x = x_all[b : b + self.batch_size]
            k = len(x)
            # batches of a few fixed sizes (powers of two): oneDNN reuses its kernels for a
            # shape it has seen; a new batch size each call costs ~1.5x (zero crops pad it)
            size = min(1 << (k - 1).bit_length(), self.batch_size)
            if size > k:
                x = torch.cat([x, x.new_zeros((size - k, *x.shape[1:]))])
            x = x.to(self.dtype).contiguous(memory_format=torch.channels_last)
            if self.flip_tta:  # average with the mirrored crop (cancels left/right bias)
                lg = self._run(torch.cat([x, x.flip(-1)])).float()
                logits = 0.5 * (lg[:size] + lg[size:].flip(-1))
            else:
                logits = self._run(x).float()
            c, m = decode_columns(logits[:k])
            cols.append(c.numpy())
            confs.append(m.numpy())
            if logits_out is not None:
                logits_out.append(logits[:k].numpy())
        col = np.concatenate(cols)
        conf = np.concatenate(confs)
        if logits_out is not None:
            logits_out[:] = [np.concatenate(logits_out)]
        h = (cfg.crop_size - 1) / 2.0
        return (col - h) * win / cfg.crop_size, conf

    def _per_image(self, key: str, image: np.ndarray, make: Callable[[], Any], ok=None) -> Any:
        """`make()` for this image array, reused while the same array comes back (every DLO
        of one image, in this thread); `ok(value)` may reject a cached value."""
        cache = self._local.__dict__.setdefault("images", {})
        cached = cache.get(key)
        if cached is not None and cached[0]() is image and (ok is None or ok(cached[1])):
            return cached[1]
        value = make()
        try:
            cache[key] = (weakref.ref(image), value)
        except TypeError:  # not weak-referenceable (a view of a foreign buffer): no cache
            cache.pop(key, None)
        return value

    def _pyr(self, image: np.ndarray, width_px: np.ndarray) -> list[np.ndarray]:
        """The image pyramid the crops sample (enough levels for the widest window)."""
        wmax = float(self.config.window_px(float(np.max(width_px))))
        n_lev = int(np.ceil(np.log2(max(wmax / self.config.crop_size / 1.5, 1.0)))) + 1
        return self._per_image(
            "pyramid", image, lambda: _pyramid(image, n_lev), ok=lambda p: len(p) >= n_lev
        )

    def _blur(self, image: np.ndarray) -> np.ndarray:
        """`_blurred(image)`, per image."""
        return self._per_image("blur", image, lambda: _blurred(image))

    # -- one correction pass -------------------------------------------------------------
    def _samples(self, uv, w, step_factor):
        """A pass's sample points on one line: dense 1 px polyline, its tangents, the indices of
        the samples every ~step (step_factor x the median width)."""
        dense, wd = resample_polyline(uv, 1.0, values=w)
        tg = _wide_tangents(dense, 3)
        step = max(self.min_step_px, step_factor * float(np.median(wd)))
        n_s = max(int(round((len(dense) - 1) / step)), 1)
        si = np.unique(np.round(np.linspace(0, len(dense) - 1, n_s + 1)).astype(int))
        return dense, wd, tg, si, step

    def _exclusive(self, image, samples, offs, confs, logits):
        """Detections a line took from a neighbour of another colour (`_contested`) -> the
        crop's best column away from that neighbour's band; its confidence is the mass the net
        gave that column (in the softmax over all columns), 0 where it still lies on the band."""
        lost, taken = _contested(
            samples, offs, confs, self._blur(image), min_confidence=self.min_confidence
        )
        cfg = self.config
        h = (cfg.crop_size - 1) / 2.0
        columns = np.arange(cfg.crop_size)[None, :]
        offs, confs = list(offs), list(confs)
        for i, ((dense, wd, tg, si, _), lo, (p_nb, w_nb)) in enumerate(
            zip(samples, lost, taken, strict=True)
        ):
            if not lo.any():
                continue
            idx = np.flatnonzero(lo)
            scale = cfg.crop_size / np.asarray(cfg.window_px(wd[si][idx]), float)  # crop px / px
            t = tg[si][idx]
            nrm = np.stack([t[:, 1], -t[:, 0]], 1)
            c_nb = h + ((p_nb[idx] - dense[si][idx]) * nrm).sum(1) * scale
            half = 0.5 * w_nb[idx] * scale
            band = np.abs(columns - c_nb[:, None]) <= (half + scale)[:, None]
            lg = logits[i][idx]
            col, _ = decode_columns(torch.from_numpy(np.where(band, -1e4, lg).astype(np.float32)))
            col = col.numpy()
            p = torch.softmax(torch.from_numpy(lg.astype(np.float32)), -1).numpy()
            mass = (p * ((np.abs(columns - col[:, None]) <= 3) & ~band)).sum(1)
            o, c = offs[i].copy(), confs[i].copy()
            o[idx] = (col - h) / scale
            c[idx] = np.where(np.abs(col - c_nb) > half, mass, 0.0)
            offs[i], confs[i] = o, c
        return offs, confs

    def _apply(self, samples, off, conf):
        """The net's offsets at a line's samples -> filtered offsets interpolated and lightly
        smoothed along the arc, dense points moved along their normals."""
        dense, wd, tg, si, step = samples
        ww = wd[si]
        lim = np.minimum(self.max_offset_factor * ww, self.max_offset_px)
        ok = (conf >= self.min_confidence) & (np.abs(off) <= lim)
        # consistency with neighbours: robust local median of accepted offsets
        if ok.sum() >= 3:
            med = _local_median(off, ok, 3)
            tol = np.maximum(self.neighbour_tol_factor * ww, 1.5)
            ok &= np.abs(off - med) <= tol
        arc = np.arange(len(dense), dtype=float)
        if ok.any():
            off_d = np.interp(arc, si[ok].astype(float), off[ok])
            sig = max(step * self.smooth_sigma_factor, 1.0)
            rad = int(np.ceil(2.5 * sig))
            k = np.exp(-0.5 * (np.arange(-rad, rad + 1) / sig) ** 2)
            k /= k.sum()
            off_d = np.convolve(np.pad(off_d, rad, mode="edge"), k, mode="valid")
            conf_d = np.interp(arc, si.astype(float), np.where(ok, conf, 0.0))
        else:
            off_d = np.zeros(len(dense))
            conf_d = np.zeros(len(dense))
        n = np.stack([tg[:, 1], -tg[:, 0]], axis=1)
        moved = dense + off_d[:, None] * n
        if self.bridge_factor > 0 and ok.any():
            reach = max(self.bridge_factor * float(np.median(ww)), 40.0)
            moved = _bridge_gaps(moved, si, ok, reach)
        return moved, wd, conf_d

    def _passes(self, image, pyr, lines):
        """The correction passes over all lines of one image, each pass one batch of crops."""
        for it in range(max(self.iterations, 1)):
            factor = self.step_factor if it == 0 else self.later_step_factor
            samples = [self._samples(uv, w, factor) for uv, w, _ in lines]
            exclusive = self.exclusive and len(samples) > 1
            lg = [] if exclusive else None
            off, conf = self.predict_offsets(
                image,
                np.concatenate([d[si] for d, _, _, si, _ in samples]),
                np.concatenate([t[si] for _, _, t, si, _ in samples]),
                np.concatenate([wd[si] for _, wd, _, si, _ in samples]),
                pyramid=pyr,
                logits_out=lg,
            )
            cuts = np.cumsum([len(sm[3]) for sm in samples])[:-1]
            offs, confs = np.split(off, cuts), np.split(conf, cuts)
            if exclusive:
                offs, confs = self._exclusive(image, samples, offs, confs, np.split(lg[0], cuts))
            lines = [
                _smooth3(self._apply(sm, o, c))
                for sm, o, c in zip(samples, offs, confs, strict=True)
            ]
        return lines

    def _extend(self, image, pyr, lines):
        """Extend both ends of every line along the DLO while the net stays confident (up to
        extend_max_px, and extend_max_factor x the DLO width), all ends stepping together: one
        batch of crops per step."""
        if self.extend_max_px <= 0:
            return lines
        blurred = self._blur(image)
        hgt, wid = image.shape[:2]
        ends = []  # per end: [line, end, p, t, width, step, colour median, colour tol, added]
        for i, (uv, w, _) in enumerate(lines):
            if len(uv) < 2:
                continue
            # colour model of this DLO: median / spread of the colour sampled along its
            # centreline (the extension stops where the colour changes: DLO end, crossing)
            col_line = _sample_colours(blurred, uv[:: max(1, len(uv) // 200)])
            col_med = np.median(col_line, axis=0)
            col_dev = np.linalg.norm(col_line - col_med, axis=1)
            col_tol = max(self.colour_tol, 3.0 * float(np.percentile(col_dev, 75)))
            for end in (0, 1):
                p = uv[-1] if end else uv[0]
                we = float(w[-1] if end else w[0])
                b = int(min(max(2.0 * we, 6.0), len(uv) - 1))
                q = uv[len(uv) - 1 - b] if end else uv[b]
                t = (p - q) / max(np.linalg.norm(p - q), 1e-9)
                step = max(self.min_step_px, self.extend_step_factor * we)
                ends.append([i, end, p, t, we, step, col_med, col_tol, []])
        active = list(range(len(ends)))
        while active:
            live = []
            for j in active:
                _, _, p, t, we, step, _, _, added = ends[j]
                cand = p + step * t
                reach = min(self.extend_max_px, self.extend_max_factor * we)
                if (len(added) + 1) * step <= reach and (
                    0 <= cand[0] <= wid - 1 and 0 <= cand[1] <= hgt - 1
                ):
                    live.append((j, cand))
            if not live:
                break
            off, conf = self.predict_offsets(
                image,
                np.array([c for _, c in live]),
                np.array([ends[j][3] for j, _ in live]),
                np.array([ends[j][4] for j, _ in live]),
                pyramid=pyr,
            )
            active = []
            for (j, cand), o, c in zip(live, off, conf, strict=True):
                _, _, p, t, we, _, col_med, col_tol, added = ends[j]
                if c < self.extend_min_confidence or abs(o) > 0.5 * we + 1.0:
                    continue
                new = cand + o * np.array([t[1], -t[0]])
                if np.linalg.norm(_sample_colours(blurred, new[None])[0] - col_med) > col_tol:
                    continue
                tn = (new - p) / max(np.linalg.norm(new - p), 1e-9)
                if float(tn @ t) < np.cos(np.deg2rad(30)):
                    continue
                ends[j][2], ends[j][3] = new, tn
                added.append((new, c))
                active.append(j)
        out = [list(line) for line in lines]
        for i, end, _, _, we, _, _, _, added in ends:
            if not added:
                continue
            pts = np.array([a[0] for a in added])
            cs = np.array([a[1] for a in added])
            uv, w, cf = out[i]
            if end:
                out[i] = [
                    np.vstack([uv, pts]),
                    np.append(w, np.full(len(pts), we)),
                    np.append(cf, cs),
                ]
            else:
                out[i] = [
                    np.vstack([pts[::-1], uv]),
                    np.append(np.full(len(pts), we), w),
                    np.append(cs[::-1], cf),
                ]
        return [tuple(line) for line in out]

    # -- public call -------------------------------------------------------------------
    def __call__(
        self, image: np.ndarray, centreline_px: np.ndarray, width_px: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """image (H, W, 3) uint8 RGB, centreline (M, 2) px, width (M,) px -> corrected dense
        centreline (K, 2) px (~1 px spacing), width (K,) px (input width interpolated),
        confidence (K,) in [0, 1] (0 where the spline position was kept)."""
        return self.correct_many(image, [(centreline_px, width_px)])[0]

    def correct_many(
        self,
        image: np.ndarray,
        lines: Sequence[tuple[np.ndarray, np.ndarray]],
        *,
        shared_width: bool = False,
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Every line [(centreline (M, 2) px, width (M,) px)] of one image at once (each pass
        one batch of crops over all of them) -> [(centreline, width, confidence)] as
        `__call__` returns them, in order. shared_width: the widths all come from one camera
        geometry (projected 3D instances), so lines too thin for a silhouette width take the
        width factor measured on the wide ones, and none takes one where fewer than half of
        the wide ones measured it."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError("image: expected (H, W, 3) uint8 RGB")
        states = []
        for k, (centreline_px, width_px) in enumerate(lines):
            name = "centreline_px" if len(lines) == 1 else f"lines[{k}].centreline_px"
            uv = np.asarray(centreline_px, float)
            if uv.ndim != 2 or uv.shape[1] != 2 or len(uv) < 2 or not np.isfinite(uv).all():
                raise ValueError(f"{name}: expected (M, 2) finite px with M >= 2")
            w = np.broadcast_to(np.asarray(width_px, float), (len(uv),)).copy()
            if not np.isfinite(w).all() or (w <= 0).any():
                wname = "width_px" if len(lines) == 1 else f"lines[{k}].width_px"
                raise ValueError(f"{wname}: expected (M,) positive px")
            states.append((uv, w, np.zeros(len(uv))))
        if not states:
            return []
        pyr = self._pyr(image, np.concatenate([w for _, w, _ in states]))
        states = self._passes(image, pyr, states)
        extended = self._extend(image, pyr, states)
        # how far each end was extended (px of arc): with trim_ends off the ends may be trimmed
        # back by that much at most, never into the lines as given
        reach = [
            _extension_px(s[0], e[0]) if not self.trim_ends else (np.inf, np.inf)
            for s, e in zip(states, extended, strict=True)
        ]
        states = [_smooth3(s) for s in extended]
        out, factors, full = [], [], []
        for (uv, w, conf), max_trim in zip(states, reach, strict=True):
            if self.locate_ends:
                uv, w, conf = self._locate_ends(image, uv, w, conf, max_trim=max_trim)
            factor = float("nan")
            if self.edge_snap and float(np.max(w)) > SNAP_FADE_PX[0]:
                edges = self._per_image("edges", image, lambda: _edge_image(image))
                uv, _, factor = silhouette(edges, uv, w)
            factors.append(factor)
            full.append(np.isfinite(factor) and float(np.median(w)) >= SNAP_FADE_PX[1])
            out.append((uv, w, np.clip(conf, 0.0, 1.0)))
        if not self.snap_width:
            return out
        # lines whose widths come from one camera geometry share its depth error: DLOs too
        # thin to measure take the factor measured on the wide ones (median). Where fewer than
        # half of the wide ones measured one, the ones that did are as likely misled, and no
        # line takes a factor (chroma-subsampled JPEG renders, seed 76003: one DLO's 0.86
        # instead of 0.94 narrowed every mask of the view)
        wide = sum(float(np.median(w)) >= SNAP_FADE_PX[1] for _, w, _ in out)
        if shared_width and 2 * sum(full) < wide:
            return out
        shared = (
            float(np.median([f for f, ok in zip(factors, full, strict=True) if ok]))
            if shared_width and any(full)
            else float("nan")
        )
        for i, ((uv, w, conf), f, ok) in enumerate(zip(out, factors, full, strict=True)):
            use = f if ok or not np.isfinite(shared) else shared
            if np.isfinite(use):
                out[i] = (uv, w * use, conf)
        return out

    def _locate_ends(self, image, uv, w, conf, *, max_trim=(np.inf, np.inf)):
        """Move each end of a ~1 px spaced centreline to where the DLO's colour ends along its
        axis (the half-contrast crossing between the DLO's own colour and what lies beyond),
        minus half a width: masks have round caps, so the cap then stops at the DLO's tip.
        The network scores the centreline across the DLO, not where it stops; without this the
        extension overshoots the tip by up to a step. Ends without a clear contrast (cut by the
        image border, lying on another DLO of the same colour, running under an occluding
        one) are left as they are. max_trim: (start, end) px that each end may be
        trimmed at most.

        The crossing is also sought along the two lines end_band x the width to either side of
        the axis (each with its own colour along the DLO). Where both of them stand out from
        what lies beyond more than the axis does, the end is their mean crossing minus their
        cap length, sqrt(1/4 - end_band^2) w: a highlight along the axis often has nearly the
        table's colour and fades before the cap, which stays dark, and along the axis alone
        the end came back up to half a width short (seed 87002, a 16 px DLO: 6 px) or was not
        found. One side alone does not count: on mBEST it ran on past an occluding rod.
        2026-12-18, AMX: mean IoU polished in the label job's setting, the 25 selection and
        bench seeds 0.9585 -> 0.9600, unseen 87000-87009 0.9525 -> 0.9544; multi-view bench
        1920x1080 0.9709 -> 0.9733, 3-6 mm DLOs 0.9386 -> 0.9385; corrector bench scenes
        0.9467 -> 0.9478, GNN_DMLO renders 0.9050 -> 0.9049, mBEST 0.9415 -> 0.9413, toy
        renders 0.8613 -> 0.8631, cables_dataset 0.6714 both."""
        if len(uv) < 8:
            return uv, w, conf
        blurred = self._blur(image)
        hgt, wid = image.shape[:2]
        # the DLO's colour along lines at lateral offsets (fractions of the width) across it:
        # each offset's median colour along the line and how far its samples stray from it
        lateral = (0.0, -self.end_band, self.end_band) if self.end_band > 0 else (0.0,)
        sub = slice(None, None, max(1, len(uv) // 200))
        tl = _wide_tangents(uv, 3)[sub]
        nl = np.stack([tl[:, 1], -tl[:, 0]], 1) * np.asarray(w, float)[sub, None]
        models = []
        for o in lateral:
            col_line = _sample_colours(blurred, uv[sub] + o * nl)
            col_med = np.median(col_line, axis=0)
            models.append((col_med, float(np.median(np.linalg.norm(col_line - col_med, axis=1)))))
        out = [uv, w, conf]
        for end in (1, 0):
            cuv, cw, cc = (a if end else a[::-1] for a in out)
            we = float(cw[-1])
            back = int(min(max(2.0 * we, 6.0), len(cuv) - 1))
            tng = cuv[-1] - cuv[-1 - back]
            tng /= max(np.linalg.norm(tng), 1e-9)
            s = np.arange(-2.0 * we, 3.5 * we + 0.25, 0.5)
            pts = cuv[-1] + s[:, None] * tng
            inside = (pts >= 1).all(1) & (pts[:, 0] <= wid - 2) & (pts[:, 1] <= hgt - 2)
            if not inside.all():  # near the image border: the samples up to it
                stop = int(np.argmin(inside)) if inside[0] else 0
                s, pts = s[:stop], pts[:stop]
            far = s >= 2.25 * we  # past a tip up to 1.5 w beyond the current end
            if far.sum() < 3 or s[0] > -1.5 * we:
                continue
            # per line (the axis first, then its two sides): (contrast, the crossing)
            lines = []
            for o, (col_med, inside_level) in zip(lateral, models, strict=True):
                q = pts + (o * we) * np.array([tng[1], -tng[0]])
                d = np.linalg.norm(_sample_colours(blurred, q) - col_med, axis=1)
                beyond = float(np.median(d[far]))
                lines.append(
                    (beyond - inside_level, _crossing(s, d, 0.5 * (inside_level + beyond)))
                )
            # the sides count where both see the end (one side alone ran on past an
            # occluding rod on mBEST)
            sides = min((c for c, _ in lines[1:]), default=-np.inf)
            if max(lines[0][0], sides) < self.end_contrast:
                continue
            if sides > lines[0][0]:
                edges = [e for _, e in lines[1:]]
                # a round cap's tip at end_band x w beside the axis: sqrt(1/4 - end_band^2) w
                # past the cap's centre
                cap = float(np.sqrt(0.25 - self.end_band**2)) * we
            else:
                edges, cap = [lines[0][1]], 0.5 * we
            if any(e is None for e in edges):
                continue
            edge = float(np.mean(edges))
            shift = float(np.clip(edge - cap, -min(1.5 * we, max_trim[end]), 1.5 * we))
            if shift < 0:  # trim: keep the arc up to the new end
                arc = np.concatenate(
                    [[0.0], np.cumsum(np.linalg.norm(np.diff(cuv, axis=0), axis=1))]
                )
                keep = arc <= arc[-1] + shift
                if keep.sum() < 4:
                    continue
                new_end = cuv[-1] + shift * tng
                cuv = np.vstack([cuv[keep], new_end])
                cw = np.append(cw[keep], cw[keep][-1])
                cc = np.append(cc[keep], cc[keep][-1])
            elif shift > 0.5:
                add = cuv[-1] + np.arange(1.0, shift + 1e-9, 1.0)[:, None] * tng
                cuv = np.vstack([cuv, add])
                cw = np.append(cw, np.full(len(add), cw[-1]))
                cc = np.append(cc, np.full(len(add), cc[-1]))
            out = [cuv, cw, cc] if end else [cuv[::-1], cw[::-1], cc[::-1]]
        return out[0], out[1], out[2]

    correct = __call__

    def _freeze(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """The network's forward: with `frozen`, a frozen TorchScript trace of the column
        corrector (its modules' Python dispatch gone, the row weights' softmax folded into
        constants: 8-14 % faster a batch of 64 on an AVX-512 Xeon, the same logits to the bit
        on float32, tested); else, and for networks that are not a `ColumnCorrector`, the
        module itself."""
        if not (self.frozen and isinstance(self.net, ColumnCorrector)):
            return self.net
        cfg = self.config
        example = torch.zeros((8, 3, cfg.rows, cfg.crop_size), dtype=self.dtype)
        example = example.contiguous(memory_format=torch.channels_last)
        try:
            # torch 2.13 marks torch.jit.trace deprecated (torch is pinned; torch.export ran
            # the same network only ~4 % faster than the module and took 1.8 s to export);
            # an int8 encoder's convs stay packed for its engine (`int8_engine`)
            with warnings.catch_warnings(), torch.no_grad(), int8_engine():
                warnings.simplefilter("ignore", DeprecationWarning)
                traced = torch.jit.trace(self.net, example, check_trace=False)
                return _Frozen(torch.jit.freeze(traced.eval()))
        except Exception:  # pragma: no cover - a torch without TorchScript: the module
            return self.net

    def __getstate__(self) -> dict[str, Any]:
        """Picklable (a copy for a worker process, `workers.labeling.processes`): everything
        but the per-thread image caches and the frozen trace (made again on unpickling)."""
        state = dict(self.__dict__)
        state.pop("_local", None)
        state.pop("_run", None)
        if "_float_enc" in state:  # the float encoder travels; its int8 copy is made again
            state["net"] = copy.copy(self.net)
            state["net"]._modules = dict(self.net._modules, enc=self._float_enc)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._local = threading.local()
        self.__dict__.setdefault("frozen", True)
        self.__dict__.setdefault("trim_ends", True)
        if "_float_enc" in state:
            self.net.enc = Int8Encoder(self._float_enc, self.manifest["int8"])
        self._run = self._freeze()

    def __copy__(self) -> CnnCorrector:
        """A shallow copy that shares the per-thread image caches (`limited`, `single_pass`:
        the views' pyramids and edge images are reused across the rounds)."""
        out = self.__class__.__new__(self.__class__)
        out.__dict__.update(self.__dict__)
        return out

    def limited(
        self,
        *,
        max_offset_factor: float,
        max_offset_px: float,
        extend_max_factor: float = float("inf"),
        trim_ends: bool | None = None,
    ) -> CnnCorrector:
        """The same network with tighter offset limits per pass (a polish from a geometry that
        is already within a pixel or two: a larger move is the network wandering off a
        low-contrast DLO, not the DLO), and ends extended by at most extend_max_factor x the
        DLO width (from ends the views agree on, a long extension is the line running on
        along something DLO-like beyond its end); trim_ends False: the ends located in the
        image may trim back an extension but never the lines as given."""
        out = copy.copy(self)
        if trim_ends is not None:
            out.trim_ends = bool(trim_ends)
        out.max_offset_factor = min(self.max_offset_factor, max_offset_factor)
        out.max_offset_px = min(self.max_offset_px, max_offset_px)
        out.extend_max_factor = min(self.extend_max_factor, extend_max_factor)
        return out

    def single_pass(self) -> CnnCorrector:
        """The same network for lines that already start within a pixel or two of their DLO (a
        later refinement round, the polish): one pass, its samples every single_step_factor x
        the width, instead of a coarse pass and a fine one (on seeds 72000-73004 as good: 0.9394
        vs 0.9392 mean IoU polished, for ~30 % fewer crops); its ends extend in steps of
        later_step_factor x the width. A single pass's samples every 1.0 width instead of 0.7
        (2026-12-18, AMX): 30 % fewer of its crops, the bench's label job ~1.1x images/s; mean
        IoU polished on the 25 selection and bench seeds 0.9586 -> 0.9585 (1.4 widths: 0.9582),
        3-6 mm DLOs 0.9387 -> 0.9386, 1920x1080 0.9711 -> 0.9709, the label job's scene 0.9491
        -> 0.9478."""
        out = copy.copy(self)
        out.iterations = 1
        out.step_factor = self.single_step_factor
        out.extend_step_factor = self.later_step_factor
        return out

    def refine_width(
        self,
        image: np.ndarray,
        centreline_px: np.ndarray,
        width_px: np.ndarray,
        *,
        min_scale: float = 0.6,
        max_scale: float = 1.6,
    ) -> np.ndarray:
        """Per-point width (K,) px measured from the image profile across the centreline
        (half-maximum of the colour contrast to the local background), clamped to
        [min_scale, max_scale] x the input width; falls back to the input width."""
        uv = np.asarray(centreline_px, float)
        w = np.broadcast_to(np.asarray(width_px, float), (len(uv),)).astype(float)
        tg = polyline_tangents(uv)
        n = np.stack([tg[:, 1], -tg[:, 0]], axis=1)
        img = image.astype(np.float32)
        out = w.copy()
        for i in range(len(uv)):
            r = 1.5 * w[i]
            ts = np.arange(-r, r + 0.25, 0.25)
            pts = uv[i] + ts[:, None] * n[i]
            prof = cv2.remap(
                img,
                pts[:, 0].astype(np.float32)[None],
                pts[:, 1].astype(np.float32)[None],
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REFLECT101,
            )[0]
            bg = 0.5 * (prof[:4].mean(0) + prof[-4:].mean(0))
            d = np.linalg.norm(prof - bg, axis=1)
            if d.max() < 15:
                continue
            inside = d >= 0.5 * d.max()
            c = len(ts) // 2
            if not inside[c]:
                continue
            lo = c
            while lo > 0 and inside[lo - 1]:
                lo -= 1
            hi = c
            while hi < len(ts) - 1 and inside[hi + 1]:
                hi += 1
            out[i] = np.clip((hi - lo + 1) * 0.25, min_scale * w[i], max_scale * w[i])
        if len(out) >= 5:
            k = np.ones(5) / 5
            out = np.convolve(np.pad(out, 2, mode="edge"), k, mode="valid")
        return out


def shipped_precision(dtype: str = "auto") -> str:
    """The precision `load_default_corrector(dtype=dtype)` chooses for the shipped weights'
    encoder on this CPU (`corrector_precision`), without loading them; its load-time int8
    check (`CnnCorrector._int8_agrees`) may still fall back (the job's `network_dtype` says)."""
    man_path = DEFAULT_WEIGHTS.with_suffix(".json")
    try:
        calibrated = isinstance(json.loads(man_path.read_text()).get("int8"), dict)
    except (OSError, ValueError):
        calibrated = False
    return corrector_precision(dtype, int8_calibrated=calibrated)


def load_default_corrector(path: str | None = None, **options: Any) -> CnnCorrector:
    """CnnCorrector with the shipped weights (models/weights/corrector.pt) or those at `path`."""
    net, man = load_corrector(path or DEFAULT_WEIGHTS)
    return CnnCorrector(net, manifest=man, **options)


def correct_clicks(
    corrector: Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]],
    image: np.ndarray,
    clicks_px: np.ndarray,
    width_px: float,
    *,
    smooth: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2D interactive case: clicked points (M, 2) px + one width (px) -> spline through the clicks
    (optional `smooth`, default a chord-length cubic spline), then the corrector's call."""
    clicks = np.asarray(clicks_px, float)
    if clicks.ndim != 2 or clicks.shape[1] != 2 or len(clicks) < 2:
        raise ValueError("clicks_px: expected (M, 2) px with M >= 2")
    if not np.isfinite(width_px) or width_px <= 0:
        raise ValueError("width_px: expected a positive number")
    dense = smooth(clicks) if smooth is not None else spline_through(clicks)
    return corrector(image, dense, np.full(len(dense), float(width_px)))


def spline_through(points_px: np.ndarray, *, step_px: float = 1.0) -> np.ndarray:
    """(M, 2) px points -> (K, 2) px dense chord-length cubic spline, ~step_px apart."""
    from scipy.interpolate import CubicSpline

    p = np.asarray(points_px, float)
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], d > 1e-6])
    p = p[keep]
    if len(p) < 3:
        return resample_polyline(p, step_px)[0]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    cs = CubicSpline(s, p, bc_type="natural")
    t = np.linspace(0, s[-1], max(int(np.ceil(s[-1] / step_px)), 1) + 1)
    return cs(t)
