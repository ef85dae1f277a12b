"""Calibration: rigid point-set fit (tracker->robot), camera intrinsics, hand-eye."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from workers.labeling.geometry import (
    Intrinsics,
    as_transform,
    invert_transform,
    make_transform,
    rotation_angle_deg,
)


@dataclass(frozen=True)
class RigidFit:
    """Result of fit_rigid: p_dst = T_dst_src @ p_src, rms residual in m."""

    T_dst_src: np.ndarray
    rms_error_m: float


def _points(a: object, name: str) -> np.ndarray:
    try:
        P = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric (N, 3) array") from exc
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name}: contains non-finite values")
    return P


def fit_rigid(points_src: np.ndarray, points_dst: np.ndarray) -> RigidFit:
    """Least-squares rigid transform (Kabsch, no scale): (N,3) m, (N,3) m -> T_dst_src, rms m."""
    A = _points(points_src, "points_src")
    B = _points(points_dst, "points_dst")
    if A.shape != B.shape:
        raise ValueError(f"points_dst: shape {B.shape} differs from points_src's {A.shape}")
    if A.shape[0] < 3:
        raise ValueError(f"points_src: need at least 3 point pairs, got {A.shape[0]}")
    ca, cb = A.mean(0), B.mean(0)
    A0, B0 = A - ca, B - cb
    scale = max(np.abs(A0).max(), np.abs(B0).max(), 1e-300)
    for P, name in ((A0, "points_src"), (B0, "points_dst")):
        s = np.linalg.svd(P, compute_uv=False)
        if s[0] <= 1e-9 or s[1] <= 1e-6 * max(s[0], 1e-12) or s[1] < 1e-9 * max(1.0, scale):
            raise ValueError(f"{name}: points are collinear or coincident (degenerate)")
    H = A0.T @ B0
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    R = Vt.T @ D @ U.T
    t = cb - R @ ca
    T = make_transform(R, t)
    res = (A @ R.T + t) - B
    rms = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    return RigidFit(T, rms)


@dataclass(frozen=True)
class BoardSpec:
    """Checkerboard: inner-corner grid (cols, rows) and square size in m; board z = 0."""

    cols: int
    rows: int
    square_m: float

    def object_points(self) -> np.ndarray:
        """(cols*rows, 3) m inner-corner coordinates in the board frame, row-major."""
        if self.cols < 2 or self.rows < 2 or not self.square_m > 0:
            raise ValueError("board: need cols, rows >= 2 and square_m > 0")
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        pts = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * self.square_m
        return pts.astype(np.float64)


@dataclass(frozen=True)
class IntrinsicsCalibration:
    """Result of calibrate_intrinsics; T_camera_board per view, reprojection RMS in px."""

    intrinsics: Intrinsics
    rms_px: float
    T_camera_board: list[np.ndarray]


def calibrate_intrinsics(
    corners_px: Sequence[np.ndarray],
    board: BoardSpec,
    image_size: tuple[int, int],
    *,
    fix_k3: bool = True,
) -> IntrinsicsCalibration:
    """cv2.calibrateCamera on per-view (cols*rows, 2) px corner detections; image_size = (W, H)."""
    obj = board.object_points().astype(np.float32)
    if len(corners_px) < 3:
        raise ValueError("corners_px: need at least 3 views")
    img_pts = []
    for k, c in enumerate(corners_px):
        c = np.asarray(c, dtype=np.float64)
        if c.shape != (obj.shape[0], 2) or not np.all(np.isfinite(c)):
            raise ValueError(f"corners_px[{k}]: expected finite shape ({obj.shape[0]}, 2)")
        img_pts.append(c.astype(np.float32).reshape(-1, 1, 2))
    W, H = int(image_size[0]), int(image_size[1])
    if W <= 0 or H <= 0:
        raise ValueError("image_size: must be positive (W, H)")
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    try:
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            [obj] * len(img_pts), img_pts, (W, H), None, None, flags=flags
        )
    except cv2.error as exc:
        raise ValueError(
            f"corners_px: calibration failed ({exc.msg if hasattr(exc, 'msg') else exc})"
        ) from exc
    d = np.zeros(5)
    d[: min(5, dist.size)] = dist.ravel()[:5]
    intr = Intrinsics(
        W,
        H,
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        tuple(float(x) for x in d),
    )  # type: ignore[arg-type]
    poses = [
        make_transform(cv2.Rodrigues(r)[0], t.ravel()) for r, t in zip(rvecs, tvecs, strict=True)
    ]
    return IntrinsicsCalibration(intr, float(rms), poses)


MIN_BOARD_CORNERS = 3  # inner corners a side OpenCV's chessboard detector needs at least


def find_board_corners(gray: np.ndarray, board: BoardSpec) -> np.ndarray | None:
    """The board's inner corners in a photo, or None where no whole board is found.

    gray: (H, W) uint8. Returns (cols*rows, 2) px, sub-pixel refined, in OpenCV's detection
    order (row by row, as BoardSpec.object_points; the board's symmetry may start it at the far
    corner, which calibration does not mind: the board pose turns with it)."""
    if gray.ndim != 2:
        raise ValueError(f"gray: expected an (H, W) image, got shape {gray.shape}")
    if min(board.cols, board.rows) < MIN_BOARD_CORNERS:  # the detector raises on smaller
        raise ValueError(f"board: finding corners needs cols, rows >= {MIN_BOARD_CORNERS}")
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=flags)
    if not found or corners is None or len(corners) != board.cols * board.rows:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    refined = cv2.cornerSubPix(gray, corners.astype(np.float32), (5, 5), (-1, -1), criteria)
    return refined.reshape(-1, 2).astype(np.float64)


def view_reprojection_rms(
    corners_px: Sequence[np.ndarray], board: BoardSpec, calib: IntrinsicsCalibration
) -> list[float]:
    """Each view's RMS distance (px) between its detected corners ((N, 2) px each) and the
    board's corners projected with the calibrated intrinsics and that view's board pose."""
    obj = board.object_points()
    intr = calib.intrinsics
    out = []
    for c, T in zip(corners_px, calib.T_camera_board, strict=True):
        rvec = cv2.Rodrigues(np.asarray(T)[:3, :3])[0]
        uv, _ = cv2.projectPoints(obj, rvec, np.asarray(T)[:3, 3], intr.K, intr.dist)
        d = uv.reshape(-1, 2) - np.asarray(c, dtype=np.float64)
        out.append(float(np.sqrt(np.mean(np.sum(d**2, axis=1)))))
    return out


@dataclass(frozen=True)
class HandEyeCalibration:
    """Result of calibrate_hand_eye: T_flange_camera, T_robot_board and residuals."""

    T_flange_camera: np.ndarray
    T_robot_board: np.ndarray
    rotation_error_deg: float
    translation_error_m: float
    reprojection_rms_px: float | None


def _rotates_about_two_axes(
    rotations: Sequence[np.ndarray], *, min_angle_deg: float = 2.0, min_between_deg: float = 5.0
) -> bool:
    """Whether the rotations relative to the first of `rotations` (those of >= min_angle_deg)
    turn about two axes at least min_between_deg apart: what hand-eye calibration needs. (Were
    they all about one axis, so would every pair's relative rotation be.)"""
    axes = []
    R0 = np.asarray(rotations[0])
    for R in rotations[1:]:
        rv = cv2.Rodrigues(R0.T @ np.asarray(R))[0].ravel()
        angle = float(np.linalg.norm(rv))
        if np.degrees(angle) >= min_angle_deg:
            axes.append(rv / angle)
    if len(axes) < 2:
        return False
    # all axes parallel (up to sign) iff all are parallel to one of them
    cross = np.linalg.norm(np.cross(axes[0], np.array(axes[1:])), axis=1)
    return bool(cross.max() >= np.sin(np.radians(min_between_deg)))


def calibrate_hand_eye(
    T_robot_flange: Sequence[np.ndarray],
    T_camera_board: Sequence[np.ndarray],
    *,
    method: int = cv2.CALIB_HAND_EYE_TSAI,
    board_points: np.ndarray | None = None,
    corners_px: Sequence[np.ndarray] | None = None,
    intrinsics: Intrinsics | None = None,
) -> HandEyeCalibration:
    """Eye-in-hand cv2.calibrateHandEye -> T_flange_camera; residuals are the spread of the
    implied T_robot_board over views (mean rot deg, mean trans m), optional reprojection px."""
    if len(T_robot_flange) != len(T_camera_board):
        raise ValueError("T_robot_flange and T_camera_board: lengths differ")
    if len(T_robot_flange) < 3:
        raise ValueError("T_robot_flange: need at least 3 poses")
    Tf = [as_transform(T, name=f"T_robot_flange[{k}]") for k, T in enumerate(T_robot_flange)]
    Tc = [as_transform(T, name=f"T_camera_board[{k}]") for k, T in enumerate(T_camera_board)]
    if not _rotates_about_two_axes([T[:3, :3] for T in Tf]):
        # AX = XB leaves X undetermined (OpenCV only logs this and returns a guess)
        raise ValueError(
            "T_robot_flange: the robot's motions between the views must include rotations "
            "about at least two different axes (of 2 degrees or more)"
        )
    try:
        R, t = cv2.calibrateHandEye(
            [T[:3, :3] for T in Tf],
            [T[:3, 3].reshape(3, 1) for T in Tf],
            [T[:3, :3] for T in Tc],
            [T[:3, 3].reshape(3, 1) for T in Tc],
            method=method,
        )
    except cv2.error as exc:
        raise ValueError(f"T_camera_board: hand-eye calibration failed ({exc})") from exc
    X = make_transform(R, t.ravel())
    boards = [Tf[k] @ X @ Tc[k] for k in range(len(Tf))]
    # mean board pose: average translation, chordal mean rotation
    tm = np.mean([B[:3, 3] for B in boards], axis=0)
    U, _, Vt = np.linalg.svd(np.sum([B[:3, :3] for B in boards], axis=0))
    Rm = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    Tb = make_transform(Rm, tm)
    rot_err = float(np.mean([rotation_angle_deg(Rm.T @ B[:3, :3]) for B in boards]))
    tr_err = float(np.mean([np.linalg.norm(B[:3, 3] - tm) for B in boards]))
    rep = None
    if board_points is not None and corners_px is not None and intrinsics is not None:
        from workers.labeling.projection import project_points

        errs = []
        for k in range(len(Tf)):
            T_robot_camera = Tf[k] @ X
            pts_robot = (Tb[:3, :3] @ np.asarray(board_points, float).T).T + Tb[:3, 3]
            uv, _ = project_points(pts_robot, T_robot_camera, intrinsics)
            errs.append(np.sum((uv - np.asarray(corners_px[k], float).reshape(-1, 2)) ** 2, axis=1))
        rep = float(np.sqrt(np.nanmean(np.concatenate(errs))))
    return HandEyeCalibration(X, Tb, rot_err, tr_err, rep)


__all__ = [
    "RigidFit",
    "fit_rigid",
    "BoardSpec",
    "IntrinsicsCalibration",
    "calibrate_intrinsics",
    "HandEyeCalibration",
    "calibrate_hand_eye",
    "invert_transform",
]
