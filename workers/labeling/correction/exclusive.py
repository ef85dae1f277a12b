"""Lines of one image corrected together keep to their own DLOs: a detection one line takes
from a neighbour of another colour moves to its crop's best column off that neighbour."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from models.corrector import CorrectorConfig, decode_columns

from .options import CorrectorOptions
from .prepared import sample_colours

__all__ = ["exclusive"]


def exclusive(blur, samples, offs, confs, logits, *, opts: CorrectorOptions, cfg: CorrectorConfig):
    """Detections a line took from a neighbour of another colour (`_contested`) -> the
    crop's best column away from that neighbour's band; its confidence is the mass the net
    gave that column (in the softmax over all columns), 0 where it still lies on the band.
    blur: the image's `PreparedImage.blurred`; logits: per line (S, crop_size) float32."""
    lost, taken = _contested(samples, offs, confs, blur, min_confidence=opts.min_confidence)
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

    samples: per line `columns.line_samples`; offs / confs: per line the net's (S,) offsets
    and confidences. A sample is contested where its detection lies within dist_factor x the
    thinner width across another line's confident detection, the two running the same way
    (|cos| >= min_cos: a crossing at a steeper angle shares pixels legitimately). Its line
    loses it where the colour there (`blurred`, 3x3 mean) is farther from the line's own
    colour (the median at its uncontested confident detections) than from the neighbour's, by
    more than colour_margin (RGB distance). Lines of one colour never lose: which of them owns
    the band, no colour tells.

    Returns (lost, taken): per line (S,) bool, and ((S, 2) px the neighbour's detection, (S,)
    its width), NaN / 0 where not lost."""
    det, tan, wid, good = [], [], [], []
    for (dense, wd, tg, si, _), o, c in zip(samples, offs, confs, strict=True):
        t = tg[si]
        det.append(dense[si] + o[:, None] * np.stack([t[:, 1], -t[:, 0]], 1))
        tan.append(t)
        wid.append(wd[si])
        good.append(c >= min_confidence)
    close = _close_pairs(det, tan, wid, good, dist_factor=dist_factor, min_cos=min_cos)
    any_close = [np.zeros(len(d), bool) for d in det]
    for (i, _), (cl, _) in close.items():
        any_close[i] |= cl
    lost = [np.zeros(len(d), bool) for d in det]
    taken = [(np.full_like(d, np.nan), np.zeros(len(d))) for d in det]
    if not close:
        return lost, taken
    cols = [sample_colours(blurred, d) for d in det]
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


def _close_pairs(det, tan, wid, good, *, dist_factor: float, min_cos: float):
    """Per line i and other line j: where i's detections det[i] (S, 2) px lie within
    dist_factor x the thinner width across j's confident detections, the two running the same
    way (|cos| >= min_cos) -> {(i, j): ((S,) bool, (S,) index of j's nearest detection)}."""
    n_l = len(det)
    trees = [cKDTree(d[g]) if g.any() else None for d, g in zip(det, good, strict=True)]
    close: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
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
    return close
