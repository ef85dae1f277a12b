"""Rendering helpers for synthetic DLO scenes: table texture, tube shading, coverage GT.

Independent of workers/labeling/masks.py on purpose (the GT must not share its code):
projection through cv2.projectPoints, coverage by 4x4 supersampling of the distance to the
projected centreline."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree


def smooth_noise(
    rng: np.random.Generator,
    shape: tuple[int, int],
    scales: tuple[int, ...],
    weights: tuple[float, ...] | None = None,
) -> np.ndarray:
    """Multi-octave value noise in [0, 1], (H, W) float32."""
    H, W = shape
    out = np.zeros((H, W), np.float32)
    weights = weights or tuple(1.0 for _ in scales)
    for s, w in zip(scales, weights, strict=True):
        small = rng.random((max(2, H // s), max(2, W // s))).astype(np.float32)
        out += w * cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)
    out -= out.min()
    return out / max(float(out.max()), 1e-6)


def table_texture(rng: np.random.Generator, size_px: int, res_m: float) -> np.ndarray:
    """(S, S, 3) uint8 table texture: wood or noise, clutter blobs, distractor strokes."""
    S = size_px
    kind = rng.integers(0, 3)
    base = rng.uniform(60, 200, 3)
    if kind == 0:  # wood grain
        n = smooth_noise(rng, (S, S), (256, 64, 16))
        yy = np.arange(S, dtype=np.float32)[:, None]
        ang = rng.uniform(0, np.pi)
        xx = np.arange(S, dtype=np.float32)[None, :]
        coord = np.cos(ang) * xx + np.sin(ang) * yy
        g = 0.5 + 0.5 * np.sin(coord * rng.uniform(0.05, 0.15) + 12 * n)
        tex = base[None, None, :] * (0.75 + 0.35 * g[..., None])
    elif kind == 1:  # mottled noise
        n = smooth_noise(rng, (S, S), (128, 32, 8, 2), (1.0, 0.6, 0.3, 0.15))
        tex = base[None, None, :] * (0.6 + 0.7 * n[..., None])
    else:  # two-colour patches
        n = smooth_noise(rng, (S, S), (300, 80))
        other = rng.uniform(40, 220, 3)
        a = np.clip((n - 0.5) * 6 + 0.5, 0, 1)[..., None]
        tex = base * a + other * (1 - a)
    tex = np.clip(tex, 0, 255).astype(np.uint8)
    # clutter blobs
    for _ in range(rng.integers(3, 10)):
        c = tuple(int(x) for x in rng.integers(0, S, 2))
        ax = tuple(int(x) for x in rng.uniform(0.01, 0.06, 2) / res_m)
        col = tuple(int(x) for x in rng.uniform(0, 255, 3))
        cv2.ellipse(tex, c, ax, float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
    # distractor strokes (thin lines, curves of other colours)
    for _ in range(rng.integers(4, 14)):
        n_pts = rng.integers(2, 6)
        p0 = rng.uniform(0, S, 2)
        pts = [p0]
        for _ in range(n_pts - 1):
            pts.append(pts[-1] + rng.normal(0, 0.08 / res_m, 2))
        pts = np.array(pts)
        if len(pts) > 2:
            t = np.linspace(0, 1, len(pts))
            tt = np.linspace(0, 1, 50)
            pts = np.stack([np.interp(tt, t, pts[:, 0]), np.interp(tt, t, pts[:, 1])], 1)
            pts = cv2.GaussianBlur(pts.reshape(-1, 1, 2).astype(np.float32), (1, 9), 0).reshape(
                -1, 2
            )
        col = tuple(int(x) for x in rng.uniform(0, 255, 3))
        th = int(rng.integers(1, 4))
        cv2.polylines(
            tex,
            [np.round(pts * 16).astype(np.int32).reshape(-1, 1, 2)],
            False,
            col,
            th,
            cv2.LINE_AA,
            4,
        )
    return tex


def max_undistorted_radius(dist: np.ndarray, limit: float = 3.0) -> float:
    """Largest normalised radius up to which the radial distortion stays monotonic."""
    k1, k2, _, _, k3 = dist
    r = np.linspace(0, limit, 3001)
    deriv = 1 + 3 * k1 * r**2 + 5 * k2 * r**4 + 7 * k3 * r**6
    bad = np.flatnonzero(deriv <= 0.05)
    return float(r[bad[0]]) if bad.size else limit


def cv_project(P_cam: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) px with cv2.projectPoints."""
    if len(P_cam) == 0:
        return np.zeros((0, 2))
    uv, _ = cv2.projectPoints(
        P_cam.reshape(-1, 1, 3).astype(np.float64), np.zeros(3), np.zeros(3), K, dist
    )
    return uv.reshape(-1, 2)


class DloRaster:
    """Per-pixel geometry of one projected tube: coverage, signed cross-section coord, depth."""

    __slots__ = ("pix_v", "pix_u", "coverage", "sigma", "depth", "along")

    def __init__(self, *, pix_v, pix_u, coverage, sigma, depth, along):
        self.pix_v, self.pix_u = pix_v, pix_u
        self.coverage, self.sigma, self.depth, self.along = coverage, sigma, depth, along


_SUB = (np.arange(4) + 0.5) / 4 - 0.5  # 4x4 supersampling offsets


def raster_tube(
    C_cam: np.ndarray, radius_m: float, K: np.ndarray, dist: np.ndarray, shape: tuple[int, int]
) -> list[DloRaster]:
    """Rasterise a camera-frame tube centreline (N, 3) m into per-run pixel lists."""
    H, W = shape
    z = C_cam[:, 2]
    rmax = max_undistorted_radius(dist) * 0.95
    with np.errstate(invalid="ignore", divide="ignore"):
        rn = np.hypot(C_cam[:, 0] / z, C_cam[:, 1] / z)
    ok = (z > 0.02) & (rn < rmax)
    uv = np.full((len(C_cam), 2), np.nan)
    uv[ok] = cv_project(C_cam[ok], K, dist)
    margin = 60
    ok &= (
        (uv[:, 0] > -margin)
        & (uv[:, 0] < W + margin)
        & (uv[:, 1] > -margin)
        & (uv[:, 1] < H + margin)
    )
    # projected radius from a border point perpendicular to the tangent and the viewing ray
    tng = np.gradient(C_cam, axis=0)
    n = np.cross(tng, C_cam)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    rad_px = np.full(len(C_cam), np.nan)
    if ok.any():
        uvb = cv_project(C_cam[ok] + radius_m * n[ok], K, dist)
        rad_px[ok] = np.linalg.norm(uvb - uv[ok], axis=1)
    out = []
    d = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
    for s, e in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True):
        if e - s < 2:
            continue
        U, R, Z = uv[s:e], rad_px[s:e], z[s:e]
        # densify to <= 0.3 px spacing
        seg = np.linalg.norm(np.diff(U, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        m = int(np.ceil(arc[-1] / 0.3)) + 1
        t = np.linspace(0, arc[-1], m)
        D = np.stack([np.interp(t, arc, U[:, 0]), np.interp(t, arc, U[:, 1])], 1)
        Rd, Zd = np.interp(t, arc, R), np.interp(t, arc, Z)
        Td = np.gradient(D, axis=0)
        Td /= np.maximum(np.linalg.norm(Td, axis=1, keepdims=True), 1e-12)
        r_hi = float(Rd.max())
        band = np.zeros((H, W), np.uint8)
        cv2.polylines(
            band,
            [np.round(D[::4] * 16).astype(np.int32).reshape(-1, 1, 2)],
            False,
            1,
            int(np.ceil(2 * r_hi)) + 4,
            cv2.LINE_8,
            4,
        )
        pv, pu = np.nonzero(band)
        if len(pv) == 0:
            continue
        q = np.stack([pu, pv], 1).astype(np.float64)
        tree = cKDTree(D)
        dd, ii = tree.query(q, k=1)
        rr = Rd[ii]
        cov = (dd <= rr).astype(np.float32)
        partial = np.abs(dd - rr) < 0.75
        if partial.any():
            qp = q[partial]
            sub = (qp[:, None, None, :] + np.stack(np.meshgrid(_SUB, _SUB), -1)[None]).reshape(
                -1, 2
            )
            ds, js = tree.query(sub, k=1)
            cov[partial] = (ds <= Rd[js]).reshape(-1, 16).mean(1)
        keep = cov > 0
        pv, pu, cov, dd, ii = pv[keep], pu[keep], cov[keep], dd[keep], ii[keep]
        off = q[keep] - D[ii]
        side = np.sign(Td[ii, 0] * off[:, 1] - Td[ii, 1] * off[:, 0])
        sigma = np.clip(side * dd / np.maximum(Rd[ii], 1e-6), -1, 1)
        depth = Zd[ii] - radius_m * np.sqrt(np.clip(1 - sigma**2, 0, 1))
        out.append(
            DloRaster(
                pix_v=pv,
                pix_u=pu,
                coverage=cov,
                sigma=sigma.astype(np.float32),
                depth=depth,
                along=t[ii],
            )
        )
    return out
