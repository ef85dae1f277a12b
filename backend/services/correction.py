"""Interactive correction of one image's 2D clicks, answered within the request."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from backend.auth import Principal
from backend.errors import field_error
from backend.orm import Annotation, Image, Mask
from backend.runtime_core import Runtime
from backend.schemas_labeling import CorrectRequest
from backend.services.annotations import check_uv
from backend.services.images import get_image, stored_pixels
from workers.labeling.coco import encode_rle, rle_area, rle_bbox
from workers.labeling.pipeline import Annotation2D, Corrector, label_image
from workers.labeling.spline import label_spline, smooth_polyline

log = logging.getLogger("dlolab.correction")


def get_corrector(runtime: Runtime) -> Any | None:
    """The process's CNN corrector (loaded once), or None when no weights ship."""
    if "corrector" not in runtime.cache:
        try:
            from workers.labeling.correction import CorrectorOptions, load_default_corrector

            runtime.cache["corrector"] = load_default_corrector(
                options=CorrectorOptions(dtype=runtime.settings.corrector_dtype)
            )
        except (FileNotFoundError, ImportError, RuntimeError, ValueError) as exc:
            log.warning("corrector.unavailable reason=%s", exc)
            runtime.cache["corrector"] = None
    return runtime.cache["corrector"]


def warm_up(runtime: Runtime) -> float:
    """Load the corrector and correct one small synthetic line the way the route does, so the
    first request pays neither the loading nor the lazy imports on its path (a fresh process's
    first correction took 0.52 s, the next ones 0.04-0.05 s); returns the seconds it took."""
    t0 = time.perf_counter()
    corrector = get_corrector(runtime)
    image = np.full((96, 160, 3), 200, np.uint8)
    image[44:52] = (60, 60, 160)  # an 8 px wide horizontal band
    clicks = np.array([[12.0, 50.0], [80.0, 46.0], [148.0, 50.0]])
    label_image(
        image_shape=image.shape[:2],
        intr=None,
        T_robot_camera=None,
        instances=[],
        annotations=[Annotation2D(id=0, uv=clicks, width_px=8.0)],
        image=image if corrector else None,
        correct=corrector,
    )
    smooth_polyline(clicks, spacing_px=1.0)
    return time.perf_counter() - t0


Item = tuple[int | None, np.ndarray, float]  # (annotation id or None, (N, 2) px clicks, width px)


def _items_to_correct(session: Session, body: CorrectRequest, image: Image) -> list[Item]:
    """The ad-hoc clicks (with width_px), or the image's annotations (all, or annotation_ids)."""
    if body.points is not None:
        if body.annotation_ids is not None:
            raise field_error(
                "annotation_ids", "give points (with width_px) or annotation_ids, not both"
            )
        if body.width_px is None:
            raise field_error("width_px", "required with points")
        if len(body.points) < 2:
            raise field_error("points", "at least 2 points")
        check_uv(body.points, image)
        return [(None, np.asarray(body.points, float), float(body.width_px))]
    stmt = select(Annotation).where(Annotation.image_id == image.id).order_by(Annotation.id)
    if body.annotation_ids:
        stmt = stmt.where(Annotation.id.in_(body.annotation_ids))
    rows = list(session.execute(stmt).scalars())
    if body.annotation_ids and len(rows) != len(set(body.annotation_ids)):
        raise field_error("annotation_ids", "some annotations are not in this image")
    return [(a.id, np.asarray(a.points, float), a.width_px) for a in rows]


def _recording(corrector: Any, prepared: Any, centrelines: list[np.ndarray]) -> Corrector:
    """label_image's corrector: `corrector` on the `prepared` image, each corrected
    centreline ((K, 2) px) also appended to `centrelines` (in the order label_image corrects
    the annotations: those whose clicks span more than a point)."""

    def recording(img: np.ndarray, cl: np.ndarray, w: np.ndarray) -> Any:
        result = corrector.correct(prepared, [(cl, w)])[0]
        centrelines.append(np.asarray(result[0], float))
        return result

    return recording


def _corrected_entries(
    items: list[Item],
    image: Image,
    *,
    pixels: np.ndarray | None,
    corrector: Any | None,
    prepared: Any,
) -> list[dict[str, Any]]:
    """Each item's corrected centreline (at most ~200 points, px) and its mask (COCO RLE,
    score, area, bbox, info; None / 0 where it draws nothing), by label_image as the label
    job makes them: the items labelled together, so each crossing between them goes to the
    DLO on top and the mask's info says who is on top, by what and how sure (issue 39)."""
    centrelines: list[np.ndarray] = []
    masks = label_image(
        image_shape=(image.height, image.width),
        intr=None,
        T_robot_camera=None,
        instances=[],
        annotations=[Annotation2D(id=k, uv=uv, width_px=w) for k, (_, uv, w) in enumerate(items)],
        image=pixels,
        correct=_recording(corrector, prepared, centrelines) if corrector else None,
    )
    by_item = {m.source_id: m for m in masks}
    ids = {k: ann_id for k, (ann_id, _, _) in enumerate(items)}
    recorded = iter(centrelines)
    out = []
    for k, (ann_id, uv, _w) in enumerate(items):
        line = smooth_polyline(uv, spacing_px=1.0)
        if corrector is not None and len(label_spline(uv, spacing_px=1.0)) >= 2:
            line = next(recorded, line)  # label_image corrected it
        step = max(1, len(line) // 200)
        entry: dict[str, Any] = {
            "annotation_id": ann_id,
            "points": line[::step].round(2).tolist(),
            "rle": None,
            "score": None,
            "area": 0,
            "bbox": [0, 0, 0, 0],
            "info": {},
        }
        m = by_item.get(k)
        if m is not None:
            rle = encode_rle(m.mask)
            entry.update(
                rle=rle,
                score=float(m.score),
                area=rle_area(rle),
                bbox=rle_bbox(rle),
                info=_named_info(m.info, ids),
            )
        out.append(entry)
    return out


def _named_info(info: dict[str, Any], ids: dict[int, int | None]) -> dict[str, Any]:
    """A LabelMask's info with each crossing's other mask named by its annotation id (label_image
    knows the items by their index here); null for ad-hoc clicks."""
    crossings = [
        {**c, "with": {"source": "annotation", "id": ids.get(c["with"]["id"])}}
        if c.get("with", {}).get("source") == "annotation"
        else c
        for c in info.get("crossings", [])
    ]
    return {**info, "crossings": crossings} if crossings else dict(info)


def _save_machine_masks(
    session: Session, image: Image, entries: list[dict[str, Any]], **provenance: Any
) -> None:
    """The annotations' masks replace their earlier machine masks (`provenance`: correction,
    model, weights_sha256); ad-hoc clicks and empty masks are not saved."""
    for entry in entries:
        if entry["annotation_id"] is None or entry["rle"] is None:
            continue
        ann = session.get_one(Annotation, entry["annotation_id"])  # _items_to_correct's row
        session.execute(delete(Mask).where(Mask.annotation_id == ann.id, Mask.origin == "machine"))
        session.add(
            Mask(
                project_id=image.project_id,
                image_id=image.id,
                source="annotation",
                annotation_id=ann.id,
                category=ann.category,
                origin="machine",
                rle=entry["rle"],
                area=entry["area"],
                bbox=entry["bbox"],
                score=entry["score"],
                info=entry["info"],
                **provenance,
            )
        )
    session.commit()


def correct_image(
    session: Session,
    principal: Principal,
    runtime: Runtime,
    *,
    project_id: int,
    image_id: int,
    body: CorrectRequest,
) -> dict[str, Any]:
    """Correct the image's annotations (or ad-hoc clicks) and return their masks."""
    t0 = time.perf_counter()
    # CPU-heavy even without `save`: for those who may change the project (viewers get 403)
    image = get_image(session, principal, project_id=project_id, image_id=image_id, write=True)
    items = _items_to_correct(session, body, image)
    corrector = get_corrector(runtime) if body.correction == "cnn" else None
    pixels = stored_pixels(runtime.settings.images_dir, image) if corrector else None
    # the image prepared once for every annotation's correction (its pyramid, blur, edges)
    prepared = corrector.prepare(pixels) if corrector else None
    out = _corrected_entries(items, image, pixels=pixels, corrector=corrector, prepared=prepared)
    used = "cnn" if corrector else "none"
    model = getattr(corrector, "model_name", None) if corrector else None
    sha = getattr(corrector, "weights_sha256", None) if corrector else None
    if body.save:
        _save_machine_masks(session, image, out, correction=used, model=model, weights_sha256=sha)
    return {
        "masks": out,
        "correction": used,
        "model": model,
        "weights_sha256": sha,
        "seconds": round(time.perf_counter() - t0, 4),
    }
