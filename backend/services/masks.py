"""Masks of an image: the machine's (label jobs, corrections) and a person's edits, which win."""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from backend.auth import Principal
from backend.errors import field_error
from backend.orm import Annotation, Image, Instance, Mask
from backend.schemas_labeling import MaskEdit
from backend.services.common import delete_row, get_in_project
from backend.services.images import get_image


def list_masks(
    session: Session, principal: Principal, *, project_id: int, image_id: int
) -> list[Mask]:
    """Every mask of an image (machine and human)."""
    get_image(session, principal, project_id=project_id, image_id=image_id)
    return list(
        session.execute(select(Mask).where(Mask.image_id == image_id).order_by(Mask.id)).scalars()
    )


def _drawn_mask(body: MaskEdit, image: Image) -> np.ndarray:
    """The edit's (H, W) bool mask: its RLE decoded, or its polygon (px) filled."""
    import cv2

    from workers.labeling.coco import decode_rle

    if (body.rle is None) == (body.polygon is None):
        raise field_error("rle", "give exactly one of rle or polygon")
    if body.rle is not None:
        if list(body.rle.get("size", [])) != [image.height, image.width]:
            raise field_error("rle.size", f"must be [{image.height}, {image.width}]")
        try:
            return decode_rle(body.rle)
        except (ValueError, TypeError) as exc:
            raise field_error("rle.counts", f"does not decode: {exc}") from exc
    poly = np.asarray(body.polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
        raise field_error("polygon", "expected at least 3 finite [u, v] points")
    canvas = np.zeros((image.height, image.width), np.uint8)
    cv2.fillPoly(canvas, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    return canvas.astype(bool)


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
    session: Session, principal: Principal, *, project_id: int, image_id: int, body: MaskEdit
) -> Mask:
    """A person's mask for one DLO in one image (replaces their earlier edit of it)."""
    from workers.labeling.coco import encode_rle, rle_area, rle_bbox

    image = get_image(session, principal, project_id=project_id, image_id=image_id, write=True)
    owner = _source_of(session, body, project_id=project_id, image_id=image_id)
    rle = encode_rle(_drawn_mask(body, image))
    id_field = "instance_id" if body.source == "instance" else "annotation_id"
    session.execute(
        delete(Mask).where(
            Mask.image_id == image_id,
            Mask.origin == "human",
            getattr(Mask, id_field) == body.source_id,
        )
    )
    row = Mask(
        project_id=project_id,
        image_id=image_id,
        source=body.source,
        category=owner.category,
        origin="human",
        rle=rle,
        area=rle_area(rle),
        bbox=rle_bbox(rle),
        score=None,
        correction="human",
        **{id_field: body.source_id},
    )
    session.add(row)
    session.commit()
    return row


def delete_mask(session: Session, principal: Principal, *, project_id: int, mask_id: int) -> None:
    """Delete one mask."""
    delete_row(
        session,
        get_in_project(session, principal, Mask, mask_id, project_id=project_id, write=True),
    )
