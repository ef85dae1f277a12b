"""Rigid transforms and camera intrinsics (CONTRACT section 1 conventions)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

ROT_TOL = 1e-4


def as_transform(T: Any, *, name: str = "T") -> np.ndarray:
    """Validate a 4x4 homogeneous rigid transform and return it as (4, 4) float64."""
    try:
        M = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric 4x4 matrix") from exc
    if M.shape != (4, 4):
        raise ValueError(f"{name}: expected shape (4, 4), got {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name}: contains non-finite values")
    if np.max(np.abs(M[3] - [0.0, 0.0, 0.0, 1.0])) > ROT_TOL:
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1]")
    R = M[:3, :3]
    if np.max(np.abs(R.T @ R - np.eye(3))) > ROT_TOL:
        raise ValueError(f"{name}: rotation is not orthonormal")
    if abs(np.linalg.det(R) - 1.0) > ROT_TOL:
        raise ValueError(f"{name}: rotation determinant is not +1")
    return M.copy()


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform (R^T, -R^T t)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build a (4, 4) transform from a (3, 3) rotation and a (3,) translation in m."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of a (3, 3) rotation matrix, in degrees."""
    c = (np.trace(np.asarray(R)[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues: (3,) axis*angle in rad -> (3, 3) rotation."""
    r = np.asarray(rotvec, dtype=np.float64).reshape(3)
    th = float(np.linalg.norm(r))
    if th < 1e-15:
        return np.eye(3)
    k = r / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * (Kx @ Kx)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points -> (N, 3)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return P @ T[:3, :3].T + T[:3, 3]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera, OpenCV 5-coefficient distortion; pixel (0,0) = centre of top-left pixel."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist_coeffs: tuple[float, float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        for fname in ("fx", "fy", "cx", "cy"):
            v = getattr(self, fname)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise ValueError(f"intrinsics.{fname}: must be a finite number")
        for fname in ("width", "height"):
            v = getattr(self, fname)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"intrinsics.{fname}: must be a positive integer")
        if self.fx <= 0:
            raise ValueError("intrinsics.fx: must be > 0 (singular K)")
        if self.fy <= 0:
            raise ValueError("intrinsics.fy: must be > 0 (singular K)")
        d = tuple(float(x) for x in self.dist_coeffs)
        if len(d) != 5 or not all(math.isfinite(x) for x in d):
            raise ValueError("intrinsics.dist: must be 5 finite numbers [k1, k2, p1, p2, k3]")
        object.__setattr__(self, "dist_coeffs", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for fname in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, fname, float(getattr(self, fname)))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Intrinsics:
        """Build from the contract JSON {"width","height","fx","fy","cx","cy","dist"?}."""
        if not isinstance(d, dict):
            raise ValueError("intrinsics: expected an object")
        for key in ("width", "height", "fx", "fy", "cx", "cy"):
            if key not in d:
                raise ValueError(f"intrinsics.{key}: missing")
        dist = d.get("dist")
        if dist is None:
            dist = [0.0] * 5
        try:
            dist = [float(x) for x in dist]
        except (TypeError, ValueError) as exc:
            raise ValueError("intrinsics.dist: must be a list of numbers") from exc
        if len(dist) != 5:
            raise ValueError("intrinsics.dist: must have 5 entries [k1, k2, p1, p2, k3]")
        w, h = d["width"], d["height"]
        for key, v in (("width", w), ("height", h)):
            if isinstance(v, float) and v.is_integer():
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"intrinsics.{key}: must be a positive integer")
        for key in ("fx", "fy", "cx", "cy"):
            v = d[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"intrinsics.{key}: must be a number")
        if not (isinstance(w, int) or float(w).is_integer()):
            raise ValueError("intrinsics.width: must be an integer")
        return cls(
            int(w),
            int(h),
            float(d["fx"]),
            float(d["fy"]),
            float(d["cx"]),
            float(d["cy"]),
            tuple(dist),
        )  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, Any]:
        """Contract JSON form."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "dist": list(self.dist_coeffs),
        }

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """(5,) distortion coefficients [k1, k2, p1, p2, k3]."""
        return np.array(self.dist_coeffs, dtype=np.float64)

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (H, W)."""
        return (self.height, self.width)

    def scaled(self, s: float) -> Intrinsics:
        """Intrinsics of the image resized by factor s (pixel-centre convention kept)."""
        return Intrinsics(
            int(round(self.width * s)),
            int(round(self.height * s)),
            self.fx * s,
            self.fy * s,
            (self.cx + 0.5) * s - 0.5,
            (self.cy + 0.5) * s - 0.5,
            self.dist_coeffs,
        )


def as_intrinsics(intrinsics: Intrinsics | dict[str, Any]) -> Intrinsics:
    """The one camera type: an Intrinsics as is, a contract JSON dict via Intrinsics.from_dict."""
    return intrinsics if isinstance(intrinsics, Intrinsics) else Intrinsics.from_dict(intrinsics)
