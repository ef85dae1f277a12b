"""Labelling resources: cameras, calibration, trajectory, images, instances, annotations, masks."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import NotFound, PayloadTooLarge, Unprocessable, field_error
from backend.imaging import ImageRejected, check_image, without_orientation
from backend.orm import Annotation, Camera, Image, Instance, Mask, Project
from backend.services.common import paginate
from backend.storage import delete_project_files, store_bytes
from workers.labeling.calibration import fit_rigid
from workers.labeling.geometry import Intrinsics, as_transform
from workers.labeling.trajectory import ellipsoid_trajectory

IDENTITY = np.eye(4).tolist()


def value_error(exc: ValueError, *, prefix: str = "") -> Unprocessable:
    """A pipeline ValueError ("field.path: message") as a 422 naming that field."""
    text = str(exc)
    field, sep, message = text.partition(": ")
    if not sep or " " in field:
        field, message = prefix or "body", text
    elif prefix:
        field = f"{prefix}.{field}"
    return field_error(field, message)


def _matrix(value: Any, name: str) -> list[list[float]]:
    try:
        return as_transform(value, name=name).tolist()
    except ValueError as exc:
        raise value_error(exc) from exc


def _in_project(
    session: Session,
    principal: Principal,
    model: type,
    obj_id: int,
    *,
    project_id: int,
    write: bool,
) -> Any:
    """A row of `model` that belongs to a project the caller may see (404 otherwise)."""
    get_project_for(session, principal, project_id, write=write)
    row = session.get(model, obj_id)
    if row is None or row.project_id != project_id:
        label = model.__tablename__.rstrip("s")
        raise NotFound(f"{label} {obj_id} not found in project {project_id}")
    return row


# --- cameras -----------------------------------------------------------------------------------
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
    try:
        intr = Intrinsics.from_dict(values)
    except ValueError as exc:
        raise value_error(exc) from exc
    K = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1]])
    if abs(np.linalg.det(K)) < 1e-9:
        raise field_error("fx", "K is singular")
    return {
        "width": intr.width,
        "height": intr.height,
        "fx": intr.fx,
        "fy": intr.fy,
        "cx": intr.cx,
        "cy": intr.cy,
        "dist": list(intr.dist_coeffs),
    }


def create_camera(
    session: Session, principal: Principal, *, project_id: int, values: dict[str, Any]
) -> Camera:
    """Add a camera (intrinsics JSON of CONTRACT section 1)."""
    get_project_for(session, principal, project_id, write=True)
    name = values.pop("name", "")
    camera = Camera(project_id=project_id, name=name, **_checked_intrinsics(values))
    session.add(camera)
    session.commit()
    return camera


def get_camera(
    session: Session, principal: Principal, *, project_id: int, camera_id: int, write: bool = False
) -> Camera:
    """A camera of a project the caller may see."""
    return _in_project(session, principal, Camera, camera_id, project_id=project_id, write=write)


def update_camera(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    camera_id: int,
    changes: dict[str, Any],
) -> Camera:
    """Change a camera's name or intrinsics."""
    camera = get_camera(session, principal, project_id=project_id, camera_id=camera_id, write=True)
    if "name" in changes:
        camera.name = changes.pop("name")
    if changes:
        current = {
            k: getattr(camera, k) for k in ("width", "height", "fx", "fy", "cx", "cy", "dist")
        }
        current.update(changes)
        if (current["width"], current["height"]) != (camera.width, camera.height):
            used = session.execute(
                select(Image.id).where(Image.camera_id == camera.id).limit(1)
            ).first()
            if used:
                raise field_error(
                    "width", f"images of camera {camera.id} are {camera.width}x{camera.height}"
                )
        for key, value in _checked_intrinsics(current).items():
            setattr(camera, key, value)
    session.commit()
    return camera


def list_cameras(
    session: Session, principal: Principal, *, project_id: int, offset: int, limit: int
) -> dict[str, Any]:
    """Cameras of a project."""
    get_project_for(session, principal, project_id)
    stmt = select(Camera).where(Camera.project_id == project_id).order_by(Camera.id)
    return paginate(session, stmt, offset=offset, limit=limit)


def delete_camera(
    session: Session, principal: Principal, *, project_id: int, camera_id: int
) -> None:
    """Remove a camera (its images keep their bytes and lose the camera)."""
    camera = get_camera(session, principal, project_id=project_id, camera_id=camera_id, write=True)
    session.delete(camera)
    session.commit()


# --- calibration -------------------------------------------------------------------------------
def calibration_of(project: Project) -> dict[str, Any]:
    """The stored calibration with defaults filled in."""
    return {
        "T_robot_tracker": project.T_robot_tracker or IDENTITY,
        "T_flange_camera": project.T_flange_camera or IDENTITY,
        "table_z": float(project.table_z or 0.0),
        "info": project.calibration_info or {},
    }


def set_calibration(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    T_robot_tracker: Any,
    T_flange_camera: Any,
    table_z: float,
) -> dict[str, Any]:
    """Replace the whole calibration (left-out fields reset to identity / 0)."""
    project = get_project_for(session, principal, project_id, write=True)
    project.T_robot_tracker = _matrix(
        T_robot_tracker if T_robot_tracker is not None else IDENTITY, "T_robot_tracker"
    )
    project.T_flange_camera = _matrix(
        T_flange_camera if T_flange_camera is not None else IDENTITY, "T_flange_camera"
    )
    if not np.isfinite(table_z):
        raise field_error("table_z", "must be finite")
    project.table_z = float(table_z)
    project.calibration_info = {"source": "set"}
    session.commit()
    return calibration_of(project)


def estimate_tracker_calibration(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    tracker_points: list[list[float]],
    robot_points: list[list[float]],
) -> dict[str, Any]:
    """Fit T_robot_tracker to point pairs (Kabsch) and store it."""
    project = get_project_for(session, principal, project_id, write=True)
    names = {"points_src": "tracker_points", "points_dst": "robot_points"}
    try:
        fit = fit_rigid(np.asarray(tracker_points, float), np.asarray(robot_points, float))
    except ValueError as exc:
        text = str(exc)
        for old, new in names.items():
            text = text.replace(old, new)
        raise value_error(ValueError(text)) from exc
    project.T_robot_tracker = fit.T_dst_src.tolist()
    info = dict(project.calibration_info or {})
    info["tracker"] = {"rms_error": fit.rms_error_m, "pairs": len(tracker_points)}
    project.calibration_info = info
    session.commit()
    return {"T_robot_tracker": project.T_robot_tracker, "rms_error": fit.rms_error_m}


def estimate_hand_eye(
    session: Session, principal: Principal, *, project_id: int, body: dict[str, Any]
) -> dict[str, Any]:
    """Hand-eye calibration (cv2.calibrateHandEye) from board views; stores T_flange_camera."""
    import cv2

    from workers.labeling.calibration import BoardSpec, calibrate_hand_eye

    project = get_project_for(session, principal, project_id, write=True)
    flange = [
        np.array(_matrix(T, f"T_robot_flange.{i}")) for i, T in enumerate(body["T_robot_flange"])
    ]
    extra: dict[str, Any] = {}
    if body.get("T_camera_board") is not None:
        board = [
            np.array(_matrix(T, f"T_camera_board.{i}"))
            for i, T in enumerate(body["T_camera_board"])
        ]
    elif body.get("corners_px") is not None:
        for key in ("camera_id", "board_cols", "board_rows", "square_m"):
            if body.get(key) is None:
                raise field_error(key, "required with corners_px")
        camera = get_camera(session, principal, project_id=project_id, camera_id=body["camera_id"])
        intr = camera_intrinsics(camera)
        spec = BoardSpec(body["board_cols"], body["board_rows"], body["square_m"])
        obj = spec.object_points()
        board = []
        for k, corners in enumerate(body["corners_px"]):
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
            "corners_px": [np.asarray(c, float) for c in body["corners_px"]],
            "intrinsics": intr,
        }
    else:
        raise field_error("T_camera_board", "give T_camera_board or corners_px")
    if len(flange) != len(board):
        raise field_error("T_robot_flange", "needs exactly one pose per board view")
    try:
        result = calibrate_hand_eye(flange, board, **extra)
    except ValueError as exc:
        raise value_error(exc) from exc
    project.T_flange_camera = np.asarray(result.T_flange_camera).tolist()
    info = dict(project.calibration_info or {})
    info["hand_eye"] = {
        "rotation_error_deg": result.rotation_error_deg,
        "translation_error_m": result.translation_error_m,
        "reprojection_rms_px": result.reprojection_rms_px,
        "views": len(flange),
    }
    project.calibration_info = info
    session.commit()
    return {
        "T_flange_camera": project.T_flange_camera,
        "rotation_error_deg": result.rotation_error_deg,
        "translation_error_m": result.translation_error_m,
        "reprojection_rms_px": result.reprojection_rms_px,
    }


def calibrate_camera(
    session: Session, principal: Principal, *, project_id: int, body: dict[str, Any]
) -> dict[str, Any]:
    """Intrinsics from checkerboard corner detections (cv2.calibrateCamera); adds a camera."""
    from workers.labeling.calibration import BoardSpec, calibrate_intrinsics

    get_project_for(session, principal, project_id, write=True)
    try:
        corners = [np.asarray(c, dtype=np.float64) for c in body["corners_px"]]
        result = calibrate_intrinsics(
            corners,
            BoardSpec(body["board_cols"], body["board_rows"], body["square_m"]),
            (body["width"], body["height"]),
        )
    except ValueError as exc:
        raise value_error(exc, prefix="corners_px") from exc
    intr = result.intrinsics
    camera = Camera(
        project_id=project_id,
        name="calibrated",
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
    return {"camera_id": camera.id, "rms_px": result.rms_px, **intr.__dict__}


def trajectory(
    session: Session, principal: Principal, *, project_id: int, body: dict[str, Any]
) -> dict[str, Any]:
    """Ellipsoidal trajectory poses with the project's hand-eye calibration."""
    project = get_project_for(session, principal, project_id)
    T_fc = np.array(calibration_of(project)["T_flange_camera"])
    try:
        poses = ellipsoid_trajectory(
            body["center"],
            body["axes"],
            body["zenith"],
            body["azimuth"],
            body["count"],
            T_flange_camera=T_fc,
        )
    except ValueError as exc:
        raise value_error(exc) from exc
    return {
        "poses": [
            {
                "T_robot_camera": p.T_robot_camera.tolist(),
                "T_robot_flange": p.T_robot_flange.tolist(),
            }
            for p in poses
        ]
    }


# --- images ------------------------------------------------------------------------------------
def _check_bytes(data: bytes, *, max_pixels: int, field: str = "file") -> tuple[str, int, int]:
    try:
        return check_image(data, max_pixels=max_pixels)
    except ImageRejected as exc:
        message = str(exc).removeprefix("file: ")
        if exc.too_large:
            raise PayloadTooLarge(f"{field}: {message}") from exc
        raise field_error(field, message) from exc


def _image_meta(
    session: Session, project_id: int, meta: dict[str, Any], prefix: str = "meta"
) -> tuple[int | None, list[list[float]] | None]:
    at = f"{prefix}." if prefix else ""  # "" for a JSON body's own fields
    camera_id = meta.get("camera_id")
    if camera_id is not None:
        camera = session.get(Camera, camera_id)
        if camera is None or camera.project_id != project_id:
            raise field_error(f"{at}camera_id", f"camera {camera_id} is not in this project")
    pose = meta.get("T_robot_flange")
    if pose is not None:
        try:
            pose = as_transform(pose, name=f"{at}T_robot_flange").tolist()
        except ValueError as exc:
            raise value_error(exc) from exc
    return camera_id, pose


def _check_camera_size(
    session: Session, camera_id: int | None, w: int, h: int, *, field: str
) -> None:
    """422 when the camera's image size is not the image's."""
    if camera_id is None:
        return
    camera = session.get(Camera, camera_id)
    if (camera.width, camera.height) != (w, h):
        raise field_error(
            field, f"camera {camera_id} is {camera.width}x{camera.height} but the image is {w}x{h}"
        )


def add_image(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    data: bytes,
    file_name: str,
    meta: dict[str, Any],
    images_dir: Path,
    max_pixels: int,
) -> Image:
    """Store an uploaded PNG/JPEG (checked by decoding) with its optional camera and pose."""
    get_project_for(session, principal, project_id, write=True)
    media, w, h = _check_bytes(data, max_pixels=max_pixels)
    camera_id, pose = _image_meta(session, project_id, meta)
    _check_camera_size(session, camera_id, w, h, field="meta.camera_id")

    # (stored as its pixels are: an EXIF orientation tag set to 1, `without_orientation`)
    key, digest = store_bytes(
        images_dir, without_orientation(data)[0], suffix=".png" if media == "image/png" else ".jpg"
    )
    image = Image(
        project_id=project_id,
        camera_id=camera_id,
        file_name=meta.get("file_name") or file_name,
        storage_key=key,
        media_type=media,
        width=w,
        height=h,
        sha256=digest,
        T_robot_flange=pose,
    )
    session.add(image)
    session.commit()
    return image


def import_recording(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    data: bytes,
    images_dir: Path,
    max_pixels: int,
    max_bytes: int,
) -> list[Image]:
    """A zip of images plus `poses.json`; all of it is checked before anything is stored."""
    get_project_for(session, principal, project_id, write=True)
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as exc:
        raise field_error("file", "not a zip archive") from exc
    infos = [i for i in archive.infolist() if not i.is_dir()]
    if sum(i.file_size for i in infos) > 4 * max_bytes or len(infos) > 20000:
        raise PayloadTooLarge("file: the archive unpacks to more than the allowed size")
    by_name = {i.filename: i for i in infos}
    poses_name = next((n for n in by_name if PurePosixPath(n).name == "poses.json"), None)
    if poses_name is None:
        raise field_error("file", "the archive has no poses.json")
    try:
        poses = json.loads(archive.read(poses_name))
    except (ValueError, UnicodeDecodeError) as exc:
        raise field_error("poses.json", f"not valid JSON: {exc}") from exc
    base = str(PurePosixPath(poses_name).parent)
    if not isinstance(poses, dict):
        raise field_error(
            "poses.json",
            'expected an object: {"camera_id": int, "images": [...]} or {file: 4x4}',
        )
    if "images" in poses:
        default_camera = poses.get("camera_id")
        entries = poses["images"]
    else:
        default_camera = None
        entries = [{"file": k, "T_robot_flange": v} for k, v in poses.items()]
    if not isinstance(entries, list) or not entries:
        raise field_error("poses.json.images", "expected a non-empty list")
    prepared = []
    for k, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise field_error(f"poses.json.images.{k}", 'expected {"file", "T_robot_flange"}')
        if not isinstance(entry.get("file"), str):
            raise field_error(f"poses.json.images.{k}.file", "missing (a file name in the archive)")
        name = entry["file"] if base in ("", ".") else f"{base}/{entry['file']}"
        if name not in by_name:
            raise field_error(
                f"poses.json.images.{k}.file", f"{entry['file']!r} is not in the archive"
            )
        blob = archive.read(by_name[name])
        media, w, h = _check_bytes(blob, max_pixels=max_pixels, field=f"poses.json.images.{k}.file")
        meta = {
            "camera_id": entry.get("camera_id", default_camera),
            "T_robot_flange": entry.get("T_robot_flange"),
        }
        camera_id, pose = _image_meta(session, project_id, meta, prefix=f"poses.json.images.{k}")
        prepared.append((entry["file"], blob, media, w, h, camera_id, pose))
    images = []
    for file_name, blob, media, w, h, camera_id, pose in prepared:
        key, digest = store_bytes(
            images_dir,
            without_orientation(blob)[0],
            suffix=".png" if media == "image/png" else ".jpg",
        )
        image = Image(
            project_id=project_id,
            camera_id=camera_id,
            file_name=file_name,
            storage_key=key,
            media_type=media,
            width=w,
            height=h,
            sha256=digest,
            T_robot_flange=pose,
        )
        session.add(image)
        images.append(image)
    session.commit()
    return images


def get_image(
    session: Session, principal: Principal, *, project_id: int, image_id: int, write: bool = False
) -> Image:
    """An image of a project the caller may see."""
    return _in_project(session, principal, Image, image_id, project_id=project_id, write=write)


def list_images(
    session: Session, principal: Principal, *, project_id: int, offset: int, limit: int
) -> dict[str, Any]:
    """Images of a project."""
    get_project_for(session, principal, project_id)
    stmt = select(Image).where(Image.project_id == project_id).order_by(Image.id)
    return paginate(session, stmt, offset=offset, limit=limit)


def update_image(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    image_id: int,
    changes: dict[str, Any],
) -> Image:
    """Set an image's camera or pose."""
    image = get_image(session, principal, project_id=project_id, image_id=image_id, write=True)
    camera_id, pose = _image_meta(session, project_id, changes, prefix="")
    if "camera_id" in changes:
        _check_camera_size(session, camera_id, image.width, image.height, field="camera_id")
        image.camera_id = camera_id
    if "T_robot_flange" in changes:
        image.T_robot_flange = pose
    session.commit()
    return image


def delete_image(
    session: Session, principal: Principal, *, project_id: int, image_id: int, images_dir: Path
) -> None:
    """Delete an image with its annotations and masks."""
    image = get_image(session, principal, project_id=project_id, image_id=image_id, write=True)
    key = image.storage_key
    session.delete(image)
    session.commit()
    delete_project_files(images_dir, [key], session=session)


# --- instances and annotations -----------------------------------------------------------------
def _category(project: Project, category: str) -> str:
    if category not in (project.categories or []):
        raise field_error(
            "category", f"{category!r} is not a category of the project ({project.categories})"
        )
    return category


def _points(points: list[list[float]], dim: int) -> np.ndarray:
    for k, p in enumerate(points):
        if len(p) != dim:
            raise field_error(f"points.{k}", f"expected {dim} coordinates, got {len(p)}")
    P = np.asarray(points, dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(P).all(1))
    if bad.size:
        raise field_error(f"points.{bad[0]}", "not finite")
    if len(P) and float(np.ptp(P, axis=0).max()) <= 1e-9:
        # a line needs two places (a double click, a pen touched once): no direction to correct
        # along and no mask to draw but a dot
        raise field_error("points", "all points lie at one place: give at least 2 distinct points")
    return P


def create_instance(
    session: Session, principal: Principal, *, project_id: int, values: dict[str, Any]
) -> Instance:
    """A DLO labelled once in 3D (tracker pen points on its top)."""
    project = get_project_for(session, principal, project_id, write=True)
    _category(project, values["category"])
    _points(values["points"], 3)
    instance = Instance(project_id=project_id, **values)
    session.add(instance)
    session.commit()
    return instance


def get_instance(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    instance_id: int,
    write: bool = False,
) -> Instance:
    """A 3D instance of the project."""
    return _in_project(
        session, principal, Instance, instance_id, project_id=project_id, write=write
    )


def update_instance(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    instance_id: int,
    changes: dict[str, Any],
) -> Instance:
    """Change a 3D instance."""
    instance = get_instance(
        session, principal, project_id=project_id, instance_id=instance_id, write=True
    )
    project = session.get(Project, project_id)
    if "category" in changes:
        _category(project, changes["category"])
    if "points" in changes:
        _points(changes["points"], 3)
    for key, value in changes.items():
        setattr(instance, key, value)
    session.commit()
    return instance


def list_instances(
    session: Session, principal: Principal, *, project_id: int, offset: int, limit: int
) -> dict[str, Any]:
    """3D instances of the project."""
    get_project_for(session, principal, project_id)
    stmt = select(Instance).where(Instance.project_id == project_id).order_by(Instance.id)
    return paginate(session, stmt, offset=offset, limit=limit)


def delete_instance(
    session: Session, principal: Principal, *, project_id: int, instance_id: int
) -> None:
    """Delete a 3D instance and its masks."""
    instance = get_instance(
        session, principal, project_id=project_id, instance_id=instance_id, write=True
    )
    session.delete(instance)
    session.commit()


def uv_margin_px(width: int, height: int) -> float:
    """How far outside an image a 2D point may lie: a tenth of its larger side, at least 32 px.
    A DLO runs off the image's edge, and clicks beside it near the edge, or a centreline a
    script projected, lie a few px outside; a point farther out is a mistake (u and v swapped,
    another image's size)."""
    return max(32.0, 0.1 * max(width, height))


def _check_uv(points: list[list[float]], image: Image) -> None:
    P = _points(points, 2)
    margin = uv_margin_px(image.width, image.height)
    outside = np.flatnonzero(
        (P[:, 0] < -0.5 - margin)
        | (P[:, 0] > image.width - 0.5 + margin)
        | (P[:, 1] < -0.5 - margin)
        | (P[:, 1] > image.height - 0.5 + margin)
    )
    if outside.size:
        k = int(outside[0])
        raise field_error(
            f"points.{k}",
            f"({P[k, 0]:g}, {P[k, 1]:g}) lies more than {margin:g} px outside the "
            f"{image.width}x{image.height} image",
        )
    inside = (
        (P[:, 0] >= -0.5)
        & (P[:, 0] <= image.width - 0.5)
        & (P[:, 1] >= -0.5)
        & (P[:, 1] <= image.height - 0.5)
    )
    if not inside.any():
        raise field_error("points", f"no point lies inside the {image.width}x{image.height} image")


def create_annotation(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    image_id: int,
    values: dict[str, Any],
) -> Annotation:
    """A DLO clicked in one image (2D keypoints in px, width in px)."""
    image = get_image(session, principal, project_id=project_id, image_id=image_id, write=True)
    _category(session.get(Project, project_id), values["category"])
    _check_uv(values["points"], image)
    annotation = Annotation(project_id=project_id, image_id=image_id, **values)
    session.add(annotation)
    session.commit()
    return annotation


def get_annotation(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    annotation_id: int,
    write: bool = False,
) -> Annotation:
    """A 2D annotation of the project."""
    return _in_project(
        session, principal, Annotation, annotation_id, project_id=project_id, write=write
    )


def update_annotation(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    annotation_id: int,
    changes: dict[str, Any],
) -> Annotation:
    """Change a 2D annotation."""
    annotation = get_annotation(
        session, principal, project_id=project_id, annotation_id=annotation_id, write=True
    )
    if "category" in changes:
        _category(session.get(Project, project_id), changes["category"])
    if "points" in changes:
        _check_uv(changes["points"], session.get(Image, annotation.image_id))
    for key, value in changes.items():
        setattr(annotation, key, value)
    session.commit()
    return annotation


def list_annotations(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    image_id: int | None,
    offset: int,
    limit: int,
) -> dict[str, Any]:
    """2D annotations of the project (or of one image)."""
    get_project_for(session, principal, project_id)
    stmt = select(Annotation).where(Annotation.project_id == project_id).order_by(Annotation.id)
    if image_id is not None:
        stmt = stmt.where(Annotation.image_id == image_id)
    return paginate(session, stmt, offset=offset, limit=limit)


def delete_annotation(
    session: Session, principal: Principal, *, project_id: int, annotation_id: int
) -> None:
    """Delete a 2D annotation and its masks."""
    annotation = get_annotation(
        session, principal, project_id=project_id, annotation_id=annotation_id, write=True
    )
    session.delete(annotation)
    session.commit()


# --- masks -------------------------------------------------------------------------------------
def list_masks(
    session: Session, principal: Principal, *, project_id: int, image_id: int
) -> list[Mask]:
    """Every mask of an image (machine and human)."""
    get_image(session, principal, project_id=project_id, image_id=image_id)
    return list(
        session.execute(select(Mask).where(Mask.image_id == image_id).order_by(Mask.id)).scalars()
    )


def save_human_mask(
    session: Session, principal: Principal, *, project_id: int, image_id: int, body: dict[str, Any]
) -> Mask:
    """A person's mask for one DLO in one image (replaces their earlier edit of it)."""
    import cv2

    from workers.labeling.coco import decode_rle, encode_rle, rle_area, rle_bbox

    image = get_image(session, principal, project_id=project_id, image_id=image_id, write=True)
    source, source_id = body["source"], body["source_id"]
    if source == "instance":
        owner = session.get(Instance, source_id)
        ok = owner is not None and owner.project_id == project_id
    else:
        owner = session.get(Annotation, source_id)
        ok = owner is not None and owner.image_id == image_id
    if not ok:
        raise field_error("source_id", f"{source} {source_id} does not belong to this image")
    if (body.get("rle") is None) == (body.get("polygon") is None):
        raise field_error("rle", "give exactly one of rle or polygon")
    if body.get("rle") is not None:
        rle = body["rle"]
        if list(rle.get("size", [])) != [image.height, image.width]:
            raise field_error("rle.size", f"must be [{image.height}, {image.width}]")
        try:
            mask = decode_rle(rle)
        except (ValueError, TypeError) as exc:
            raise field_error("rle.counts", f"does not decode: {exc}") from exc
    else:
        poly = np.asarray(body["polygon"], dtype=np.float64)
        if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
            raise field_error("polygon", "expected at least 3 finite [u, v] points")
        canvas = np.zeros((image.height, image.width), np.uint8)
        cv2.fillPoly(
            canvas, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4
        )
        mask = canvas.astype(bool)
    rle = encode_rle(mask)
    id_field = "instance_id" if source == "instance" else "annotation_id"
    session.execute(
        delete(Mask).where(
            Mask.image_id == image_id, Mask.origin == "human", getattr(Mask, id_field) == source_id
        )
    )
    row = Mask(
        project_id=project_id,
        image_id=image_id,
        source=source,
        category=owner.category,
        origin="human",
        rle=rle,
        area=rle_area(rle),
        bbox=rle_bbox(rle),
        score=None,
        correction="human",
        **{id_field: source_id},
    )
    session.add(row)
    session.commit()
    return row


def delete_mask(session: Session, principal: Principal, *, project_id: int, mask_id: int) -> None:
    """Delete one mask."""
    get_project_for(session, principal, project_id, write=True)
    mask = session.get(Mask, mask_id)
    if mask is None or mask.project_id != project_id:
        raise NotFound(f"mask {mask_id} not found in project {project_id}")
    session.delete(mask)
    session.commit()
