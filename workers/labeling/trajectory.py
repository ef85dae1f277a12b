"""Ellipsoidal eye-in-hand image trajectory (CONTRACT section 3, /trajectory)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workers.labeling.geometry import as_transform, invert_transform


@dataclass(frozen=True)
class TrajectoryPose:
    """One pose: camera and flange in the robot frame, (4, 4) each."""

    T_robot_camera: np.ndarray
    T_robot_flange: np.ndarray


def look_at_rotation(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 3) R_robot_camera: z toward target, x = normalize(z x [0,0,1]) ([1,0,0] if vertical)."""
    z = np.asarray(target, float) - np.asarray(position, float)
    n = np.linalg.norm(z)
    if n < 1e-12:
        raise ValueError("position: coincides with the target")
    z = z / n
    x = np.cross(z, [0.0, 0.0, 1.0])
    nx = np.linalg.norm(x)
    x = np.array([1.0, 0.0, 0.0]) if nx < 1e-9 else x / nx
    if nx < 1e-9:
        # make x exactly orthogonal to z (z is +-[0,0,1] here)
        x = x - z * (x @ z)
        x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def ellipsoid_trajectory(
    center: np.ndarray,
    axes: np.ndarray,
    zenith: tuple[float, float],
    azimuth: tuple[float, float],
    count: int,
    *,
    T_flange_camera: np.ndarray | None = None,
) -> list[TrajectoryPose]:
    """Poses on x=a sin(zen) sin(az)+x0, y=-b sin(zen) cos(az)+y0, z=c cos(zen)+z0 (m, rad)."""
    c0 = np.asarray(center, dtype=np.float64).reshape(-1)
    ax = np.asarray(axes, dtype=np.float64).reshape(-1)
    if c0.shape != (3,) or not np.all(np.isfinite(c0)):
        raise ValueError("center: expected 3 finite numbers")
    if ax.shape != (3,) or not np.all(np.isfinite(ax)):
        raise ValueError("axes: expected 3 finite numbers")
    zen = np.asarray(zenith, dtype=np.float64).reshape(-1)
    azi = np.asarray(azimuth, dtype=np.float64).reshape(-1)
    if zen.shape != (2,) or not np.all(np.isfinite(zen)):
        raise ValueError("zenith: expected [start, end]")
    if azi.shape != (2,) or not np.all(np.isfinite(azi)):
        raise ValueError("azimuth: expected [start, end]")
    if isinstance(count, bool) or int(count) != count or count < 1:
        raise ValueError("count: must be a positive integer")
    count = int(count)
    X = (
        np.eye(4)
        if T_flange_camera is None
        else as_transform(T_flange_camera, name="T_flange_camera")
    )
    X_inv = invert_transform(X)
    a, b, c = ax
    poses = []
    for i in range(count):
        t = 0.0 if count == 1 else i / (count - 1)
        th = zen[0] + t * (zen[1] - zen[0])
        ph = azi[0] + t * (azi[1] - azi[0])
        p = np.array(
            [
                a * np.sin(th) * np.sin(ph) + c0[0],
                -b * np.sin(th) * np.cos(ph) + c0[1],
                c * np.cos(th) + c0[2],
            ]
        )
        T = np.eye(4)
        T[:3, :3] = look_at_rotation(p, c0)
        T[:3, 3] = p
        poses.append(TrajectoryPose(T, T @ X_inv))
    return poses
