"""The review queue: a person's decision on each machine mask ("accepted" or "rejected", or
back to "pending"), stored with who and when, and the queue of masks to decide, lowest score
first, with what the review page draws.

Rules (docs/REVIEW.md):
- A decided machine mask is kept as it is by later label jobs: a job replaces only the pending
  machine masks of its images and writes no new mask for a DLO whose mask in that image was
  decided (`backend.jobs.label.write_masks`). Setting a mask back to "pending" lets the next
  job replace it.
- Exports (and training sets) leave rejected masks out (`backend.services.export`).
- An image is "done" when it has at least one mask and every one of its masks is decided; a
  person's mask counts as accepted unless someone rejected it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import ColumnElement, and_, case, func, or_, select
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.orm import Annotation, Camera, Image, Instance, Mask, Project, Recording, utcnow
from backend.schemas_recordings import ReviewDecision
from backend.services.cameras import camera_intrinsics
from backend.services.common import expected_version, get_in_project, update_row
from backend.services.recordings import recording_calibration
from workers.labeling.pipeline import centreline_from_touch_points, touch_points_in_robot_frame
from workers.labeling.projection import project_points

ORIGINS = ("machine", "human", "all")
DECISIONS = ("pending", "accepted", "rejected")


def decided() -> ColumnElement[bool]:
    """The WHERE of a decided mask: a machine mask accepted or rejected, or a person's mask
    (accepted unless rejected)."""
    return or_(Mask.review != "pending", Mask.origin == "human")


def set_review(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    mask_id: int,
    body: ReviewDecision,
    if_match: str | None = None,
) -> Mask:
    """Store a decision on a mask, with who and when ("pending": undecided again, who and when
    cleared); with If-Match or the body's `version`, only at that version (409 otherwise)."""
    expected = expected_version(if_match, body.version)
    mask = get_in_project(session, principal, Mask, mask_id, project_id=project_id, write=True)
    pending = body.decision == "pending"
    changes = {
        "review": body.decision,
        "reviewed_by": None if pending else principal.user_id,
        "reviewed_at": None if pending else utcnow(),
    }
    return update_row(session, mask, changes, expected=expected)


def review_counts(session: Session, project_id: int) -> dict[str, Any]:
    """Images of the project, those with masks, those done (every mask decided), and the
    machine masks by decision."""
    images = session.execute(
        select(func.count()).where(Image.project_id == project_id)
    ).scalar_one()
    per_image = (
        select(
            Mask.image_id,
            func.count().label("n"),
            func.sum(case((decided(), 1), else_=0)).label("decided"),
        )
        .where(Mask.project_id == project_id)
        .group_by(Mask.image_id)
        .subquery()
    )
    with_masks, done = session.execute(
        select(
            func.count(),
            func.coalesce(func.sum(case((per_image.c.n == per_image.c.decided, 1), else_=0)), 0),
        ).select_from(per_image)
    ).one()
    by_review = dict.fromkeys(DECISIONS, 0)
    for review, n in session.execute(
        select(Mask.review, func.count())
        .where(Mask.project_id == project_id, Mask.origin == "machine")
        .group_by(Mask.review)
    ):
        by_review[review] = by_review.get(review, 0) + n
    return {
        "images": int(images),
        "images_with_masks": int(with_masks),
        "images_done": int(done),
        "masks": by_review,
    }


def _centrelines(session: Session, project: Project, masks: list[Mask]) -> dict[int, Any]:
    """Each mask's DLO centreline in its image (px, (N, 2) as lists), where it is known: a 2D
    annotation's points, or a 3D instance's centreline projected with its image's camera,
    pose and recording calibration (before any refinement the job made)."""
    out: dict[int, Any] = {}
    ann_ids = {m.annotation_id for m in masks if m.annotation_id is not None}
    inst_ids = {m.instance_id for m in masks if m.instance_id is not None}
    anns = {
        a.id: a
        for a in session.execute(select(Annotation).where(Annotation.id.in_(ann_ids))).scalars()
    }
    insts = {
        i.id: i
        for i in session.execute(select(Instance).where(Instance.id.in_(inst_ids))).scalars()
    }
    images = {
        im.id: im
        for im in session.execute(
            select(Image).where(Image.id.in_({m.image_id for m in masks}))
        ).scalars()
    }
    cameras: dict[int, Any] = {}
    calibs: dict[int | None, dict[str, Any]] = {}
    for m in masks:
        if m.annotation_id in anns:
            out[m.id] = anns[m.annotation_id].points
            continue
        inst, image = insts.get(m.instance_id or 0), images[m.image_id]
        if inst is None or image.camera_id is None or image.T_robot_flange is None:
            continue
        if image.camera_id not in cameras:
            cameras[image.camera_id] = camera_intrinsics(session.get_one(Camera, image.camera_id))
        rid = image.recording_id
        if rid not in calibs:
            rec = None if rid is None else session.get(Recording, rid)
            calibs[rid] = recording_calibration(project, rec)
        calib = calibs[rid]
        P = touch_points_in_robot_frame(
            inst.points, inst.frame, np.asarray(calib["T_robot_tracker"], float)
        )
        C = centreline_from_touch_points(P, inst.diameter, table_z=calib["table_z"])
        T_rc = np.asarray(image.T_robot_flange, float) @ np.asarray(calib["T_flange_camera"], float)
        uv, _ = project_points(C, T_rc, cameras[image.camera_id])
        uv = uv[np.isfinite(uv).all(1)]
        if len(uv) >= 2:
            out[m.id] = np.round(uv, 2).tolist()
    return out


def review_queue(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    offset: int,
    limit: int,
    image_id: int | None = None,
    instance_id: int | None = None,
    annotation_id: int | None = None,
    job_id: int | None = None,
    recording_id: int | None = None,
    review: str | None = None,
    origin: str = "machine",
) -> dict[str, Any]:
    """One page of the project's masks to review (machine masks; `origin` "human" or "all"
    for the others), lowest score first (no score last), then by id; filtered by image, 3D
    instance, 2D annotation, job, recording (0: the default one) and decision. With the
    project's `review_counts`."""
    project = get_project_for(session, principal, project_id)
    where: list[ColumnElement[bool]] = [Mask.project_id == project_id]
    if origin != "all":
        where.append(Mask.origin == origin)
    for column, value in (
        (Mask.image_id, image_id),
        (Mask.instance_id, instance_id),
        (Mask.annotation_id, annotation_id),
        (Mask.job_id, job_id),
        (Mask.review, review),
    ):
        if value is not None:
            where.append(column == value)
    if recording_id is not None:
        where.append(
            Image.recording_id.is_(None)
            if recording_id == 0
            else Image.recording_id == recording_id
        )
    base = (
        select(Mask, Image.recording_id).join(Image, Image.id == Mask.image_id).where(and_(*where))
    )
    total = session.execute(select(func.count()).select_from(base.subquery())).scalar_one()
    rows = session.execute(
        base.order_by(Mask.score.is_(None), Mask.score, Mask.id).offset(offset).limit(limit)
    ).all()
    masks = [r[0] for r in rows]
    lines = _centrelines(session, project, masks)
    items = []
    for mask, rec in rows:
        items.append(
            {
                "id": mask.id,
                "image_id": mask.image_id,
                "recording_id": rec,
                "source": mask.source,
                "instance_id": mask.instance_id,
                "annotation_id": mask.annotation_id,
                "category": mask.category,
                "origin": mask.origin,
                "score": mask.score,
                "bbox": mask.bbox,
                "area": mask.area,
                "rle": mask.rle,
                "job_id": mask.job_id,
                "review": mask.review,
                "reviewed_by": mask.reviewed_by,
                "reviewed_at": mask.reviewed_at,
                "version": mask.version,
                "centreline_px": lines.get(mask.id),
            }
        )
    return {
        "items": items,
        "total": int(total),
        "offset": offset,
        "limit": limit,
        "counts": review_counts(session, project_id),
    }


def decided_keys(session: Session, image_ids: list[int]) -> set[tuple[int, str, int | None]]:
    """(image id, source, instance or annotation id) of the decided machine masks of these
    images: what a label job keeps and writes no new mask for."""
    keys: set[tuple[int, str, int | None]] = set()
    for i in range(0, len(image_ids), 500):
        rows = session.execute(
            select(Mask.image_id, Mask.source, Mask.instance_id, Mask.annotation_id).where(
                Mask.image_id.in_(image_ids[i : i + 500]),
                Mask.origin == "machine",
                Mask.review != "pending",
            )
        )
        for image_id, source, inst, ann in rows:
            keys.add((image_id, source, inst if source == "instance" else ann))
    return keys
