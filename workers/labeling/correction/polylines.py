"""Polyline helpers of the corrector: smoothing + resampling, wide tangents, local medians and
the clicks' spline. Resampling and tangents are `models.polylines`' own."""

from __future__ import annotations

import numpy as np

from models.polylines import polyline_tangents
from models.polylines import resample_by_spacing as resample_polyline

__all__ = [
    "local_median",
    "polyline_tangents",
    "resample_polyline",
    "smooth3",
    "smooth_resample",
    "wide_tangents",
]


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


def smooth3(line: tuple[np.ndarray, np.ndarray, np.ndarray]):
    """`smooth_resample` of a (centreline, width, confidence) line at 1 px, sigma 1 px."""
    return smooth_resample(line[0], line[1], step_px=1.0, sigma_px=1.0, conf=line[2])


def wide_tangents(uv: np.ndarray, r: int) -> np.ndarray:
    """(K, 2) polyline -> (K, 2) unit tangents from points +-r samples away (clamped at ends)."""
    k = len(uv)
    if k < 2:
        return np.tile([[0.0, 1.0]], (k, 1))
    i = np.arange(k)
    d = uv[np.minimum(i + r, k - 1)] - uv[np.maximum(i - r, 0)]
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def local_median(x: np.ndarray, ok: np.ndarray, r: int) -> np.ndarray:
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
