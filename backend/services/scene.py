"""The 3D scene descriptions of projects and planning sessions (docs/SCENE.md), their cheap
versions (the viewer polls them), a step's motion, image thumbnails and the stored recording
trajectory.

The viewer process calls `project_scene`, `session_scene`, `project_scene_version`,
`session_scene_version` and `step_motion` directly on its own database session; the REST routes
(backend/routes/scene.py) call the same functions.
"""

from __future__ import annotations

import hashlib
import os
import uuid
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import NotFound
from backend.orm import (
    Camera,
    Image,
    Instance,
    Mask,
    PlanningSession,
    PlanningStep,
    Project,
    Recording,
    Refinement,
)
from backend.services.calibration import calibration_of, checked_matrix
from backend.services.cameras import camera_intrinsics
from backend.services.common import check_version, commit_versioned, expected_version, value_error
from backend.services.images import get_image, stored_pixels
from backend.services.planning import get_session
from backend.services.recordings import calibrations_by_recording
from workers.labeling.trajectory import ellipsoid_trajectory
from workers.viewing.scene import ImageInfo, InstanceInfo, RefinementInfo, motion_frames
from workers.viewing.scene import project_scene as build_project_scene
from workers.viewing.scene import session_scene as build_session_scene

THUMBNAIL_SIZES = (16, 512)  # a thumbnail's longest side, px: the bounds the route accepts
THUMBNAIL_QUALITY = 85  # JPEG quality


def _digest(values: Any) -> str:
    """A short stable tag of a tuple of aggregate values."""
    return hashlib.sha256(repr(values).encode()).hexdigest()[:20]


def _aggregates(model: Any, where: Any, *, updated: bool = True) -> list[Any]:
    """Scalar subqueries: the rows' count, max id (and max updated_at) under `where`."""
    cols = [func.count(model.id), func.max(model.id)]
    if updated:
        cols.append(func.max(model.updated_at))
    return [select(c).where(where).scalar_subquery() for c in cols]


def project_scene_version(session: Session, project_id: int) -> str:
    """A tag that changes whenever the project's scene would (also its ETag): from one query of
    aggregates (the project row's version; the count, max id and max updated_at of its
    cameras, images, instances and recordings; its masks' count and max id, as the scene shows
    only how many each image has; its latest refinement id). No access check: call
    `project_scene` for the caller first. NotFound when the project is gone."""
    pid = project_id
    stmt = select(
        Project.version,
        Project.updated_at,
        *_aggregates(Camera, Camera.project_id == pid),
        *_aggregates(Image, Image.project_id == pid),
        *_aggregates(Instance, Instance.project_id == pid),
        *_aggregates(Mask, Mask.project_id == pid, updated=False),  # (the scene counts them)
        *_aggregates(Refinement, Refinement.project_id == pid, updated=False),
        *_aggregates(Recording, Recording.project_id == pid),  # (their own calibrations)
    ).where(Project.id == pid)
    row = session.execute(stmt).first()
    if row is None:
        raise NotFound(f"project {project_id} not found")
    return _digest(tuple(row))


def check_session(session: Session, principal: Principal, session_id: int) -> None:
    """NotFound unless the caller may see the planning session (backend.services.planning.
    get_session: a project's members, else its creator; admins)."""
    get_session(session, principal, session_id=session_id)


def session_scene_version(session: Session, session_id: int) -> str:
    """A tag that changes whenever the session's scene would: from one query (the session row's
    updated_at, its steps' count, max id and max updated_at, and its project's version for the
    table plane). No access check: call `session_scene` for the caller first. NotFound when
    the session is gone."""
    sid = session_id
    project_version = (
        select(Project.version).where(Project.id == PlanningSession.project_id).scalar_subquery()
    )
    stmt = select(
        PlanningSession.updated_at,
        project_version,
        *_aggregates(PlanningStep, PlanningStep.session_id == sid),
    ).where(PlanningSession.id == sid)
    row = session.execute(stmt).first()
    if row is None:
        raise NotFound(f"planning session {session_id} not found")
    return _digest(tuple(row))


def project_scene(session: Session, principal: Principal, project_id: int) -> dict[str, Any]:
    """The project's scene (docs/SCENE.md) for a caller who may see the project (404
    otherwise; viewers may): one query per table, whatever the number of images."""
    project = get_project_for(session, principal, project_id)
    version = project_scene_version(session, project_id)
    calib = calibration_of(project)
    cameras = {
        c.id: camera_intrinsics(c)
        for c in session.execute(select(Camera).where(Camera.project_id == project_id)).scalars()
    }
    n_masks = dict(
        session.execute(
            select(Mask.image_id, func.count(Mask.id))
            .where(Mask.project_id == project_id)
            .group_by(Mask.image_id)
        ).all()
    )
    images = [
        ImageInfo(
            id=r.id,
            file_name=r.file_name,
            camera_id=r.camera_id,
            width=r.width,
            height=r.height,
            T_robot_flange=r.T_robot_flange,
            n_masks=int(n_masks.get(r.id, 0)),
            recording_id=r.recording_id,
        )
        for r in session.execute(
            select(
                Image.id,
                Image.file_name,
                Image.camera_id,
                Image.width,
                Image.height,
                Image.T_robot_flange,
                Image.recording_id,
            )
            .where(Image.project_id == project_id)
            .order_by(Image.id)
        )
    ]
    instances = [
        InstanceInfo(
            id=i.id,
            category=i.category,
            diameter=i.diameter,
            frame=i.frame,
            points=i.points,
            recording_id=i.recording_id,
        )
        for i in session.execute(
            select(Instance).where(Instance.project_id == project_id).order_by(Instance.id)
        ).scalars()
    ]
    ref = session.execute(
        select(Refinement)
        .where(Refinement.project_id == project_id)
        .order_by(Refinement.id.desc())
        .limit(1)
    ).scalar()
    refinement = (
        None
        if ref is None
        else RefinementInfo(
            id=ref.id,
            job_id=ref.job_id,
            created_at=ref.created_at.isoformat(),
            instances=list(ref.instances or []),
            views=list(ref.views or []),
            info=dict(ref.info or {}),
        )
    )
    return build_project_scene(
        project={"id": project.id, "name": project.name},
        calibration=calib,
        cameras=cameras,
        images=images,
        instances=instances,
        refinement=refinement,
        trajectory=project.trajectory,
        version=version,
        recordings={
            rid: c for rid, c in calibrations_by_recording(session, project).items() if rid
        },
    )


def _table_z(session: Session, row: PlanningSession) -> float:
    """The session's table plane: its own `table_z` setting, else its project's table_z (0
    without a project)."""
    own = (row.options or {}).get("table_z")
    if own is not None:
        return float(own)
    if row.project_id is None:
        return 0.0
    z = session.execute(select(Project.table_z).where(Project.id == row.project_id)).scalar()
    return float(z or 0.0)


def session_scene(session: Session, principal: Principal, session_id: int) -> dict[str, Any]:
    """The planning session's scene (docs/SCENE.md) for a caller who may see the session (its
    owner or an admin; 404 otherwise), on the table plane of its project (z = 0 without one)."""
    row = get_session(session, principal, session_id=session_id)
    version = session_scene_version(session, session_id)
    steps = [
        {
            "index": s.index,
            "error": s.error,
            "observed": s.observed,
            "predicted": s.predicted,
            "action": s.action,
            "info": s.info,
        }
        for s in session.execute(
            select(PlanningStep)
            .where(PlanningStep.session_id == session_id)
            .order_by(PlanningStep.index)
        ).scalars()
    ]
    return build_session_scene(
        session={
            "id": row.id,
            "name": row.name,
            "project_id": row.project_id,
            "length": row.length,
            "mass": row.mass,
        },
        target=row.target,
        steps=steps,
        table_z=_table_z(session, row),
        version=version,
    )


def step_motion(
    session: Session, principal: Principal, session_id: int, index: int, *, dt: float = 0.02
) -> dict[str, Any]:
    """The analytical model's motion of step `index`'s observed shape under its action, with
    the session's parameters (`motion_frames`: {"frames", "dt"}, plus "index"); 404 for a step
    that does not exist or has no action."""
    row = get_session(session, principal, session_id=session_id)
    step = session.execute(
        select(PlanningStep).where(
            PlanningStep.session_id == session_id, PlanningStep.index == index
        )
    ).scalar()
    if step is None:
        raise NotFound(f"planning session {session_id} has no step {index}")
    if step.action is None:
        raise NotFound(f"step {index} of planning session {session_id} has no action")
    out = motion_frames(
        step.observed,
        step.action,
        (row.kd, row.kb, row.length, row.mass),
        table_z=_table_z(session, row),
        dt=dt,
    )
    return {"index": index, **out}


# --- thumbnails ----------------------------------------------------------------------------------
def thumbnail(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    image_id: int,
    size: int,
    data_dir: Path,
    images_dir: Path,
) -> bytes:
    """A JPEG of the image as stored (its pixel grid: an EXIF orientation is not applied, as
    everywhere the pixels are read), its longest side `size` px (never larger than the image),
    cached under data_dir/thumbnails by the image's sha256 and size. 404 as the image, 410 when
    its stored file is gone or no longer decodes."""
    image = get_image(session, principal, project_id=project_id, image_id=image_id)
    path = data_dir / "thumbnails" / f"{image.sha256}-{int(size)}.jpg"
    try:
        return path.read_bytes()
    except FileNotFoundError:
        pass
    rgb = stored_pixels(images_dir, image)
    h, w = rgb.shape[:2]
    scale = min(1.0, size / max(h, w))
    tw, th = max(1, round(w * scale)), max(1, round(h * scale))
    small = cv2.resize(rgb, (tw, th), interpolation=cv2.INTER_AREA) if scale < 1 else rgb
    ok, buf = cv2.imencode(
        ".jpg",
        cv2.cvtColor(small, cv2.COLOR_RGB2BGR),
        [cv2.IMWRITE_JPEG_QUALITY, THUMBNAIL_QUALITY],
    )
    if not ok:  # (never for a decoded RGB image)
        raise RuntimeError("thumbnail: JPEG encoding failed")
    data = buf.tobytes()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{uuid.uuid4().hex}.tmp")  # (one per writer: threads, processes)
    tmp.write_bytes(data)
    os.replace(tmp, path)  # (atomic: a concurrent reader sees the whole file or none)
    return data


# --- the stored trajectory -----------------------------------------------------------------------
def _trajectory_out(project: Project) -> dict[str, Any]:
    """The stored trajectory as GET returns it: {"request": {...} | None, "poses":
    [{"T_robot_flange", "T_robot_camera"}, ...], "version": the project row's}."""
    T_fc = np.asarray(calibration_of(project)["T_flange_camera"], np.float64)
    stored = project.trajectory or {}
    poses = [
        {
            "T_robot_flange": np.asarray(T, np.float64).tolist(),
            "T_robot_camera": (np.asarray(T, np.float64) @ T_fc).tolist(),
        }
        for T in stored.get("poses") or []
    ]
    return {"request": stored.get("request"), "poses": poses, "version": project.version}


def get_trajectory(session: Session, principal: Principal, *, project_id: int) -> dict[str, Any]:
    """The project's stored recording trajectory (no poses when none is stored)."""
    return _trajectory_out(get_project_for(session, principal, project_id))


def put_trajectory(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    request: dict[str, Any] | None,
    flange_poses: list[Any] | None,
    if_match: str | None = None,
) -> dict[str, Any]:
    """Store the project's recording trajectory: planned from `request` (the body of POST
    /projects/{pid}/trajectory) with the project's hand-eye calibration, or the given flange
    poses (4x4 each). The flange poses are stored: the planned frustums follow a later
    calibration change. With If-Match, only at that project version (409 otherwise)."""
    project = get_project_for(session, principal, project_id, write=True)
    check_version(project, expected_version(if_match, None))
    if request is not None:
        T_fc = np.asarray(calibration_of(project)["T_flange_camera"], np.float64)
        try:
            poses = ellipsoid_trajectory(
                request["center"],
                request["axes"],
                request["zenith"],
                request["azimuth"],
                request["count"],
                T_flange_camera=T_fc,
            )
        except ValueError as exc:
            raise value_error(exc) from exc
        flange = [p.T_robot_flange.tolist() for p in poses]
    else:
        flange = [
            checked_matrix(T, f"poses.{k}.T_robot_flange") for k, T in enumerate(flange_poses or [])
        ]
    project.trajectory = {"request": request, "poses": flange}
    commit_versioned(session, project)
    return _trajectory_out(project)
