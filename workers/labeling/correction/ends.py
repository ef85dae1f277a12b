"""Locating the ends of a corrected line where the DLO's colour ends along its axis."""

from __future__ import annotations

import numpy as np

from .polylines import wide_tangents
from .prepared import PreparedImage, sample_colours

__all__ = ["locate_ends"]


def locate_ends(
    prepared: PreparedImage,
    uv,
    w,
    conf,
    *,
    end_band: float,
    end_contrast: float,
    max_trim=(np.inf, np.inf),
):
    """Move each end of a ~1 px spaced centreline to where the DLO's colour ends along its
    axis (the half-contrast crossing between the DLO's own colour and what lies beyond),
    minus half a width: masks have round caps, so the cap then stops at the DLO's tip.
    The network scores the centreline across the DLO, not where it stops; without this the
    extension overshoots the tip by up to a step. Ends without a clear contrast (below
    end_contrast: cut by the image border, lying on another DLO of the same colour, running
    under an occluding one) are left as they are. max_trim: (start, end) px that each end may
    be trimmed at most.

    The crossing is also sought along the two lines end_band x the width to either side of
    the axis (each with its own colour along the DLO). Where both of them stand out from
    what lies beyond more than the axis does, the end is their mean crossing minus their
    cap length, sqrt(1/4 - end_band^2) w: a highlight along the axis often has nearly the
    table's colour and fades before the cap, which stays dark, and along the axis alone
    the end came back up to half a width short (seed 87002, a 16 px DLO: 6 px) or was not
    found. One side alone does not count: on mBEST it ran on past an occluding rod.
    (measurements: docs/MEASUREMENTS.md). uv (K, 2) px, w (K,) px, conf (K,) -> the same with
    the ends moved."""
    if len(uv) < 8:
        return uv, w, conf
    blurred = prepared.blurred
    lateral = (0.0, -end_band, end_band) if end_band > 0 else (0.0,)
    models = _colour_models(blurred, uv, w, lateral)
    out = [uv, w, conf]
    for end in (1, 0):
        cuv, cw, cc = (a if end else a[::-1] for a in out)
        found = _end_shift(
            blurred,
            prepared.image.shape[:2],
            cuv,
            cw,
            lateral=lateral,
            models=models,
            end_band=end_band,
            end_contrast=end_contrast,
            max_trim=max_trim[end],
        )
        if found is None:
            continue
        moved = _moved_end(cuv, cw, cc, *found)
        if moved is None:
            continue
        cuv, cw, cc = moved
        out = [cuv, cw, cc] if end else [cuv[::-1], cw[::-1], cc[::-1]]
    return out[0], out[1], out[2]


def _colour_models(blurred, uv, w, lateral) -> list[tuple[np.ndarray, float]]:
    """The DLO's colour along lines at lateral offsets (fractions of the width) across it:
    per offset its median colour (3,) along the line and how far its samples stray from it."""
    sub = slice(None, None, max(1, len(uv) // 200))
    tl = wide_tangents(uv, 3)[sub]
    nl = np.stack([tl[:, 1], -tl[:, 0]], 1) * np.asarray(w, float)[sub, None]
    models = []
    for o in lateral:
        col_line = sample_colours(blurred, uv[sub] + o * nl)
        col_med = np.median(col_line, axis=0)
        models.append((col_med, float(np.median(np.linalg.norm(col_line - col_med, axis=1)))))
    return models


def _end_shift(blurred, shape, cuv, cw, *, lateral, models, end_band, end_contrast, max_trim):
    """Where the last end of cuv (K, 2) px lies along its tangent: (shift px, tangent (2,)),
    the shift clipped to [-min(1.5 w, max_trim), 1.5 w]; None where no end is found."""
    hgt, wid = shape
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
        return None
    # per line (the axis first, then its two sides): (contrast, the crossing)
    lines = []
    for o, (col_med, inside_level) in zip(lateral, models, strict=True):
        q = pts + (o * we) * np.array([tng[1], -tng[0]])
        d = np.linalg.norm(sample_colours(blurred, q) - col_med, axis=1)
        beyond = float(np.median(d[far]))
        lines.append((beyond - inside_level, _crossing(s, d, 0.5 * (inside_level + beyond))))
    # the sides count where both see the end (one side alone ran on past an
    # occluding rod on mBEST)
    sides = min((c for c, _ in lines[1:]), default=-np.inf)
    if max(lines[0][0], sides) < end_contrast:
        return None
    if sides > lines[0][0]:
        edges = [e for _, e in lines[1:]]
        # a round cap's tip at end_band x w beside the axis: sqrt(1/4 - end_band^2) w
        # past the cap's centre
        cap = float(np.sqrt(0.25 - end_band**2)) * we
    else:
        edges, cap = [lines[0][1]], 0.5 * we
    if any(e is None for e in edges):
        return None
    edge = float(np.mean(edges))
    return float(np.clip(edge - cap, -min(1.5 * we, max_trim), 1.5 * we)), tng


def _moved_end(cuv, cw, cc, shift: float, tng: np.ndarray):
    """The line (cuv (K, 2), cw (K,), cc (K,)) with its last end moved by shift px along tng:
    trimmed (the arc up to the new end kept; None where fewer than 4 points would be), or
    extended in 1 px steps (more than 0.5 px), the end's width and confidence carried on."""
    if shift < 0:  # trim: keep the arc up to the new end
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(cuv, axis=0), axis=1))])
        keep = arc <= arc[-1] + shift
        if keep.sum() < 4:
            return None
        new_end = cuv[-1] + shift * tng
        cuv = np.vstack([cuv[keep], new_end])
        cw = np.append(cw[keep], cw[keep][-1])
        cc = np.append(cc[keep], cc[keep][-1])
    elif shift > 0.5:
        add = cuv[-1] + np.arange(1.0, shift + 1e-9, 1.0)[:, None] * tng
        cuv = np.vstack([cuv, add])
        cw = np.append(cw, np.full(len(add), cw[-1]))
        cc = np.append(cc, np.full(len(add), cc[-1]))
    return cuv, cw, cc


def _crossing(s: np.ndarray, d: np.ndarray, thr: float) -> float | None:
    """The first position s (sub-sample, linear) where the distances d (one per s) reach thr;
    None where they start at or above it, or never reach it."""
    above = np.flatnonzero(d >= thr)
    if len(above) == 0 or d[0] >= thr:
        return None
    i = int(above[0])
    f = (thr - d[i - 1]) / max(d[i] - d[i - 1], 1e-9)
    return float(s[i - 1] + f * (s[i] - s[i - 1]))
