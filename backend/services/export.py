"""COCO instance-segmentation export of the current masks (a person's edit wins)."""

from __future__ import annotations

import tempfile
import zipfile
from pathlib import Path
from typing import Any, BinaryIO

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for
from backend.orm import Image, Mask
from backend.services.images import stored_bytes
from workers.labeling.coco import validate_coco


def current_masks(session: Session, project_id: int) -> list[Mask]:
    """One mask per (image, source, DLO): the human one when there is one, else the machine's;
    a rejected mask (the review queue) is never one (a DLO whose masks were all rejected has
    none)."""
    rows = session.execute(
        select(Mask)
        .where(Mask.project_id == project_id, Mask.review != "rejected")
        .order_by(Mask.image_id, Mask.id)
    ).scalars()
    chosen: dict[tuple[int, str, int | None], Mask] = {}
    for m in rows:
        key = (m.image_id, m.source, m.instance_id if m.source == "instance" else m.annotation_id)
        if m.source not in ("instance", "annotation"):  # a segmenter's: each its own DLO
            key = (m.image_id, m.source, m.id)
        have = chosen.get(key)
        if have is None or (m.origin == "human" and have.origin != "human"):
            chosen[key] = m
        elif have.origin == m.origin and m.id > have.id:
            chosen[key] = m
    return sorted(chosen.values(), key=lambda m: m.id)


def build_coco(session: Session, principal: Principal, *, project_id: int) -> dict[str, Any]:
    """The COCO dict of CONTRACT section 3, validated before it leaves."""
    project = get_project_for(session, principal, project_id)
    categories = [
        {"id": i + 1, "name": name, "supercategory": "dlo"}
        for i, name in enumerate(project.categories or [])
    ]
    cat_id = {c["name"]: c["id"] for c in categories}
    images = list(
        session.execute(
            select(Image).where(Image.project_id == project_id).order_by(Image.id)
        ).scalars()
    )
    coco_images = [
        {"id": im.id, "file_name": im.file_name, "width": im.width, "height": im.height}
        for im in images
    ]
    annotations = []
    for mask in current_masks(session, project_id):
        if mask.category not in cat_id:
            # A category removed from the project after labelling: keep the data exportable.
            cat_id[mask.category] = len(categories) + 1
            categories.append(
                {"id": cat_id[mask.category], "name": mask.category, "supercategory": "dlo"}
            )
        annotations.append(
            {
                "id": mask.id,
                "image_id": mask.image_id,
                "category_id": cat_id[mask.category],
                "segmentation": {"size": list(mask.rle["size"]), "counts": mask.rle["counts"]},
                "area": int(mask.area),
                "bbox": [float(v) for v in mask.bbox],
                "iscrowd": 0,
                "score": mask.score,
                "dlolab_source": mask.source,
                "dlolab_instance_id": mask.instance_id
                if mask.source == "instance"
                else mask.annotation_id,
                "dlolab_origin": mask.origin,
                "dlolab_correction": mask.correction,
                "dlolab_model": mask.model,
                "dlolab_weights_sha256": mask.weights_sha256,
                "dlolab_job_id": mask.job_id,
                "dlolab_review": mask.review,
            }
        )
    dataset = {
        "info": {"description": f"dlolab project {project.id}: {project.name}", "version": "1.0"},
        "images": coco_images,
        "annotations": annotations,
        "categories": categories,
    }
    validate_coco(dataset)
    return dataset


def write_zip(
    session: Session, principal: Principal, *, project_id: int, images_dir: Path
) -> BinaryIO:
    """A zip of images/ (as stored) and annotations.json (the COCO export) in a temporary file
    without a name (gone when it is closed, or when the process ends), returned open at its
    start: the images go through one at a time, so a project larger than the memory exports."""
    import json

    dataset = build_coco(session, principal, project_id=project_id)
    images = {
        im.id: im
        for im in session.execute(select(Image).where(Image.project_id == project_id)).scalars()
    }
    out = tempfile.TemporaryFile(prefix="dlolab-export-", suffix=".zip")
    try:
        with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
            for entry in dataset["images"]:
                im = images[entry["id"]]
                arc = f"images/{im.id:06d}_{Path(im.file_name).name}"
                entry["file_name"] = arc
                zf.writestr(arc, stored_bytes(images_dir, im), zipfile.ZIP_STORED)
            zf.writestr("annotations.json", json.dumps(dataset))
        out.seek(0)
    except BaseException:
        out.close()
        raise
    return out
