"""Per-point DLO widths measured from the image's colour profile across a centreline."""

from __future__ import annotations

import cv2
import numpy as np

from .polylines import polyline_tangents

__all__ = ["refine_width"]


def refine_width(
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
