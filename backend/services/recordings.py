"""Recordings: several recorded scenes in one project (each with its images, 3D instances and,
where it differs, its own calibration), the poses to record along (an ellipsoidal trajectory),
and the import of a recorded zip of images with their poses.

Images and instances without a recording form the project's default recording (id None): it
has the project's calibration. An instance labels only the posed images of its own recording.
"""

from __future__ import annotations

import io
import json
import lzma
import zipfile
import zlib
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import Conflict, PayloadTooLarge, Unprocessable, field_error
from backend.orm import Image, Instance, Project, Recording
from backend.schemas_labeling import TrajectoryRequest
from backend.schemas_recordings import (
    RecordingCalibrationSet,
    RecordingCreate,
    RecordingUpdate,
)
from backend.services.calibration import calibration_of, checked_matrix
from backend.services.common import (
    check_version,
    checked_recording,
    commit_versioned,
    delete_row,
    expected_version,
    get_in_project,
    paginate,
    update_row,
    value_error,
)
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
) -> tuple[str, Any, list[Any], Any]:
    """poses.json's folder in the archive, its default camera id, its image entries (as
    given: `{"camera_id": int, "recording_id": int, "images": [...]}`, or `{file: 4x4}`) and
    its recording id (None where it names none)."""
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
    recording = None
    if "images" in poses:
        default_camera = poses.get("camera_id")
        recording = poses.get("recording_id")
        entries = poses["images"]
    else:
        default_camera = None
        entries = [{"file": k, "T_robot_flange": v} for k, v in poses.items()]
    if not isinstance(entries, list) or not entries:
        raise field_error("poses.json.images", "expected a non-empty list")
    return base, default_camera, entries, recording


def _checked_entry(
    session: Session,
    project_id: int,
    archive: zipfile.ZipFile,
    k: int,
    entry: Any,
    *,
    by_name: dict[str, zipfile.ZipInfo],
    base: str,
    default_camera: Any,
    max_pixels: int,
) -> tuple[str, bytes, str, int, int, int | None, Any]:
    """poses.json's entry k checked against the archive and the project: (file name, bytes,
    media type, width, height, camera id, pose); a 422 naming what is wrong with it."""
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
    return entry["file"], blob, media, w, h, camera_id, pose


def import_recording(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    data: bytes,
    images_dir: Path,
    max_pixels: int,
    max_bytes: int,
    recording_id: int | None = None,
) -> list[Image]:
    """A zip of images plus `poses.json`; all of it is checked before anything is stored, and
    one 422 lists every entry's problems. The images go to `recording_id` (the form field) or
    poses.json's "recording_id" (422 naming it when it is not one of this project's, or when
    the two disagree); neither: the project's default recording."""
    get_project_for(session, principal, project_id, write=True)
    recording_id = checked_recording(session, project_id, recording_id, "recording_id")
    archive = _open_archive(data, max_bytes)
    by_name = {i.filename: i for i in archive.infolist() if not i.is_dir()}
    base, default_camera, entries, in_zip = _pose_entries(archive, by_name)
    in_zip = checked_recording(session, project_id, in_zip, "poses.json.recording_id")
    if recording_id is not None and in_zip is not None and in_zip != recording_id:
        raise field_error(
            "recording_id",
            f"is {recording_id} but poses.json names recording {in_zip}: give one of them",
        )
    recording_id = recording_id if recording_id is not None else in_zip
    prepared = []
    problems: list[Any] = []  # every entry's, so that one answer lists all there is to fix
    for k, entry in enumerate(entries):
        try:
            prepared.append(
                _checked_entry(
                    session, project_id, archive, k, entry,
                    by_name=by_name, base=base, default_camera=default_camera,
                    max_pixels=max_pixels,
                )
            )  # fmt: skip
        except Unprocessable as exc:
            problems.extend(exc.detail if isinstance(exc.detail, list) else [exc.detail])
    if problems:
        raise Unprocessable(problems)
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
            recording_id=recording_id,
        )
        session.add(image)
        images.append(image)
    session.commit()
    return images


# --- recordings: rows, their contents, their calibration -------------------------------------
CALIBRATION_FIELDS = ("T_robot_tracker", "T_flange_camera", "table_z")


def recording_calibration(project: Project, recording: Recording | None) -> dict[str, Any]:
    """The calibration a recording's images and instances use: its own fields where it set
    them, the project's for the others (`calibration_of`'s shape, plus `own`: the fields it
    sets itself; None: the default recording, the project's calibration)."""
    calib = calibration_of(project)
    if recording is None:
        return {**calib, "own": []}
    own = [f for f in CALIBRATION_FIELDS if getattr(recording, f) is not None]
    for f in own:
        value = getattr(recording, f)
        calib[f] = float(value) if f == "table_z" else value
    calib["info"] = recording.calibration_info or {}
    calib["version"] = recording.version
    calib["own"] = own
    return calib


def calibrations_by_recording(
    session: Session, project: Project
) -> dict[int | None, dict[str, Any]]:
    """`recording_calibration` of every recording of the project, by id (None: the default)."""
    out: dict[int | None, dict[str, Any]] = {None: recording_calibration(project, None)}
    stmt = select(Recording).where(Recording.project_id == project.id)
    for rec in session.execute(stmt).scalars():
        out[rec.id] = recording_calibration(project, rec)
    return out


def _counts(session: Session, model: Any, project_id: int) -> dict[int | None, int]:
    """Rows of `model` (images or instances) of the project by recording id."""
    rows = session.execute(
        select(model.recording_id, func.count())
        .where(model.project_id == project_id)
        .group_by(model.recording_id)
    )
    return {rid: n for rid, n in rows}


def _public(recording: Recording, images: int, instances: int) -> dict[str, Any]:
    return {
        "id": recording.id,
        "project_id": recording.project_id,
        "name": recording.name,
        "images": images,
        "instances": instances,
        "own_calibration": any(getattr(recording, f) is not None for f in CALIBRATION_FIELDS),
        "version": recording.version,
        "created_at": recording.created_at,
    }


def _public_one(session: Session, recording: Recording) -> dict[str, Any]:
    def count(model: Any) -> int:
        stmt = select(func.count()).where(model.recording_id == recording.id)
        return int(session.execute(stmt).scalar_one())

    return _public(recording, count(Image), count(Instance))


def create_recording(
    session: Session, principal: Principal, *, project_id: int, body: RecordingCreate
) -> dict[str, Any]:
    """A new, empty recording of the project (with the project's calibration)."""
    get_project_for(session, principal, project_id, write=True)
    recording = Recording(project_id=project_id, name=body.name)
    session.add(recording)
    session.commit()
    return _public(recording, 0, 0)


def list_recordings(
    session: Session, principal: Principal, *, project_id: int, offset: int, limit: int
) -> dict[str, Any]:
    """The project's recordings in id order, each with its image and instance counts; the
    page's `default` counts what has no recording (the project's default recording)."""
    get_project_for(session, principal, project_id)
    stmt = select(Recording).where(Recording.project_id == project_id).order_by(Recording.id)
    page = paginate(session, stmt, offset=offset, limit=limit)
    images, instances = _counts(session, Image, project_id), _counts(session, Instance, project_id)
    page["items"] = [_public(r, images.get(r.id, 0), instances.get(r.id, 0)) for r in page["items"]]
    page["default"] = {"images": images.get(None, 0), "instances": instances.get(None, 0)}
    return page


def get_recording_row(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    recording_id: int,
    write: bool = False,
) -> Recording:
    """A recording of a project the caller may see (404 otherwise)."""
    return get_in_project(
        session, principal, Recording, recording_id, project_id=project_id, write=write
    )


def get_recording(
    session: Session, principal: Principal, *, project_id: int, recording_id: int
) -> dict[str, Any]:
    """One recording with its counts."""
    row = get_recording_row(session, principal, project_id=project_id, recording_id=recording_id)
    return _public_one(session, row)


def update_recording(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    recording_id: int,
    body: RecordingUpdate,
    if_match: str | None = None,
) -> dict[str, Any]:
    """Rename a recording (If-Match or the body's `version`: only at that version, 409)."""
    expected = expected_version(if_match, body.version)
    row = get_recording_row(
        session, principal, project_id=project_id, recording_id=recording_id, write=True
    )
    changes = body.model_dump(exclude_unset=True, exclude={"version"})
    return _public_one(session, update_row(session, row, changes, expected=expected))


def delete_recording(
    session: Session, principal: Principal, *, project_id: int, recording_id: int
) -> None:
    """Delete an empty recording; 409 naming what it still holds otherwise (its images and
    instances would go with it: move or delete them first)."""
    row = get_recording_row(
        session, principal, project_id=project_id, recording_id=recording_id, write=True
    )
    held = _public_one(session, row)
    if held["images"] or held["instances"]:
        raise Conflict(
            f"recording {recording_id} still holds {held['images']} image(s) and "
            f"{held['instances']} instance(s): delete them or move them to another recording "
            "(PATCH their recording_id) first"
        )
    delete_row(session, row)


def get_recording_calibration(
    session: Session, principal: Principal, *, project_id: int, recording_id: int
) -> dict[str, Any]:
    """The calibration the recording's images and instances use (`recording_calibration`)."""
    row = get_recording_row(session, principal, project_id=project_id, recording_id=recording_id)
    return recording_calibration(session.get_one(Project, project_id), row)


def set_recording_calibration(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    recording_id: int,
    body: RecordingCalibrationSet,
    if_match: str | None = None,
) -> dict[str, Any]:
    """Replace the recording's own calibration: the fields given (matrices checked as for the
    project's) are its own, those left out or null follow the project's. With If-Match or the
    body's `version`, only while the recording is at that version (409 otherwise)."""
    expected = expected_version(if_match, body.version)
    row = get_recording_row(
        session, principal, project_id=project_id, recording_id=recording_id, write=True
    )
    check_version(row, expected)
    for name in ("T_robot_tracker", "T_flange_camera"):
        value = getattr(body, name)
        setattr(row, name, None if value is None else checked_matrix(value, name))
    row.table_z = None if body.table_z is None else float(body.table_z)
    row.calibration_info = {"source": "set"}
    commit_versioned(session, row)
    return recording_calibration(session.get_one(Project, project_id), row)
