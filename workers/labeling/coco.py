"""COCO RLE encoding and dataset validation (instance segmentation export)."""

from __future__ import annotations

import contextlib
import io
from typing import Any

import numpy as np
from pycocotools import mask as mask_utils


def encode_rle(mask: np.ndarray) -> dict[str, Any]:
    """(H, W) bool mask -> COCO RLE {"size": [h, w], "counts": str}."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask: expected shape (H, W), got {m.shape}")
    rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
    counts = rle["counts"]
    return {
        "size": [int(rle["size"][0]), int(rle["size"][1])],
        "counts": counts.decode("ascii") if isinstance(counts, bytes) else counts,
    }


def _to_c(rle: dict[str, Any]) -> dict[str, Any]:
    if not isinstance(rle, dict) or "size" not in rle or "counts" not in rle:
        raise ValueError("rle: expected {'size': [h, w], 'counts': ...}")
    counts = rle["counts"]
    size = [int(x) for x in rle["size"]]
    if isinstance(counts, list):  # uncompressed RLE
        return mask_utils.frPyObjects({"size": size, "counts": counts}, size[0], size[1])
    if isinstance(counts, str):
        counts = counts.encode("ascii")
    return {"size": size, "counts": counts}


def decode_rle(rle: dict[str, Any]) -> np.ndarray:
    """COCO RLE (counts str/bytes or uncompressed list) -> (H, W) bool mask."""
    try:
        return mask_utils.decode(_to_c(rle)).astype(bool)
    except ValueError:
        raise
    except Exception as exc:  # pycocotools raises bare exceptions on corrupt counts
        raise ValueError(f"rle: cannot decode ({exc})") from exc


def rle_area(rle: dict[str, Any]) -> int:
    """Number of foreground pixels of an RLE."""
    return int(mask_utils.area(_to_c(rle)))


def rle_bbox(rle: dict[str, Any]) -> list[float]:
    """COCO bbox [x, y, w, h] (px, pixel edges) of an RLE; [0,0,0,0] when empty."""
    return [float(x) for x in mask_utils.toBbox(_to_c(rle))]


def mask_bbox(mask: np.ndarray) -> list[float]:
    """COCO bbox [x, y, w, h] of a bool mask, as pycocotools computes it."""
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return [0.0, 0.0, 0.0, 0.0]
    rows = np.flatnonzero(m.any(1))
    cols = np.flatnonzero(m.any(0))
    return [
        float(cols[0]),
        float(rows[0]),
        float(cols[-1] - cols[0] + 1),
        float(rows[-1] - rows[0] + 1),
    ]


def coco_annotation(
    ann_id: int, image_id: int, category_id: int, mask: np.ndarray, **extra: Any
) -> dict[str, Any]:
    """One COCO annotation dict for a bool mask (RLE segmentation, area, bbox, iscrowd 0)."""
    rle = encode_rle(mask)
    return {
        "id": int(ann_id),
        "image_id": int(image_id),
        "category_id": int(category_id),
        "segmentation": rle,
        "area": rle_area(rle),
        "bbox": rle_bbox(rle),
        "iscrowd": 0,
        **extra,
    }


def validate_coco(dataset: dict[str, Any]) -> None:
    """Raise ValueError unless `dataset` is a consistent COCO instance-segmentation dict."""
    if not isinstance(dataset, dict):
        raise ValueError("dataset: expected a dict")
    for key in ("images", "annotations", "categories"):
        if not isinstance(dataset.get(key), list):
            raise ValueError(f"dataset.{key}: missing or not a list")
    images = _checked_images(dataset["images"])
    cats = _checked_category_ids(dataset["categories"])
    ann_ids: set[int] = set()
    for a in dataset["annotations"]:
        _check_annotation(a, images, cats, ann_ids)
    _check_pycocotools_loads(dataset)


def _checked_images(entries: list[Any]) -> dict[int, dict[str, Any]]:
    """COCO images -> {id: image}; raises on a bad or duplicate id, size or missing file_name."""
    images: dict[int, dict[str, Any]] = {}
    for im in entries:
        iid = im.get("id")
        if not isinstance(iid, int) or isinstance(iid, bool):
            raise ValueError(f"images: bad id {iid!r}")
        if iid in images:
            raise ValueError(f"images: duplicate id {iid}")
        for k in ("width", "height"):
            if not isinstance(im.get(k), int) or im[k] <= 0:
                raise ValueError(f"images[{iid}].{k}: must be a positive int")
        if "file_name" not in im:
            raise ValueError(f"images[{iid}].file_name: missing")
        images[iid] = im
    return images


def _checked_category_ids(entries: list[Any]) -> set[int]:
    """COCO categories -> their ids; raises on a bad or duplicate id or a missing name."""
    cats = set()
    for c in entries:
        cid = c.get("id")
        if not isinstance(cid, int) or isinstance(cid, bool):
            raise ValueError(f"categories: bad id {cid!r}")
        if cid in cats:
            raise ValueError(f"categories: duplicate id {cid}")
        if "name" not in c:
            raise ValueError(f"categories[{cid}].name: missing")
        cats.add(cid)
    return cats


def _check_annotation(
    a: dict[str, Any], images: dict[int, dict[str, Any]], cats: set[int], ann_ids: set[int]
) -> None:
    """One annotation against the images and categories; adds its id to `ann_ids`. Its RLE
    must match its image's size, its area and bbox the decoded mask's."""
    aid = a.get("id")
    if not isinstance(aid, int) or isinstance(aid, bool):
        raise ValueError(f"annotations: bad id {aid!r}")
    if aid in ann_ids:
        raise ValueError(f"annotations: duplicate id {aid}")
    ann_ids.add(aid)
    if a.get("image_id") not in images:
        raise ValueError(f"annotations[{aid}].image_id: unknown image {a.get('image_id')!r}")
    if a.get("category_id") not in cats:
        raise ValueError(f"annotations[{aid}].category_id: unknown {a.get('category_id')!r}")
    if a.get("iscrowd", None) != 0:
        raise ValueError(f"annotations[{aid}].iscrowd: must be 0")
    seg = a.get("segmentation")
    if not isinstance(seg, dict) or not isinstance(seg.get("counts"), str):
        raise ValueError(f"annotations[{aid}].segmentation: must be RLE with string counts")
    im = images[a["image_id"]]
    if list(seg.get("size", [])) != [im["height"], im["width"]]:
        raise ValueError(
            f"annotations[{aid}].segmentation.size: {seg.get('size')} != "
            f"[{im['height']}, {im['width']}] of image {im['id']}"
        )
    try:
        m = decode_rle(seg)
    except ValueError as exc:
        raise ValueError(f"annotations[{aid}].segmentation: {exc}") from exc
    area = int(m.sum())
    if a.get("area") is None or abs(float(a["area"]) - area) > 0.5:
        raise ValueError(f"annotations[{aid}].area: {a.get('area')} != mask area {area}")
    bb = a.get("bbox")
    if (
        not isinstance(bb, list)
        or len(bb) != 4
        or np.max(np.abs(np.asarray(bb, float) - mask_bbox(m))) > 1e-6
    ):
        raise ValueError(f"annotations[{aid}].bbox: {bb} != mask bbox {mask_bbox(m)}")


def _check_pycocotools_loads(dataset: dict[str, Any]) -> None:
    """pycocotools indexes the dataset and decodes every annotation's mask."""
    from pycocotools.coco import COCO

    coco = COCO()
    coco.dataset = dataset
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            coco.createIndex()
            for a in dataset["annotations"]:
                coco.annToMask(a)
    except Exception as exc:
        raise ValueError(f"dataset: pycocotools cannot load it ({exc})") from exc
