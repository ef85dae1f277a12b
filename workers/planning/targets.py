"""Target shapes I, L, S, U of a given length (16 nodes, centred at a point, rotated)."""

from __future__ import annotations

import math

import numpy as np

from models.polylines import resample_by_count

SHAPES = ("I", "L", "S", "U")


def _raw(kind: str, length: float) -> np.ndarray:
    """Dense (M, 2) polyline of arc length ~`length`, not yet centred."""
    t = np.linspace(0.0, 1.0, 2001)
    if kind == "I":
        pts = np.stack([t, 0 * t], axis=1)
    elif kind == "L":  # two legs joined by a quarter circle of radius length/8
        r = 0.125
        leg = (1.0 - math.pi * r / 2) / 2
        s = t
        pts = []
        for v in s:
            if v <= leg:
                pts.append((v, 0.0))
            elif v <= leg + math.pi * r / 2:
                a = (v - leg) / r
                pts.append((leg + r * math.sin(a), r - r * math.cos(a)))
            else:
                pts.append((leg + r, r + (v - leg - math.pi * r / 2)))
        pts = np.array(pts)
    elif kind == "S":  # one period of a sine, amplitude 0.12 of its span
        pts = np.stack([t, 0.12 * np.sin(2 * math.pi * t)], axis=1)
    elif kind == "U":  # two legs of 1/4 and a half circle of 1/2 of the length
        r = 0.5 / math.pi
        pts = []
        for v in t:
            if v <= 0.25:
                pts.append((0.25 - v, 0.0))
            elif v <= 0.75:
                a = (v - 0.25) / r
                pts.append((-r * math.sin(a), r - r * math.cos(a)))
            else:
                pts.append((v - 0.75, 2 * r))
        pts = np.array(pts)
    else:
        raise ValueError(f"kind: expected one of {SHAPES}, got {kind!r}")
    L = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    return pts * (length / L)


def target_shape(
    kind: str,
    length: float,
    *,
    centre: tuple[float, float] = (0.0, 0.0),
    angle: float = 0.0,
    n_nodes: int = 16,
) -> np.ndarray:
    """kind in I, L, S, U; length m -> (n_nodes, 2) m.

    Node centroid at `centre`, rotated `angle`.
    """
    if not (0.05 <= length <= 2.0):
        raise ValueError(f"length: {length} m out of range")
    nodes = resample_by_count(_raw(kind, length), n_nodes)
    nodes = nodes - nodes.mean(axis=0)
    c, s = math.cos(angle), math.sin(angle)
    nodes = nodes @ np.array([[c, s], [-s, c]])
    if nodes[0, 0] > nodes[-1, 0]:
        nodes = nodes[::-1]
    return nodes + np.asarray(centre, dtype=np.float64)
