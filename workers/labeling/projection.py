"""Projection of robot-frame points into raw (distorted) images, OpenCV model."""

from __future__ import annotations

import functools

import numpy as np

from workers.labeling.geometry import Intrinsics, invert_transform


def distort_normalized(
    xn: np.ndarray, yn: np.ndarray, dist: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV 5-coefficient distortion of normalised coordinates."""
    k1, k2, p1, p2, k3 = dist
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    return xd, yd


def camera_points(points_robot: np.ndarray, T_robot_camera: np.ndarray) -> np.ndarray:
    """(N, 3) robot-frame m -> (N, 3) camera-frame m."""
    P = np.asarray(points_robot, dtype=np.float64).reshape(-1, 3)
    T = invert_transform(T_robot_camera)
    return P @ T[:3, :3].T + T[:3, 3]


def project_camera_points(Pc: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) camera-frame m -> (uv (N, 2) px, depth (N,) m); depth <= 0 -> NaN uv."""
    Pc = np.asarray(Pc, dtype=np.float64).reshape(-1, 3)
    z = Pc[:, 2].copy()
    ok = z > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = np.where(ok, Pc[:, 0] / np.where(ok, z, 1.0), np.nan)
        yn = np.where(ok, Pc[:, 1] / np.where(ok, z, 1.0), np.nan)
    xd, yd = distort_normalized(xn, yn, intr.dist)
    uv = np.stack([intr.fx * xd + intr.cx, intr.fy * yd + intr.cy], axis=1)
    return uv, z


def project_points(
    points_robot: np.ndarray, T_robot_camera: np.ndarray, intr: Intrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) robot m -> (uv (N, 2) px, depth (N,) m) as cv2.projectPoints; depth<=0 -> NaN uv."""
    P = np.asarray(points_robot, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points_robot: expected shape (N, 3), got {P.shape}")
    return project_camera_points(camera_points(P, T_robot_camera), intr)


def fov_limits(
    intr: Intrinsics, *, margin_px: float = 0.0, slack: float = 1.15
) -> tuple[float, float, float, float]:
    """Box (xmin, xmax, ymin, ymax) of normalised coords that can reach the image (cached)."""
    return _fov_limits(intr, float(margin_px), float(slack))


@functools.lru_cache(maxsize=256)
def _fov_limits(
    intr: Intrinsics, margin_px: float, slack: float
) -> tuple[float, float, float, float]:
    """Box (xmin, xmax, ymin, ymax) of normalised coords that can reach the image.

    Found by undistorting a dense image-border sampling (cv2.undistortPoints) and enlarging by
    `slack`; used to drop far-out-of-view points that strong distortion folds back in."""
    import cv2

    W, H = intr.width, intr.height
    m = margin_px
    us = np.linspace(-m, W - 1 + m, 64)
    vs = np.linspace(-m, H - 1 + m, 64)
    border = np.concatenate(
        [
            np.stack([us, np.full_like(us, -m)], 1),
            np.stack([us, np.full_like(us, H - 1 + m)], 1),
            np.stack([np.full_like(vs, -m), vs], 1),
            np.stack([np.full_like(vs, W - 1 + m), vs], 1),
        ]
    )
    if np.any(intr.dist != 0):
        und = cv2.undistortPoints(
            border.reshape(-1, 1, 2),
            intr.K,
            intr.dist,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9),
        )
        und = und.reshape(-1, 2)
    else:
        und = np.stack([(border[:, 0] - intr.cx) / intr.fx, (border[:, 1] - intr.cy) / intr.fy], 1)
    xmin, xmax = und[:, 0].min(), und[:, 0].max()
    ymin, ymax = und[:, 1].min(), und[:, 1].max()
    cxn, cyn = (xmin + xmax) / 2, (ymin + ymax) / 2
    hx, hy = (xmax - xmin) / 2 * slack, (ymax - ymin) / 2 * slack
    return (cxn - hx, cxn + hx, cyn - hy, cyn + hy)


@functools.lru_cache(maxsize=256)
def monotonic_radius(dist: tuple[float, ...], limit: float = 4.0) -> float:
    """Largest normalised radius up to which r * (1 + k1 r^2 + k2 r^4 + k3 r^6) increases."""
    k1, k2, _, _, k3 = dist
    r = np.linspace(0.0, limit, 4001)
    deriv = 1 + 3 * k1 * r**2 + 5 * k2 * r**4 + 7 * k3 * r**6
    bad = np.flatnonzero(deriv <= 0)
    return float(r[bad[0]]) if bad.size else np.inf


def in_view_mask(
    points_camera: np.ndarray,
    intr: Intrinsics,
    *,
    margin_px: float = 0.0,
    fov: tuple[float, float, float, float] | None = None,
) -> np.ndarray:
    """(N, 3) camera m -> (N,) bool: in front, normalised coords inside the (enlarged) FOV,
    and distorted pixel inside the image (+ margin)."""
    Pc = np.asarray(points_camera, dtype=np.float64).reshape(-1, 3)
    uv, z = project_camera_points(Pc, intr)
    xmin, xmax, ymin, ymax = fov if fov is not None else fov_limits(intr, margin_px=margin_px)
    with np.errstate(invalid="ignore", divide="ignore"):
        xn = Pc[:, 0] / z
        yn = Pc[:, 1] / z
        ok = (z > 0) & (xn >= xmin) & (xn <= xmax) & (yn >= ymin) & (yn <= ymax)
        ok &= np.hypot(xn, yn) < monotonic_radius(intr.dist_coeffs)
        ok &= (uv[:, 0] >= -0.5 - margin_px) & (uv[:, 0] <= intr.width - 0.5 + margin_px)
        ok &= (uv[:, 1] >= -0.5 - margin_px) & (uv[:, 1] <= intr.height - 0.5 + margin_px)
    return ok


def runs_from_mask(ok: np.ndarray) -> list[np.ndarray]:
    """(N,) bool -> list of index arrays of maximal runs of consecutive True."""
    ok = np.asarray(ok, dtype=bool).reshape(-1)
    if ok.size == 0:
        return []
    d = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    return [np.arange(s, e) for s, e in zip(starts, ends, strict=True)]


def visible_runs(
    uv: np.ndarray,
    depth: np.ndarray,
    intr: Intrinsics,
    *,
    margin_px: float = 0.0,
    points_camera: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Index runs of consecutive points in front of the camera and inside the image (+margin).

    uv (N, 2) px, depth (N,) m. If points_camera (N, 3) is given, points whose normalised
    coordinates lie far outside the FOV (folded back by distortion) are dropped too; without it
    the normalised coords are recovered by undistorting uv, which cannot detect folding, so
    pass points_camera when the lens is strongly distorted."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    depth = np.asarray(depth, dtype=np.float64).reshape(-1)
    if depth.shape[0] != uv.shape[0]:
        raise ValueError("depth: length differs from uv")
    if points_camera is not None:
        ok = in_view_mask(points_camera, intr, margin_px=margin_px)
    else:
        with np.errstate(invalid="ignore"):
            ok = (depth > 0) & np.all(np.isfinite(uv), axis=1)
            ok &= (uv[:, 0] >= -0.5 - margin_px) & (uv[:, 0] <= intr.width - 0.5 + margin_px)
            ok &= (uv[:, 1] >= -0.5 - margin_px) & (uv[:, 1] <= intr.height - 0.5 + margin_px)
    return runs_from_mask(ok)


def project_visible(
    points_robot: np.ndarray,
    T_robot_camera: np.ndarray,
    intr: Intrinsics,
    *,
    margin_px: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """(N, 3) robot m -> uv (N, 2) px, depth (N,) m, visible index runs (FOV-fold safe)."""
    Pc = camera_points(points_robot, T_robot_camera)
    uv, z = project_camera_points(Pc, intr)
    runs = runs_from_mask(in_view_mask(Pc, intr, margin_px=margin_px))
    return uv, z, runs
