"""Images of a project: uploaded PNG/JPEG bytes (checked by decoding), each with an optional
camera and robot pose."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import PayloadTooLarge, ServiceError, field_error
from backend.imaging import ImageRejected, check_image, decode_rgb, without_orientation
from backend.orm import Camera, Image
from backend.schemas import MAX_ID
from backend.schemas_labeling import ImageMeta, ImageUpdate
from backend.services.common import (
    checked_recording,
    delete_row,
    get_in_project,
    list_in_project,
    recording_filter,
    value_error,
)
from backend.storage import delete_project_files, read_bytes, store_bytes
from workers.labeling.geometry import as_transform


class StoredFileGone(ServiceError):
    """410: an image row whose stored bytes are missing or no longer decode (the data dir
    lost or damaged them); the detail names the image. Delete the image, or upload it again."""

    status_code = 410


def stored_bytes(images_dir: Path, image: Image) -> bytes:
    """The stored bytes of an image; 410 naming it when its file has gone missing."""
    try:
        return read_bytes(images_dir, image.storage_key)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError) as exc:
        raise StoredFileGone(
            f"image {image.id} ({image.file_name!r}): its stored file is missing"
        ) from exc


def stored_pixels(images_dir: Path, image: Image) -> Any:
    """An image's stored bytes decoded to (H, W, 3) RGB; 410 naming it when they are missing
    or do not decode any more."""
    try:
        return decode_rgb(stored_bytes(images_dir, image))
    except ImageRejected as exc:
        raise StoredFileGone(
            f"image {image.id} ({image.file_name!r}): its stored file does not decode"
        ) from exc


def checked_bytes(data: bytes, *, max_pixels: int, field: str = "file") -> tuple[str, int, int]:
    """(media type, width, height) of an image's bytes; 413 too large, 422 not an image."""
    try:
        return check_image(data, max_pixels=max_pixels)
    except ImageRejected as exc:
        message = str(exc).removeprefix("file: ")
        if exc.too_large:
            raise PayloadTooLarge(f"{field}: {message}") from exc
        raise field_error(field, message) from exc


def checked_meta(
    session: Session,
    project_id: int,
    camera_id: int | None,
    pose: Any,
    prefix: str = "meta",
) -> tuple[int | None, list[list[float]] | None]:
    """An image's camera (one of this project's) and T_robot_flange (4x4), each optional; 422
    naming `prefix`.camera_id or .T_robot_flange ("" for a JSON body's own fields)."""
    at = f"{prefix}." if prefix else ""
    if camera_id is not None and (
        isinstance(camera_id, bool)
        or not isinstance(camera_id, int)
        or not 1 <= camera_id <= MAX_ID
    ):  # (a zip's poses.json is JSON as sent)
        raise field_error(f"{at}camera_id", "expected an id: an integer in 1 .. 2^63-1")
    if camera_id is not None:
        camera = session.get(Camera, camera_id)
        if camera is None or camera.project_id != project_id:
            raise field_error(f"{at}camera_id", f"camera {camera_id} is not in this project")
    if pose is not None:
        try:
            pose = as_transform(pose, name=f"{at}T_robot_flange").tolist()
        except ValueError as exc:
            raise value_error(exc) from exc
    return camera_id, pose


def check_camera_size(
    session: Session, camera_id: int | None, w: int, h: int, *, field: str
) -> None:
    """422 when the camera's image size is not the image's."""
    if camera_id is None:
        return
    camera = session.get_one(Camera, camera_id)  # checked_meta found it
    if (camera.width, camera.height) != (w, h):
        raise field_error(
            field, f"camera {camera_id} is {camera.width}x{camera.height} but the image is {w}x{h}"
        )


def stored_image(images_dir: Path, data: bytes, media: str, **columns: Any) -> Image:
    """Store the bytes as their pixels are (an EXIF orientation tag set to 1,
    `without_orientation`) and make the Image row of them with `columns`."""
    key, digest = store_bytes(
        images_dir, without_orientation(data)[0], suffix=".png" if media == "image/png" else ".jpg"
    )
    return Image(storage_key=key, media_type=media, sha256=digest, **columns)


def add_image(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    data: bytes,
    file_name: str,
    meta: ImageMeta,
    images_dir: Path,
    max_pixels: int,
) -> Image:
    """Store an uploaded PNG/JPEG (checked by decoding) with its optional camera, pose and
    recording (422 naming meta.recording_id when it is not one of this project's)."""
    get_project_for(session, principal, project_id, write=True)
    media, w, h = checked_bytes(data, max_pixels=max_pixels)
    camera_id, pose = checked_meta(session, project_id, meta.camera_id, meta.T_robot_flange)
    recording_id = checked_recording(session, project_id, meta.recording_id, "meta.recording_id")
    check_camera_size(session, camera_id, w, h, field="meta.camera_id")
    image = stored_image(
        images_dir,
        data,
        media,
        project_id=project_id,
        camera_id=camera_id,
        file_name=meta.file_name or file_name,
        width=w,
        height=h,
        T_robot_flange=pose,
        recording_id=recording_id,
    )
    session.add(image)
    session.commit()
    return image


def get_image(
    session: Session, principal: Principal, *, project_id: int, image_id: int, write: bool = False
) -> Image:
    """An image of a project the caller may see."""
    return get_in_project(session, principal, Image, image_id, project_id=project_id, write=write)


def list_images(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    offset: int,
    limit: int,
    recording_id: int | None = None,
) -> dict[str, Any]:
    """Images of a project (`recording_id`: of that recording only; 0: the default one)."""
    return list_in_project(
        session,
        principal,
        Image,
        project_id=project_id,
        offset=offset,
        limit=limit,
        where=recording_filter(Image, recording_id),
    )


def update_image(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    image_id: int,
    body: ImageUpdate,
) -> Image:
    """Set an image's camera, pose or recording (the fields given; null clears one: no
    recording is the project's default one)."""
    image = get_image(session, principal, project_id=project_id, image_id=image_id, write=True)
    camera_id, pose = checked_meta(
        session, project_id, body.camera_id, body.T_robot_flange, prefix=""
    )
    given = body.model_fields_set
    if "camera_id" in given:
        check_camera_size(session, camera_id, image.width, image.height, field="camera_id")
        image.camera_id = camera_id
    if "T_robot_flange" in given:
        image.T_robot_flange = pose
    if "recording_id" in given:
        image.recording_id = checked_recording(
            session, project_id, body.recording_id, "recording_id"
        )
    session.commit()
    return image


def delete_image(
    session: Session, principal: Principal, *, project_id: int, image_id: int, images_dir: Path
) -> None:
    """Delete an image with its annotations and masks."""
    image = get_image(session, principal, project_id=project_id, image_id=image_id, write=True)
    key = image.storage_key
    delete_row(session, image)
    delete_project_files(images_dir, [key], session=session)
