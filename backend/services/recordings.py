"""Recordings: the poses to record along (an ellipsoidal trajectory), and the import of a
recorded zip of images with their poses."""

from __future__ import annotations

import io
import json
import lzma
import zipfile
import zlib
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import PayloadTooLarge, field_error
from backend.orm import Image
from backend.schemas_labeling import TrajectoryRequest
from backend.services.calibration import calibration_of
from backend.services.common import value_error
from backend.services.images import checked_bytes, checked_meta, stored_image
from workers.labeling.trajectory import ellipsoid_trajectory


def trajectory(
    session: Session, principal: Principal, *, project_id: int, body: TrajectoryRequest
) -> dict[str, Any]:
    """Ellipsoidal trajectory poses with the project's hand-eye calibration."""
    project = get_project_for(session, principal, project_id)
    T_fc = np.array(calibration_of(project)["T_flange_camera"])
    try:
        # the lists go as sent: ellipsoid_trajectory checks their sizes (its ValueError is the
        # 422), though it types them as the arrays and pairs it makes of them
        poses = ellipsoid_trajectory(
            body.center,  # type: ignore[arg-type]
            body.axes,  # type: ignore[arg-type]
            body.zenith,  # type: ignore[arg-type]
            body.azimuth,  # type: ignore[arg-type]
            body.count,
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


def _open_archive(data: bytes, max_bytes: int) -> zipfile.ZipFile:
    """The zip of the upload; 422 not a zip, 413 unpacking to more than 4 * max_bytes."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise field_error("file", "not a zip archive") from exc
    infos = [i for i in archive.infolist() if not i.is_dir()]
    if sum(i.file_size for i in infos) > 4 * max_bytes or len(infos) > 20000:
        raise PayloadTooLarge("file: the archive unpacks to more than the allowed size")
    return archive


# What zipfile raises on an entry it cannot unpack: a bad CRC or a corrupt stream (BadZipFile,
# zlib/lzma errors, EOFError), an encrypted entry (RuntimeError), an unsupported method.
ZIP_ENTRY_ERRORS = (
    zipfile.BadZipFile,
    zlib.error,
    lzma.LZMAError,
    EOFError,
    OSError,
    RuntimeError,
    NotImplementedError,
    ValueError,
)


def _read_entry(archive: zipfile.ZipFile, info: zipfile.ZipInfo | str, *, field: str) -> bytes:
    """One entry's bytes; 422 naming `field` and the entry when it does not unpack."""
    name = info if isinstance(info, str) else info.filename
    try:
        return archive.read(info)
    except ZIP_ENTRY_ERRORS as exc:
        raise field_error(field, f"the archive's entry {name!r} does not unpack: {exc}") from exc


def _pose_entries(
    archive: zipfile.ZipFile, by_name: dict[str, zipfile.ZipInfo]
) -> tuple[str, Any, list[Any]]:
    """poses.json's folder in the archive, its default camera id, and its image entries (as
    given: `{"camera_id": int, "images": [...]}`, or `{file: 4x4}`)."""
    poses_name = next((n for n in by_name if PurePosixPath(n).name == "poses.json"), None)
    if poses_name is None:
        raise field_error("file", "the archive has no poses.json")
    try:
        poses = json.loads(_read_entry(archive, by_name[poses_name], field="poses.json"))
    except (ValueError, RecursionError) as exc:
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
    return base, default_camera, entries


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
    archive = _open_archive(data, max_bytes)
    by_name = {i.filename: i for i in archive.infolist() if not i.is_dir()}
    base, default_camera, entries = _pose_entries(archive, by_name)
    prepared = []
    for k, entry in enumerate(entries):
        at = f"poses.json.images.{k}"
        if not isinstance(entry, dict):
            raise field_error(at, 'expected {"file", "T_robot_flange"}')
        if not isinstance(entry.get("file"), str):
            raise field_error(f"{at}.file", "missing (a file name in the archive)")
        name = entry["file"] if base in ("", ".") else f"{base}/{entry['file']}"
        if name not in by_name:
            raise field_error(f"{at}.file", f"{entry['file']!r} is not in the archive")
        blob = _read_entry(archive, by_name[name], field=f"{at}.file")
        media, w, h = checked_bytes(blob, max_pixels=max_pixels, field=f"{at}.file")
        camera_id, pose = checked_meta(
            session,
            project_id,
            entry.get("camera_id", default_camera),
            entry.get("T_robot_flange"),
            prefix=at,
        )
        prepared.append((entry["file"], blob, media, w, h, camera_id, pose))
    images = []
    for file_name, blob, media, w, h, camera_id, pose in prepared:
        image = stored_image(
            images_dir,
            blob,
            media,
            project_id=project_id,
            camera_id=camera_id,
            file_name=file_name,
            width=w,
            height=h,
            T_robot_flange=pose,
        )
        session.add(image)
        images.append(image)
    session.commit()
    return images
