"""2D annotations of a project: a DLO clicked in one image (keypoints in px, width in px)."""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from backend.auth import Principal
from backend.errors import field_error
from backend.orm import Annotation, Image, Project
from backend.schemas_labeling import AnnotationCreate, AnnotationUpdate
from backend.services.common import (
    delete_row,
    expected_version,
    get_in_project,
    list_in_project,
    update_row,
)
from backend.services.images import get_image
from backend.services.instances import check_category, checked_points


def uv_margin_px(width: int, height: int) -> float:
    """How far outside an image a 2D point may lie: a tenth of its larger side, at least 32 px.
    A DLO runs off the image's edge, and clicks beside it near the edge, or a centreline a
    script projected, lie a few px outside; a point farther out is a mistake (u and v swapped,
    another image's size)."""
    return max(32.0, 0.1 * max(width, height))


def check_uv(points: list[list[float]], image: Image) -> None:
    """422 unless the [u, v] px points lie within `uv_margin_px` of the image, one inside it."""
    P = checked_points(points, 2)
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
    body: AnnotationCreate,
) -> Annotation:
    """A DLO clicked in one image (2D keypoints in px, width in px)."""
    image = get_image(session, principal, project_id=project_id, image_id=image_id, write=True)
    check_category(session.get_one(Project, project_id), body.category)
    check_uv(body.points, image)
    annotation = Annotation(project_id=project_id, image_id=image_id, **body.model_dump())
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
    return get_in_project(
        session, principal, Annotation, annotation_id, project_id=project_id, write=write
    )


def update_annotation(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    annotation_id: int,
    body: AnnotationUpdate,
    if_match: str | None = None,
) -> Annotation:
    """Change a 2D annotation (the fields given); with If-Match or the body's `version`, only
    while it is at that version (409 otherwise)."""
    expected = expected_version(if_match, body.version)
    annotation = get_annotation(
        session, principal, project_id=project_id, annotation_id=annotation_id, write=True
    )
    changes = body.model_dump(exclude_unset=True, exclude={"version"})
    if "category" in changes:
        check_category(session.get_one(Project, project_id), changes["category"])
    if "points" in changes:
        check_uv(changes["points"], session.get_one(Image, annotation.image_id))
    return update_row(session, annotation, changes, expected=expected)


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
    where = () if image_id is None else (Annotation.image_id == image_id,)
    return list_in_project(
        session,
        principal,
        Annotation,
        project_id=project_id,
        offset=offset,
        limit=limit,
        where=where,
    )


def delete_annotation(
    session: Session, principal: Principal, *, project_id: int, annotation_id: int
) -> None:
    """Delete a 2D annotation and its masks."""
    annotation = get_annotation(
        session, principal, project_id=project_id, annotation_id=annotation_id, write=True
    )
    delete_row(session, annotation)
