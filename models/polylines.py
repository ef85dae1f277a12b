"""Polyline primitives: arc length, equal-arc-length resampling (by spacing or by count), tangents.

A polyline is an ordered ``(N, D)`` array of points (px for image curves, m for robot-frame
ones). The one home of these helpers: ``models`` imports nothing of ours, so both the models and
the workers can use them. numpy and torch inputs are both accepted where noted; torch versions
keep gradients.
"""

from __future__ import annotations

import numpy as np
import torch


def arc_length(points: np.ndarray | torch.Tensor) -> np.ndarray | float | torch.Tensor:
    """Polyline length: (N, 2) -> float, or batched (..., N, 2) -> (...,) (numpy/torch).

    Units are the points' own (m or px)."""
    if isinstance(points, torch.Tensor):
        return torch.linalg.norm(points[..., 1:, :] - points[..., :-1, :], dim=-1).sum(-1)
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-1] != 2:
        raise ValueError(f"points must have shape (..., N, 2), got {arr.shape}")
    out = np.linalg.norm(np.diff(arr, axis=-2), axis=-1).sum(-1)
    return float(out) if out.ndim == 0 else out


def polyline_length(points: np.ndarray) -> float:
    """Arc length of an (N, D) polyline of any dimension D -> float (0 for N < 2)."""
    P = np.asarray(points, dtype=np.float64)
    return float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1))) if len(P) > 1 else 0.0


def resample_by_spacing(points: np.ndarray, spacing: float, *, values: np.ndarray | None = None):
    """(N, D) polyline -> (M, D) points at equal arc-length spacing (<= spacing), ends kept.

    M = ceil(L / spacing) + 1 for length L; a zero-length polyline gives its first point (1, D).
    Repeated points are skipped. values: (N,) per-point values interpolated alongside; then
    returns ((M, D), (M,))."""
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] < 1:
        raise ValueError(f"points: expected shape (N, D), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("points: contains non-finite values")
    if not spacing > 0:
        raise ValueError("spacing: must be > 0")
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    L = s[-1]
    V = None if values is None else np.asarray(values, dtype=np.float64)
    if L <= 0:
        return P[:1].copy() if V is None else (P[:1].copy(), V[:1].copy())
    m = max(int(np.ceil(L / spacing)), 1)
    t = np.linspace(0.0, L, m + 1)
    keep = np.concatenate([[True], seg > 0])
    s_u, P_u = s[keep], P[keep]
    out = np.stack([np.interp(t, s_u, P_u[:, d]) for d in range(P.shape[1])], axis=1)
    return out if V is None else (out, np.interp(t, s_u, V[keep]))


def resample_by_count(points: np.ndarray, n: int) -> np.ndarray:
    """Equal-arc-length resampling to n nodes: (N, 2) -> (n, 2), both ends kept.

    Repeated points (segments <= 1e-12) are dropped first; the polyline must span a non-zero
    length (N >= 2, n >= 2)."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 2:
        raise ValueError(f"points must have shape (N>=2, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("points must be finite")
    if n < 2:
        raise ValueError(f"n must be >= 2, got {n}")
    seg = np.linalg.norm(np.diff(arr, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-12])  # drop repeated points
    arr = arr[keep]
    if arr.shape[0] < 2:
        raise ValueError("points must span a non-zero length")
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(arr, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, arr[:, 0]), np.interp(t, s, arr[:, 1])], axis=1)


def resample_by_count_torch(points: torch.Tensor, n: int) -> torch.Tensor:
    """Batched equal-arc-length resampling: (B, N, 2) -> (B, n, 2) (differentiable a.e.)."""
    if points.ndim != 3 or points.shape[-1] != 2 or points.shape[1] < 2:
        raise ValueError(f"points must have shape (B, N>=2, 2), got {tuple(points.shape)}")
    seg = torch.linalg.norm(points[:, 1:] - points[:, :-1], dim=-1)
    s = torch.cat([torch.zeros_like(seg[:, :1]), torch.cumsum(seg, dim=1)], dim=1)  # (B, N)
    t = torch.linspace(0.0, 1.0, n, dtype=points.dtype, device=points.device)[None] * s[:, -1:]
    idx = torch.searchsorted(s.contiguous(), t.contiguous(), right=True).clamp(
        1, points.shape[1] - 1
    )
    s0 = torch.gather(s, 1, idx - 1)
    s1 = torch.gather(s, 1, idx)
    w = ((t - s0) / (s1 - s0).clamp_min(1e-12)).clamp(0.0, 1.0)[..., None]
    p0 = torch.gather(points, 1, (idx - 1)[..., None].expand(-1, -1, 2))
    p1 = torch.gather(points, 1, idx[..., None].expand(-1, -1, 2))
    return p0 + w * (p1 - p0)


def polyline_tangents(points: np.ndarray) -> np.ndarray:
    """(K, 2) polyline -> (K, 2) unit tangents (central differences); (0, 1) for K < 2."""
    uv = np.asarray(points, float)
    if len(uv) < 2:
        return np.tile([[0.0, 1.0]], (len(uv), 1))
    d = np.gradient(uv, axis=0)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.maximum(n, 1e-9)
