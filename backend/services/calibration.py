"""A project's calibration: T_robot_tracker, T_flange_camera and table_z (CONTRACT section 3),
set whole, or estimated from point pairs (tracker) or board views (hand-eye)."""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import field_error
from backend.orm import Project
from backend.schemas_labeling import CalibrationSet, HandEyeRequest, TrackerCalibrationRequest
from backend.services.cameras import camera_intrinsics, get_camera
from backend.services.common import check_version, commit_versioned, expected_version, value_error
from workers.labeling.calibration import fit_rigid
from workers.labeling.geometry import as_transform

IDENTITY = np.eye(4).tolist()

_V = TypeVar("_V")


def checked_matrix(value: Any, name: str) -> list[list[float]]:
    """A 4x4 rigid transform as a list of rows; 422 naming `name` otherwise."""
    try:
        return as_transform(value, name=name).tolist()
    except ValueError as exc:
        raise value_error(exc) from exc


def calibration_of(project: Project) -> dict[str, Any]:
    """The stored calibration with defaults filled in, and its version: the project row's (a
    PUT with If-Match checks it; any change to the project row bumps it)."""
    return {
        "T_robot_tracker": project.T_robot_tracker or IDENTITY,
        "T_flange_camera": project.T_flange_camera or IDENTITY,
        "table_z": float(project.table_z or 0.0),
        "info": project.calibration_info or {},
        "version": project.version,
    }


def set_calibration(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    body: CalibrationSet,
    if_match: str | None = None,
) -> dict[str, Any]:
    """Replace the whole calibration (left-out fields reset to identity / 0); with If-Match
    or the body's `version`, only while the project is at that version (409 otherwise). The
    fit figures of a transform sent back unchanged stay in `info` (setting the table height
    keeps the tracker fit's RMS); those of a changed one go."""
    expected = expected_version(if_match, body.version)
    project = get_project_for(session, principal, project_id, write=True)
    check_version(project, expected)
    before = calibration_of(project)
    project.T_robot_tracker = checked_matrix(
        body.T_robot_tracker if body.T_robot_tracker is not None else IDENTITY, "T_robot_tracker"
    )
    project.T_flange_camera = checked_matrix(
        body.T_flange_camera if body.T_flange_camera is not None else IDENTITY, "T_flange_camera"
    )
    if not np.isfinite(body.table_z):
        raise field_error("table_z", "must be finite")
    project.table_z = float(body.table_z)
    project.calibration_info = {"source": "set", **_kept_fits(before, project)}
    commit_versioned(session, project)
    return calibration_of(project)


# the info key of each transform's fit figures
_FIT_OF = {"T_robot_tracker": "tracker", "T_flange_camera": "hand_eye"}


def _kept_fits(before: dict[str, Any], project: Project) -> dict[str, Any]:
    """The fit figures in `before["info"]` of each transform the project still has as it was."""
    kept = {}
    for name, key in _FIT_OF.items():
        same = np.array_equal(np.asarray(before[name]), np.asarray(getattr(project, name)))
        if same and key in before["info"]:
            kept[key] = before["info"][key]
    return kept


def estimate_tracker_calibration(
    session: Session, principal: Principal, *, project_id: int, body: TrackerCalibrationRequest
) -> dict[str, Any]:
    """Fit T_robot_tracker to point pairs (Kabsch) and store it."""
    project = get_project_for(session, principal, project_id, write=True)
    names = {"points_src": "tracker_points", "points_dst": "robot_points"}
    try:
        fit = fit_rigid(
            np.asarray(body.tracker_points, float), np.asarray(body.robot_points, float)
        )
    except ValueError as exc:
        text = str(exc)
        for old, new in names.items():
            text = text.replace(old, new)
        raise value_error(ValueError(text)) from exc
    project.T_robot_tracker = fit.T_dst_src.tolist()
    info = dict(project.calibration_info or {})
    info["tracker"] = {"rms_error": fit.rms_error_m, "pairs": len(body.tracker_points)}
    project.calibration_info = info
    commit_versioned(session, project)
    return {
        "T_robot_tracker": project.T_robot_tracker,
        "rms_error": fit.rms_error_m,
        "residuals": pair_residuals(fit.T_dst_src, body.tracker_points, body.robot_points),
    }


def pair_residuals(
    T_robot_tracker: np.ndarray, tracker_points: list[Any], robot_points: list[Any]
) -> list[float]:
    """Each pair's distance (m) between the tracker point mapped by T_robot_tracker (4, 4) and
    its robot point ((N, 3) m both): what the RMS error is the root mean square of."""
    T = np.asarray(T_robot_tracker, dtype=np.float64)
    P = np.asarray(tracker_points, dtype=np.float64)
    Q = np.asarray(robot_points, dtype=np.float64)
    return np.linalg.norm(P @ T[:3, :3].T + T[:3, 3] - Q, axis=1).tolist()


def _required_with_corners(value: _V | None, key: str) -> _V:
    """`value`; 422 naming `key` when it is missing (the corners need it)."""
    if value is None:
        raise field_error(key, "required with corners_px")
    return value


def _boards_from_corners(
    session: Session,
    principal: Principal,
    project_id: int,
    body: HandEyeRequest,
    *,
    corners_px: list[list[list[float]]],
) -> tuple[list[np.ndarray], dict[str, Any]]:
    """T_camera_board (4, 4) of each view by solvePnP of its board corners (`corners_px`, the
    body's, (V, N, 2) px) with the camera's intrinsics, and what calibrate_hand_eye needs to
    report the reprojection error."""
    import cv2

    from workers.labeling.calibration import BoardSpec

    camera_id = _required_with_corners(body.camera_id, "camera_id")
    cols = _required_with_corners(body.board_cols, "board_cols")
    rows = _required_with_corners(body.board_rows, "board_rows")
    square_m = _required_with_corners(body.square_m, "square_m")
    camera = get_camera(session, principal, project_id=project_id, camera_id=camera_id)
    intr = camera_intrinsics(camera)
    obj = BoardSpec(cols, rows, square_m).object_points()
    board = []
    for k, corners in enumerate(corners_px):
        uv = np.asarray(corners, dtype=np.float64)
        if uv.shape != (len(obj), 2) or not np.isfinite(uv).all():
            raise field_error(f"corners_px.{k}", f"expected {len(obj)} finite [u, v] corners")
        ok, rvec, tvec = cv2.solvePnP(obj, uv, intr.K, intr.dist)
        if not ok:
            raise field_error(f"corners_px.{k}", "the board pose could not be solved")
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        board.append(T)
    extra = {
        "board_points": obj,
        "corners_px": [np.asarray(c, float) for c in corners_px],
        "intrinsics": intr,
    }
    return board, extra


def estimate_hand_eye(
    session: Session, principal: Principal, *, project_id: int, body: HandEyeRequest
) -> dict[str, Any]:
    """Hand-eye calibration (cv2.calibrateHandEye) from board views; stores T_flange_camera."""
    from workers.labeling.calibration import calibrate_hand_eye

    project = get_project_for(session, principal, project_id, write=True)
    flange = [
        np.array(checked_matrix(T, f"T_robot_flange.{i}"))
        for i, T in enumerate(body.T_robot_flange)
    ]
    extra: dict[str, Any] = {}
    if body.T_camera_board is not None:
        board = [
            np.array(checked_matrix(T, f"T_camera_board.{i}"))
            for i, T in enumerate(body.T_camera_board)
        ]
    elif body.corners_px is not None:
        board, extra = _boards_from_corners(
            session, principal, project_id, body, corners_px=body.corners_px
        )
    else:
        raise field_error("T_camera_board", "give T_camera_board or corners_px")
    if len(flange) != len(board):
        raise field_error("T_robot_flange", "needs exactly one pose per board view")
    try:
        result = calibrate_hand_eye(flange, board, **extra)
    except ValueError as exc:
        raise value_error(exc) from exc
    project.T_flange_camera = np.asarray(result.T_flange_camera).tolist()
    errors = {
        "rotation_error_deg": result.rotation_error_deg,
        "translation_error_m": result.translation_error_m,
        "reprojection_rms_px": result.reprojection_rms_px,
    }
    project.calibration_info = {
        **(project.calibration_info or {}),
        "hand_eye": {**errors, "views": len(flange)},
    }
    commit_versioned(session, project)
    return {"T_flange_camera": project.T_flange_camera, **errors}
