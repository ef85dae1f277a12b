"""A corrector that snaps projected centrelines onto a given DLO mask (a segmenter's), so that
the multi-view refinement (`workers.labeling.views.correct_and_refine`) can fit 3D instances to
masks instead of to the CNN corrector's centrelines: each point moves along its normal to the
middle of the mask's run of DLO pixels nearest to it, within `reach_px`."""

from __future__ import annotations

import numpy as np

REACH_PX = 25.0  # how far along its normal a projected point looks for the mask
STEP_PX = 0.5


def _normals(centreline: np.ndarray) -> np.ndarray:
    """(K, 2) polyline -> (K, 2) unit normals (0 where the tangent vanishes)."""
    t = np.gradient(centreline, axis=0) if len(centreline) > 1 else np.zeros_like(centreline)
    n = np.stack([-t[:, 1], t[:, 0]], 1)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 1e-9)


def _nearest_run(inside: np.ndarray, s: np.ndarray) -> tuple[float, float] | None:
    """The run of True samples along offsets `s` nearest to offset 0 -> (its middle offset,
    its length in px); None without one."""
    if not inside.any():
        return None
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
    runs = edges.reshape(-1, 2)  # [start, stop) of each run
    mids = np.array([(s[a] + s[b - 1]) / 2 for a, b in runs])
    gaps = np.array(
        [0.0 if s[a] <= 0 <= s[b - 1] else min(abs(s[a]), abs(s[b - 1])) for a, b in runs]
    )
    k = int(np.argmin(gaps))
    a, b = runs[k]
    return float(mids[k]), float((b - a) * STEP_PX)


def snap_to_mask(
    mask: np.ndarray,
    centreline: np.ndarray,
    width_px: np.ndarray | float,
    reach_px: float = REACH_PX,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move each point of a projected centreline (K, 2) (u, v px) onto the middle of the
    (H, W) bool mask's nearest DLO run along its normal -> (centreline (K, 2), width (K,),
    confidence (K,): 1 where the mask was found within reach_px, else 0 and the point kept)."""
    cl = np.asarray(centreline, float).reshape(-1, 2)
    widths = np.broadcast_to(np.asarray(width_px, float), (len(cl),)).copy()
    conf = np.zeros(len(cl))
    out = cl.copy()
    h, w = mask.shape
    s = np.arange(-reach_px, reach_px + STEP_PX / 2, STEP_PX)
    for k, (p, n) in enumerate(zip(cl, _normals(cl), strict=True)):
        if not n.any():
            continue
        pts = p[None] + s[:, None] * n[None]
        u, v = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        inside = np.zeros(len(s), bool)
        inside[ok] = mask[v[ok], u[ok]]
        run = _nearest_run(inside, s)
        if run is not None:
            out[k] = p + run[0] * n
            widths[k] = run[1]
            conf[k] = 1.0
    return out, widths, conf


class MaskSnapCorrector:
    """`Corrector` of the refinement whose "image" is the view's DLO mask ((H, W) bool: what
    the views' loaders give): `snap_to_mask`."""

    def __init__(self, reach_px: float = REACH_PX) -> None:
        self.reach_px = reach_px

    def __call__(
        self, image: np.ndarray, centreline: np.ndarray, width_px: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return snap_to_mask(np.asarray(image, bool), centreline, width_px, self.reach_px)
