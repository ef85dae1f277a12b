"""Ground truth import (COCO) and evaluation of the current masks against it."""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import ValidationError
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.errors import field_error, validation_failed
from backend.orm import Annotation, GroundTruthMask, Image, Instance
from backend.schemas_labeling import MAX_POINTS, MAX_PX, CocoGroundTruth
from backend.services.export import current_masks
from workers.labeling.coco import decode_rle, encode_rle, rle_area
from workers.labeling.evaluate import match_instances


def _checked_size(seg: dict[str, Any], im: Image, *, at: str) -> None:
    """422 unless an RLE's declared `size` is the image's [h, w]: checked before anything is
    decoded, so a declared 100000 x 100000 never allocates its 10^10 pixels."""
    size = seg.get("size")
    if (
        not isinstance(size, list)
        or len(size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in size)
    ):
        raise field_error(f"{at}.size", "expected [h, w] (two integers)")
    if size != [im.height, im.width]:
        raise field_error(
            f"{at}.size",
            f"{size} is not the size [h, w] = [{im.height}, {im.width}] of image {im.id}",
        )


def _checked_polygons(seg: list[Any], *, at: str) -> None:
    """422 unless `seg` is a list of polygons, each 3 .. MAX_POINTS [x, y] pairs, flat, within
    MAX_PX of the image (pycocotools rasterises a polygon edge by edge: a coordinate of 1e308
    would never end)."""
    if not seg:
        raise field_error(at, "expected polygons [[x1, y1, x2, y2, ...], ...] or an RLE")
    for j, poly in enumerate(seg):
        if (
            not isinstance(poly, list)
            or len(poly) < 6
            or len(poly) % 2
            or len(poly) > 2 * MAX_POINTS
            or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and abs(v) <= MAX_PX
                for v in poly
            )
        ):
            raise field_error(
                f"{at}.{j}",
                f"expected 3 .. {MAX_POINTS} [x, y] pairs, flat, within {MAX_PX:g} px of 0",
            )


def _gt_mask(seg: Any, im: Image, *, at: str) -> np.ndarray:
    """One ground-truth segmentation (COCO polygons, or RLE with counts compressed or not)
    as the image's (H, W) bool mask; 422 naming `at` (its size checked before decoding)."""
    from pycocotools import mask as mask_utils  # type: ignore[import-untyped]  # no stubs in the lock

    if isinstance(seg, dict):
        _checked_size(seg, im, at=at)
        counts = seg.get("counts")
        if not isinstance(counts, str | list) or not counts:
            raise field_error(f"{at}.counts", "expected a COCO RLE string or a list of runs")
        if isinstance(counts, list) and not all(
            isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts
        ):
            raise field_error(f"{at}.counts", "runs must be non-negative integers")
        if isinstance(counts, list) and sum(counts) != im.height * im.width:
            raise field_error(
                f"{at}.counts",
                f"the runs add up to {sum(counts)} pixels, not h * w = {im.height * im.width}",
            )
        try:
            return decode_rle({"size": [im.height, im.width], "counts": counts})
        except (ValueError, TypeError, OverflowError) as exc:
            raise field_error(f"{at}.counts", f"does not decode: {exc}") from exc
    if not isinstance(seg, list):
        raise field_error(at, "expected polygons [[x1, y1, x2, y2, ...], ...] or an RLE")
    _checked_polygons(seg, at=at)
    try:
        parts = mask_utils.frPyObjects(seg, im.height, im.width)
        return mask_utils.decode(mask_utils.merge(parts)).astype(bool)
    except Exception as exc:  # noqa: BLE001 - pycocotools raises bare exceptions
        raise field_error(at, f"does not decode: {exc}") from exc


def ground_truth_summary(session: Session, principal: Principal, *, project_id: int) -> dict:
    """How much ground truth the project holds: {"images": n, "annotations": n} (0 and 0 where
    none was imported), for a page that says whether there is any to score against."""
    get_project_for(session, principal, project_id)
    images, annotations = session.execute(
        select(
            func.count(func.distinct(GroundTruthMask.image_id)), func.count(GroundTruthMask.id)
        ).where(GroundTruthMask.project_id == project_id)
    ).one()
    return {"images": int(images), "annotations": int(annotations)}


def import_ground_truth(
    session: Session, principal: Principal, *, project_id: int, coco: dict[str, Any]
) -> dict[str, Any]:
    """Replace the project's ground truth with a COCO dict (images matched by file_name or id)."""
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
        mask = _gt_mask(ann.segmentation, im, at=f"annotations.{k}.segmentation")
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


def _clicks_per_label(session: Session, project_id: int, masks: list[Any]) -> dict[int, float]:
    """The clicks that produced each mask (by mask id): an annotation's 2D clicks, or a 3D
    instance's pen touches divided over the images it labelled (the images holding a current
    mask of it), so a label made from 3D touches and one clicked in 2D compare per click."""
    ann_ids = {m.annotation_id for m in masks if m.source == "annotation" and m.annotation_id}
    inst_ids = {m.instance_id for m in masks if m.source == "instance" and m.instance_id}
    ann_points = dict(
        session.execute(
            select(Annotation.id, Annotation.points).where(
                Annotation.project_id == project_id, Annotation.id.in_(ann_ids)
            )
        ).all()
    )
    touches = dict(
        session.execute(
            select(Instance.id, Instance.points).where(
                Instance.project_id == project_id, Instance.id.in_(inst_ids)
            )
        ).all()
    )
    images_of: dict[int, set[int]] = {}
    for m in masks:
        if m.source == "instance" and m.instance_id:
            images_of.setdefault(m.instance_id, set()).add(m.image_id)
    out: dict[int, float] = {}
    for m in masks:
        if m.source == "annotation" and m.annotation_id in ann_points:
            out[m.id] = float(len(ann_points[m.annotation_id] or []))
        elif m.source == "instance" and m.instance_id in touches:
            n_images = len(images_of[m.instance_id])
            out[m.id] = len(touches[m.instance_id] or []) / n_images
    return out


def _by_source(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Mean IoU and mean clicks of the matched labels of each source ("instance": 3D pen,
    "annotation": 2D clicks), and IoU per click: their ratio."""
    out: dict[str, dict[str, Any]] = {}
    for source in ("instance", "annotation"):
        mine = [r for r in rows if r["source"] == source]
        if not mine:
            continue
        clicks = [r["clicks"] for r in mine if r["clicks"] is not None]
        mean_iou = float(np.mean([r["iou"] for r in mine]))
        mean_clicks = float(np.mean(clicks)) if clicks else None
        out[source] = {
            "labels": len(mine),
            "mean_iou": mean_iou,
            "mean_clicks": mean_clicks,
            "iou_per_click": mean_iou / mean_clicks if mean_clicks else None,
        }
    return out


def evaluate_project(session: Session, project_id: int) -> dict[str, Any]:
    """IoU per image and GT instance of the current masks (one-to-one matching per image),
    with the clicks that produced each matched label, the file name of each image, a summary
    per label source (`by_source`) and how many GT instances no mask matched (`missed`)."""
    gts: dict[int, list[GroundTruthMask]] = {}
    for g in session.execute(
        select(GroundTruthMask)
        .where(GroundTruthMask.project_id == project_id)
        .order_by(GroundTruthMask.id)
    ).scalars():
        gts.setdefault(g.image_id, []).append(g)
    current = current_masks(session, project_id)
    clicks = _clicks_per_label(session, project_id, current)
    preds: dict[int, list[Any]] = {}
    for m in current:
        preds.setdefault(m.image_id, []).append(m)
    names = dict(
        session.execute(
            select(Image.id, Image.file_name).where(Image.project_id == project_id)
        ).all()
    )
    per_image = []
    all_ious = []
    all_rows: list[dict[str, Any]] = []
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
                    "category": gt_rows[mt.gt_index].category,
                    "clicks": clicks.get(p.id) if p else None,
                }
            )
            all_ious.append(mt.iou)
        all_rows.extend(instances)
        per_image.append(
            {
                "image_id": image_id,
                "file_name": names.get(image_id),
                "mean_iou": float(np.mean([i["iou"] for i in instances])),
                "instances": instances,
            }
        )
    return {
        "mean_iou": float(np.mean(all_ious)) if all_ious else None,
        "instances": len(all_ious),
        "images": per_image,
        "missed": sum(1 for r in all_rows if r["mask_id"] is None),
        "by_source": _by_source(all_rows),
    }
