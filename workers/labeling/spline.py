"""Spline smoothing of polylines (chord-length scipy splprep), and the labelling spline.

`smooth_polyline` is the generic spline (any units; interpolating unless told otherwise);
`label_spline` is the 2D labelling one (pixel space), which can approximate its points with a
smoothing factor set from the expected click noise (`CLICK_SIGMA_PX`). Resampling and arc length
live in models.polylines.
"""

from __future__ import annotations

import numpy as np
from scipy import interpolate

from models.polylines import resample_by_spacing

# Expected noise of a clicked point in the image, px (1 sigma, per coordinate): the synthetic
# click protocol of bench/corrector.py jitters clicks by 1.5 px. (A 2 mm pen error is more in the
# image: fx * 0.002 / depth, 2.7-4.6 px at the synthetic scenes' fx ~810 px and 0.35-0.6 m.)
CLICK_SIGMA_PX = 1.5


def _dedupe(P: np.ndarray, tol: float) -> np.ndarray:
    """Drop consecutive points closer than tol."""
    if len(P) < 2:
        return P
    if np.all(np.linalg.norm(np.diff(P, axis=0), axis=1) > tol):
        return P  # nothing to drop (the common case; the loop below is per point)
    keep = [0]
    for i in range(1, len(P)):
        if np.linalg.norm(P[i] - P[keep[-1]]) > tol:
            keep.append(i)
    return P[keep]


def smooth_polyline(
    uv: np.ndarray,
    *,
    spacing_px: float = 1.0,
    smoothing: float | None = None,
    return_param: bool = False,
):
    """(N, 2) px keypoints -> (M, 2) px dense smoothing spline, ~spacing_px apart.

    Chord-length parametrised scipy splprep (k = min(3, N-1)); smoothing=None interpolates
    (s = 0), else s is splprep's smoothing factor in px^2 summed over points. N=2 gives a straight
    line; consecutive duplicates are removed. With return_param, also returns (M,) positions of
    each output point in the [0, N'-1] index space of the deduplicated input (for interpolating
    per-keypoint attributes)."""
    P = np.asarray(uv, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] < 2:
        raise ValueError(f"uv: expected shape (N, 2), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("uv: contains non-finite values")
    if not spacing_px > 0:
        raise ValueError("spacing_px: must be > 0")
    P = _dedupe(P, 1e-9)
    n = len(P)
    if n == 0:
        raise ValueError("uv: empty")
    if n == 1:
        out = P.copy()
        return (out, np.zeros(1)) if return_param else out
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    L = s[-1]
    if n == 2:
        out = resample_by_spacing(P, spacing_px)
        if return_param:
            return out, np.linalg.norm(out - P[0], axis=1) / L
        return out
    u = s / L
    k = min(3, n - 1)
    try:
        tck, _ = interpolate.splprep(
            P.T, u=u, k=k, s=0.0 if smoothing is None else float(smoothing)
        )
    except (ValueError, TypeError):
        out = resample_by_spacing(P, spacing_px)
        if return_param:
            return out, np.interp(np.linspace(0, 1, len(out)), u, np.arange(n))
        return out
    # dense evaluation, then arc-length reparametrisation for equal spacing
    n_dense = int(min(max(8 * L / spacing_px, 16 * n), 200000))
    ud = np.linspace(0.0, 1.0, n_dense)
    D = np.stack(interpolate.splev(ud, tck), axis=1)
    sd = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(D, axis=0), axis=1))])
    Ld = sd[-1]
    m = max(int(np.ceil(Ld / spacing_px)), 1)
    target = np.linspace(0.0, Ld, m + 1)
    ut = np.interp(target, sd, ud)
    out = np.stack(interpolate.splev(ut, tck), axis=1)
    if return_param:
        return out, np.interp(ut, u, np.arange(n, dtype=np.float64))
    return out


def label_spline(
    uv_px: np.ndarray,
    *,
    spacing_px: float = 1.0,
    sigma_px: float | None = None,
    return_param: bool = False,
):
    """(N, 2) px labelling points of one DLO -> (M, 2) px spline, ~spacing_px apart.

    The labelling spline (projected pen points in the label job, clicks in the correct route).
    With sigma_px (the points' expected noise, px; `CLICK_SIGMA_PX` is the pipeline's click-noise
    model) it approximates: splprep's smoothing factor s = N * sigma_px**2, the expected residual
    sum of squares of points scattered by sigma_px around the curve. The default (None)
    interpolates (s = 0): approximating with CLICK_SIGMA_PX lowered the CNN-corrected multi-view
    IoU by more than 0.002 (measurements: docs/MEASUREMENTS.md). return_param as in
    `smooth_polyline`."""
    P = np.asarray(uv_px, dtype=np.float64)
    smoothing = None if not sigma_px else len(P) * float(sigma_px) ** 2
    return smooth_polyline(P, spacing_px=spacing_px, smoothing=smoothing, return_param=return_param)
