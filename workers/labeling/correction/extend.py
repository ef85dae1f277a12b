"""Extending the ends of corrected lines along their DLOs while the network stays confident."""

from __future__ import annotations

import numpy as np

from .options import CorrectorOptions
from .prepared import PreparedImage, sample_colours

__all__ = ["extend"]


def extend(predict, prepared: PreparedImage, pyr, lines, opts: CorrectorOptions):
    """Extend both ends of every line along the DLO while the net stays confident (up to
    extend_max_px, and extend_max_factor x the DLO width), all ends stepping together: one
    batch of crops per step. predict: `CnnCorrector.predict_offsets`; pyr: the image pyramid
    the crops sample; lines: [(centreline (K, 2) px, width (K,), confidence (K,))]."""
    if opts.extend_max_px <= 0:
        return lines
    blurred = prepared.blurred
    hgt, wid = prepared.image.shape[:2]
    ends = _end_states(blurred, lines, opts)
    active = list(range(len(ends)))
    while active:
        live = []
        for j in active:
            _, _, p, t, we, step, _, _, added = ends[j]
            cand = p + step * t
            reach = min(opts.extend_max_px, opts.extend_max_factor * we)
            if (len(added) + 1) * step <= reach and (
                0 <= cand[0] <= wid - 1 and 0 <= cand[1] <= hgt - 1
            ):
                live.append((j, cand))
        if not live:
            break
        off, conf = predict(
            prepared.image,
            np.array([c for _, c in live]),
            np.array([ends[j][3] for j, _ in live]),
            np.array([ends[j][4] for j, _ in live]),
            pyramid=pyr,
        )
        active = [
            j
            for (j, cand), o, c in zip(live, off, conf, strict=True)
            if _stepped(ends[j], cand, o, c, blurred, opts=opts)
        ]
    return _joined(lines, ends)


def _end_states(blurred, lines, opts: CorrectorOptions) -> list[list]:
    """Per end of every line (of 2 points or more): [line, end (0 start, 1 end), point (2,),
    outward tangent (2,), width, step px, the DLO's colour median (3,), colour tol, points
    added]. The colour model: median / spread of the colour sampled along the centreline (the
    extension stops where the colour changes: DLO end, crossing)."""
    ends = []
    for i, (uv, w, _) in enumerate(lines):
        if len(uv) < 2:
            continue
        col_line = sample_colours(blurred, uv[:: max(1, len(uv) // 200)])
        col_med = np.median(col_line, axis=0)
        col_dev = np.linalg.norm(col_line - col_med, axis=1)
        col_tol = max(opts.colour_tol, 3.0 * float(np.percentile(col_dev, 75)))
        for end in (0, 1):
            p = uv[-1] if end else uv[0]
            we = float(w[-1] if end else w[0])
            b = int(min(max(2.0 * we, 6.0), len(uv) - 1))
            q = uv[len(uv) - 1 - b] if end else uv[b]
            t = (p - q) / max(np.linalg.norm(p - q), 1e-9)
            step = max(opts.min_step_px, opts.extend_step_factor * we)
            ends.append([i, end, p, t, we, step, col_med, col_tol, []])
    return ends


def _stepped(state: list, cand, o: float, c: float, blurred, *, opts: CorrectorOptions) -> bool:
    """One end's step to the candidate point cand (2,) px, the net's offset o px and confidence
    c there: taken (state updated) where confident, near the candidate, of the DLO's colour
    and turning by less than 30 degrees."""
    _, _, p, t, we, _, col_med, col_tol, added = state
    if c < opts.extend_min_confidence or abs(o) > 0.5 * we + 1.0:
        return False
    new = cand + o * np.array([t[1], -t[0]])
    if np.linalg.norm(sample_colours(blurred, new[None])[0] - col_med) > col_tol:
        return False
    tn = (new - p) / max(np.linalg.norm(new - p), 1e-9)
    if float(tn @ t) < np.cos(np.deg2rad(30)):
        return False
    state[2], state[3] = new, tn
    added.append((new, c))
    return True


def _joined(lines, ends) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The lines with every end's added points (their width the end's, confidence the net's)."""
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


def _extension_px(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    """(start, end) px of arc that `extend` added to a line `before` (K, 2) to
    make `after` (points prepended and appended, the rest unchanged)."""
    if len(after) <= len(before):
        return 0.0, 0.0
    head = int(np.argmin(np.linalg.norm(after - before[0], axis=1)[: len(after) - len(before) + 1]))
    tail = head + len(before) - 1

    def _arc(p: np.ndarray) -> float:
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0

    return _arc(after[: head + 1]), _arc(after[tail:])
