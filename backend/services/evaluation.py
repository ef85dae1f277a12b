"""Ground truth import (COCO) and evaluation of the current masks against it."""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import ValidationError
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import field_error, validation_failed
from backend.orm import GroundTruthMask, Image
from backend.schemas_labeling import CocoGroundTruth
from backend.services.export import current_masks
from workers.labeling.coco import decode_rle, encode_rle, rle_area
from workers.labeling.evaluate import match_instances


def import_ground_truth(
    session: Session, principal: Principal, *, project_id: int, coco: dict[str, Any]
) -> dict[str, Any]:
    """Replace the project's ground truth with a COCO dict (images matched by file_name or id)."""
    from pycocotools import mask as mask_utils  # type: ignore[import-untyped]  # no stubs in the lock

    get_project_for(session, principal, project_id, write=True)
    if not isinstance(coco, dict) or not isinstance(coco.get("annotations"), list):
        raise field_error("annotations", "expected a COCO dict with an annotations list")
    try:
        gt = CocoGroundTruth.model_validate(coco)
    except ValidationError as exc:
        raise validation_failed(exc) from exc
    images = list(session.execute(select(Image).where(Image.project_id == project_id)).scalars())
    # Keyed so that a COCO entry's optional file_name / category_id looks up as it is.
    by_name: dict[str | None, Image] = {im.file_name: im for im in images}
    by_id = {im.id: im for im in images}
    cats: dict[int | None, str] = {c.id: c.name for c in gt.categories}
    target: dict[int, Image] = {}
    for k, entry in enumerate(gt.images):
        im = by_name.get(entry.file_name) or by_id.get(entry.id)
        if im is None:
            raise field_error(f"images.{k}", f"no image {entry.file_name!r} in the project")
        if (entry.width, entry.height) != (im.width, im.height):
            raise field_error(f"images.{k}", "width/height differ from the stored image")
        target[entry.id] = im
    rows = []
    for k, ann in enumerate(gt.annotations):
        im = target.get(ann.image_id)
        if im is None:
            raise field_error(f"annotations.{k}.image_id", "unknown image")
        seg = ann.segmentation
        try:
            if isinstance(seg, dict):
                rle = (
                    seg
                    if isinstance(seg.get("counts"), str)
                    else mask_utils.frPyObjects(seg, im.height, im.width)
                )
                mask = decode_rle(
                    {
                        "size": rle["size"],
                        "counts": rle["counts"]
                        if isinstance(rle["counts"], str)
                        else rle["counts"].decode(),
                    }
                )
            else:
                parts = mask_utils.frPyObjects(seg, im.height, im.width)
                mask = mask_utils.decode(mask_utils.merge(parts)).astype(bool)
        except Exception as exc:  # noqa: BLE001 - any malformed segmentation is the client's
            raise field_error(f"annotations.{k}.segmentation", f"does not decode: {exc}") from exc
        if mask.shape != (im.height, im.width):
            raise field_error(f"annotations.{k}.segmentation", "size differs from the image")
        enc = encode_rle(mask)
        rows.append(
            GroundTruthMask(
                project_id=project_id,
                image_id=im.id,
                category=cats.get(ann.category_id, "dlo"),
                rle=enc,
                area=rle_area(enc),
                external_id=ann.id,
            )
        )
    session.execute(delete(GroundTruthMask).where(GroundTruthMask.project_id == project_id))
    session.add_all(rows)
    session.commit()
    return {"images": len(target), "annotations": len(rows)}


def evaluate_project(session: Session, project_id: int) -> dict[str, Any]:
    """IoU per image and GT instance of the current masks (one-to-one matching per image)."""
    gts: dict[int, list[GroundTruthMask]] = {}
    for g in session.execute(
        select(GroundTruthMask)
        .where(GroundTruthMask.project_id == project_id)
        .order_by(GroundTruthMask.id)
    ).scalars():
        gts.setdefault(g.image_id, []).append(g)
    preds: dict[int, list[Any]] = {}
    for m in current_masks(session, project_id):
        preds.setdefault(m.image_id, []).append(m)
    per_image = []
    all_ious = []
    for image_id, gt_rows in sorted(gts.items()):
        pred_rows = preds.get(image_id, [])
        matches = match_instances(
            [decode_rle(p.rle) for p in pred_rows], [decode_rle(g.rle) for g in gt_rows]
        )
        instances: list[dict[str, Any]] = []
        for mt in matches:
            p = pred_rows[mt.pred_index] if mt.pred_index is not None else None
            instances.append(
                {
                    "gt_id": gt_rows[mt.gt_index].external_id,
                    "iou": mt.iou,
                    "mask_id": p.id if p else None,
                    "source": p.source if p else None,
                    "source_id": (p.instance_id or p.annotation_id) if p else None,
                }
            )
            all_ious.append(mt.iou)
        per_image.append(
            {
                "image_id": image_id,
                "mean_iou": float(np.mean([i["iou"] for i in instances])),
                "instances": instances,
            }
        )
    return {
        "mean_iou": float(np.mean(all_ious)) if all_ious else None,
        "instances": len(all_ious),
        "images": per_image,
    }
