"""Masks of an image: the machine's (label jobs, corrections) and a person's edits, which win
(one per DLO and image, edited in place under a version)."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.auth import Principal
from backend.errors import Conflict, field_error
from backend.orm import Annotation, Image, Instance, Mask
from backend.schemas_labeling import MaskEdit, MaskUpdate, RleIn
from backend.services.common import (
    check_version,
    delete_row,
    expected_version,
    get_in_project,
    lock_row,
    update_row,
)
from backend.services.images import get_image


def list_masks(
    session: Session, principal: Principal, *, project_id: int, image_id: int
) -> list[Mask]:
    """Every mask of an image (machine and human)."""
    get_image(session, principal, project_id=project_id, image_id=image_id)
    return list(
        session.execute(select(Mask).where(Mask.image_id == image_id).order_by(Mask.id)).scalars()
    )


class _Drawing(Protocol):
    rle: RleIn | None
    polygon: list[list[float]] | None


def _drawn_mask(body: _Drawing, image: Image) -> np.ndarray:
    """The edit's (H, W) bool mask: its RLE decoded, or its polygon (px) filled."""
    import cv2

    from workers.labeling.coco import decode_rle

    if (body.rle is None) == (body.polygon is None):
        raise field_error("rle", "give exactly one of rle or polygon")
    if body.rle is not None:
        if list(body.rle.size) != [image.height, image.width]:  # (checked before decoding)
            raise field_error("rle.size", f"must be [{image.height}, {image.width}]")
        try:
            return decode_rle(body.rle.model_dump())
        except (ValueError, TypeError) as exc:
            raise field_error("rle.counts", f"does not decode: {exc}") from exc
    poly = np.asarray(body.polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
        raise field_error("polygon", "expected at least 3 finite [u, v] points")
    canvas = np.zeros((image.height, image.width), np.uint8)
    cv2.fillPoly(canvas, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    return canvas.astype(bool)


def _drawn_columns(body: _Drawing, image: Image) -> dict[str, Any]:
    """The columns of a person's drawing: its RLE, area and bbox."""
    from workers.labeling.coco import encode_rle, rle_area, rle_bbox

    rle = encode_rle(_drawn_mask(body, image))
    return {"rle": rle, "area": rle_area(rle), "bbox": rle_bbox(rle)}


def _source_of(
    session: Session, body: MaskEdit, *, project_id: int, image_id: int
) -> Instance | Annotation:
    """The instance of the project or the annotation of the image the edit is of (422 else)."""
    if body.source == "instance":
        owner: Any = session.get(Instance, body.source_id)
        ok = owner is not None and owner.project_id == project_id
    else:
        owner = session.get(Annotation, body.source_id)
        ok = owner is not None and owner.image_id == image_id
    if not ok:
        raise field_error(
            "source_id", f"{body.source} {body.source_id} does not belong to this image"
        )
    return owner


def save_human_mask(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    image_id: int,
    body: MaskEdit,
    if_match: str | None = None,
) -> Mask:
    """A person's mask for one DLO in one image. It replaces their earlier edit of that DLO in
    place (the row keeps its id, its version goes up); with If-Match or the body's `version`,
    only while that edit is at that version (409 otherwise, or when there is none yet)."""
    expected = expected_version(if_match, body.version)
    image = get_image(session, principal, project_id=project_id, image_id=image_id, write=True)
    owner = _source_of(session, body, project_id=project_id, image_id=image_id)
    columns = _drawn_columns(body, image)
    id_field = "instance_id" if body.source == "instance" else "annotation_id"
    # one person's edit per DLO and image: two first edits at once must not both insert
    lock_row(session, type(owner), body.source_id)
    earlier = list(
        session.execute(
            select(Mask)
            .where(
                Mask.image_id == image_id,
                Mask.origin == "human",
                getattr(Mask, id_field) == body.source_id,
            )
            .order_by(Mask.id)
            .execution_options(populate_existing=True)
        ).scalars()
    )
    if not earlier:
        if expected is not None:
            raise Conflict(
                f"{body.source} {body.source_id} has no person's mask in image {image_id} yet "
                f"(If-Match named version {expected}): save it without a version"
            )
        row = Mask(
            project_id=project_id,
            image_id=image_id,
            source=body.source,
            category=owner.category,
            origin="human",
            score=None,
            correction="human",
            **columns,
            **{id_field: body.source_id},
        )
        session.add(row)
        session.commit()
        return row
    row, *extra = earlier
    for duplicate in extra:  # (older releases could leave two)
        session.delete(duplicate)
    return update_row(session, row, {**columns, "category": owner.category}, expected=expected)


def update_mask(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    mask_id: int,
    body: MaskUpdate,
    if_match: str | None = None,
) -> Mask:
    """Redraw a person's mask (RLE or polygon); with If-Match or the body's `version`, only
    while it is at that version (409 otherwise). A machine mask is not edited in place (a
    later label job replaces it): 409 saying to save a person's edit instead."""
    expected = expected_version(if_match, body.version)
    mask = get_in_project(session, principal, Mask, mask_id, project_id=project_id, write=True)
    if mask.origin != "human":
        raise Conflict(
            f"mask {mask_id} is the machine's (a later label job replaces it): save a person's "
            f"edit with POST /projects/{project_id}/images/{mask.image_id}/masks instead"
        )
    check_version(mask, expected)
    columns = _drawn_columns(body, session.get_one(Image, mask.image_id))
    return update_row(session, mask, columns, expected=expected)


def delete_mask(session: Session, principal: Principal, *, project_id: int, mask_id: int) -> None:
    """Delete one mask."""
    delete_row(
        session,
        get_in_project(session, principal, Mask, mask_id, project_id=project_id, write=True),
    )
