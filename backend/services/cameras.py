"""Cameras of a project: intrinsics (CONTRACT section 1) given, or calibrated from a board."""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import Unprocessable, field_error
from backend.imaging import ImageRejected, check_image, decode_rgb
from backend.orm import Camera, Image
from backend.schemas_labeling import (
    MAX_VIEWS,
    BoardPhotos,
    CameraCreate,
    CameraUpdate,
    IntrinsicsRequest,
    check_principal_point,
)
from backend.services.common import (
    delete_row,
    get_in_project,
    list_in_project,
    update_row,
    value_error,
)
from workers.labeling.geometry import Intrinsics

INTRINSICS = ("width", "height", "fx", "fy", "cx", "cy", "dist")  # a Camera's intrinsics columns


def camera_intrinsics(camera: Camera) -> Intrinsics:
    """The pipeline's Intrinsics of a stored camera."""
    return Intrinsics.from_dict(
        {
            "width": camera.width,
            "height": camera.height,
            "fx": camera.fx,
            "fy": camera.fy,
            "cx": camera.cx,
            "cy": camera.cy,
            "dist": camera.dist or None,
        }
    )


def _checked_intrinsics(values: dict[str, Any]) -> dict[str, Any]:
    """Intrinsics JSON -> the Camera columns (dist filled in); 422 naming a bad field."""
    try:
        intr = Intrinsics.from_dict(values)
        # (a PATCH may change the size or the centre alone: checked on the merged values)
        check_principal_point(intr.width, intr.height, intr.cx, intr.cy)
    except ValueError as exc:
        raise value_error(exc) from exc
    K = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1]])
    if abs(np.linalg.det(K)) < 1e-9:
        raise field_error("fx", "K is singular")
    return intr.to_dict()


def create_camera(
    session: Session, principal: Principal, *, project_id: int, body: CameraCreate
) -> Camera:
    """Add a camera (intrinsics JSON of CONTRACT section 1)."""
    get_project_for(session, principal, project_id, write=True)
    values = body.model_dump(exclude_none=True)
    name = values.pop("name", "")
    camera = Camera(project_id=project_id, name=name, **_checked_intrinsics(values))
    session.add(camera)
    session.commit()
    return camera


def get_camera(
    session: Session, principal: Principal, *, project_id: int, camera_id: int, write: bool = False
) -> Camera:
    """A camera of a project the caller may see."""
    return get_in_project(session, principal, Camera, camera_id, project_id=project_id, write=write)


def update_camera(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    camera_id: int,
    body: CameraUpdate,
) -> Camera:
    """Change a camera's name or intrinsics (not its image size while it has images)."""
    camera = get_camera(session, principal, project_id=project_id, camera_id=camera_id, write=True)
    changes = body.model_dump(exclude_unset=True)
    if "name" in changes:
        camera.name = changes.pop("name")
    if not changes:
        return update_row(session, camera, {})
    current = {k: getattr(camera, k) for k in INTRINSICS}
    current.update(changes)
    if (current["width"], current["height"]) != (camera.width, camera.height):
        used = session.execute(
            select(Image.id).where(Image.camera_id == camera.id).limit(1)
        ).first()
        if used:
            raise field_error(
                "width", f"images of camera {camera.id} are {camera.width}x{camera.height}"
            )
    return update_row(session, camera, _checked_intrinsics(current))


def list_cameras(
    session: Session, principal: Principal, *, project_id: int, offset: int, limit: int
) -> dict[str, Any]:
    """Cameras of a project."""
    return list_in_project(
        session, principal, Camera, project_id=project_id, offset=offset, limit=limit
    )


def delete_camera(
    session: Session, principal: Principal, *, project_id: int, camera_id: int
) -> None:
    """Remove a camera (its images keep their bytes and lose the camera)."""
    delete_row(
        session,
        get_camera(session, principal, project_id=project_id, camera_id=camera_id, write=True),
    )


def calibrate_camera(
    session: Session, principal: Principal, *, project_id: int, body: IntrinsicsRequest
) -> dict[str, Any]:
    """Intrinsics from checkerboard corner detections (cv2.calibrateCamera); adds a camera."""
    from workers.labeling.calibration import BoardSpec, calibrate_intrinsics

    get_project_for(session, principal, project_id, write=True)
    try:
        corners = [np.asarray(c, dtype=np.float64) for c in body.corners_px]
        result = calibrate_intrinsics(
            corners,
            BoardSpec(body.board_cols, body.board_rows, body.square_m),
            (body.width, body.height),
        )
    except ValueError as exc:
        raise value_error(exc, prefix="corners_px") from exc
    intr = result.intrinsics
    camera = _store_camera(session, project_id, "calibrated", intr)
    return {"camera_id": camera.id, "rms_px": result.rms_px, **intr.__dict__}


def _store_camera(session: Session, project_id: int, name: str, intr: Any) -> Camera:
    """A committed camera row from calibrated intrinsics (workers.labeling.geometry.Intrinsics)."""
    camera = Camera(
        project_id=project_id,
        name=name,
        width=intr.width,
        height=intr.height,
        fx=intr.fx,
        fy=intr.fy,
        cx=intr.cx,
        cy=intr.cy,
        dist=list(intr.dist_coeffs),
    )
    session.add(camera)
    session.commit()
    return camera


def _photo_corners(
    photos: list[tuple[str, bytes]], board_spec: Any, *, max_pixels: int
) -> tuple[list[np.ndarray], tuple[int, int]]:
    """Each photo's board corners ((N, 2) px) and the photos' size (W, H); one 422 listing every
    photo that is not an image, is of another size than the first, or shows no whole board."""
    import cv2

    from workers.labeling.calibration import find_board_corners

    errors: list[dict[str, Any]] = []
    corners: list[np.ndarray] = []
    size: tuple[int, int] | None = None
    grid = f"{board_spec.cols}x{board_spec.rows}"
    for k, (name, data) in enumerate(photos):
        loc = ["body", "files", k]
        try:
            _, w, h = check_image(data, max_pixels=max_pixels)
            rgb = decode_rgb(data)
        except ImageRejected as exc:
            msg = f"{name}: {str(exc).removeprefix('file: ')}"
            errors.append({"loc": loc, "msg": msg, "type": "value_error"})
            continue
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            msg = f"{name}: {w}x{h} px, the first photo is {size[0]}x{size[1]} px"
            errors.append({"loc": loc, "msg": msg, "type": "value_error"})
            continue
        found = find_board_corners(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), board_spec)
        if found is None:
            msg = f"{name}: no checkerboard of {grid} inner corners found"
            errors.append({"loc": loc, "msg": msg, "type": "value_error"})
            continue
        corners.append(found)
    if errors:
        raise Unprocessable(errors)
    assert size is not None  # (at least 3 photos, none refused)
    return corners, size


def calibrate_camera_from_photos(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    photos: list[tuple[str, bytes]],
    body: BoardPhotos,
    max_pixels: int,
) -> dict[str, Any]:
    """Intrinsics from checkerboard photos ((file name, bytes) each): the server finds each
    photo's inner corners itself (OpenCV), refuses the request naming every photo where it
    finds no board (nothing stored), calibrates as calibrate_camera does and stores the camera.
    Returns the camera, its RMS and per photo the corners found and its reprojection error."""
    from workers.labeling.calibration import (
        BoardSpec,
        calibrate_intrinsics,
        view_reprojection_rms,
    )

    get_project_for(session, principal, project_id, write=True)
    if not 3 <= len(photos) <= MAX_VIEWS:
        raise field_error("files", f"need 3 to {MAX_VIEWS} photos of the board, got {len(photos)}")
    spec = BoardSpec(body.board_cols, body.board_rows, body.square_m)
    corners, size = _photo_corners(photos, spec, max_pixels=max_pixels)
    try:
        result = calibrate_intrinsics(corners, spec, size)
    except ValueError as exc:
        raise value_error(exc, prefix="files") from exc
    per_view = view_reprojection_rms(corners, spec, result)
    intr = result.intrinsics
    camera = _store_camera(session, project_id, body.name, intr)
    return {
        "camera_id": camera.id,
        "name": camera.name,
        "rms_px": result.rms_px,
        **intr.__dict__,
        "photos": [
            {
                "file_name": name,
                "corners_px": np.round(c, 3).tolist(),
                "reprojection_rms_px": err,
            }
            for (name, _), c, err in zip(photos, corners, per_view, strict=True)
        ],
    }
