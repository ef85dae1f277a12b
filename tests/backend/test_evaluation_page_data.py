"""What the evaluation page reads from an evaluate result: the clicks that produced each label
(a 3D instance's pen touches divided over the images it labelled, an annotation's 2D clicks),
each image's file name, a summary per label source and the GT instances nothing matched."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np
import pytest

from backend.orm import Mask
from backend.services.evaluation import evaluate_project
from workers.labeling.coco import encode_rle, rle_area

API = "/api/v1"
W, H = 64, 48


def _band(y0: int, y1: int, x0: int = 4, x1: int = 60) -> np.ndarray:
    """(H, W) bool: a horizontal band, rows y0..y1-1, columns x0..x1-1."""
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def _mask_row(pid: int, iid: int, mask: np.ndarray, **source: object) -> Mask:
    rle = encode_rle(mask)
    return Mask(
        project_id=pid,
        image_id=iid,
        category="cable",
        origin="machine",
        rle=rle,
        area=rle_area(rle),
        bbox=[0, 0, W, H],
        **source,
    )


@pytest.mark.parametrize("stack", ["sqlite"], indirect=True)
def test_evaluate_reports_clicks_per_label_and_sources(stack):
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "eval-page", "categories": ["cable"]}, headers=h)
    pid = pid.json()["id"]
    ok, png = cv2.imencode(".png", np.full((H, W, 3), 200, np.uint8))
    iids = []
    for name in ("a.png", "b.png"):
        files = {"file": (name, png.tobytes(), "image/png")}
        iids.append(c.post(f"{API}/projects/{pid}/images", headers=h, files=files).json()["id"])
    # a 3D instance of 6 pen touches that labels both images: 3 touches per label
    inst = c.post(
        f"{API}/projects/{pid}/instances",
        headers=h,
        json={
            "category": "cable",
            "diameter": 0.01,
            "frame": "robot",
            "points": [[0.4 + 0.02 * k, 0.0, 0.01] for k in range(6)],
        },
    )
    assert inst.status_code == 201, inst.text
    inst_id = inst.json()["id"]
    # a 2D annotation of 4 clicks in image a
    ann = c.post(
        f"{API}/projects/{pid}/images/{iids[0]}/annotations",
        headers=h,
        json={
            "category": "cable",
            "width_px": 4,
            "points": [[5, 30], [20, 30], [40, 30], [58, 30]],
        },
    )
    assert ann.status_code == 201, ann.text
    ann_id = ann.json()["id"]
    with stack.runtime.session_factory() as s:
        s.add_all(
            [
                _mask_row(pid, iids[0], _band(10, 14), source="instance", instance_id=inst_id),
                _mask_row(pid, iids[1], _band(10, 14), source="instance", instance_id=inst_id),
                _mask_row(pid, iids[0], _band(28, 32), source="annotation", annotation_id=ann_id),
            ]
        )
        s.commit()
    # ground truth: image a has both DLOs (the annotation's GT 2 rows wider: IoU 4/6), image b
    # has the instance's and one that no label covers
    gt = {
        "images": [
            {"id": 1, "file_name": "a.png", "width": W, "height": H},
            {"id": 2, "file_name": "b.png", "width": W, "height": H},
        ],
        "categories": [{"id": 1, "name": "cable"}],
        "annotations": [
            {"id": 11, "image_id": 1, "category_id": 1, "segmentation": encode_rle(_band(10, 14))},
            {"id": 12, "image_id": 1, "category_id": 1, "segmentation": encode_rle(_band(27, 33))},
            {"id": 21, "image_id": 2, "category_id": 1, "segmentation": encode_rle(_band(10, 14))},
            {"id": 22, "image_id": 2, "category_id": 1, "segmentation": encode_rle(_band(40, 44))},
        ],
    }
    files = {"file": ("gt.json", io.BytesIO(json.dumps(gt).encode()), "application/json")}
    r = c.put(f"{API}/projects/{pid}/ground-truth", headers=h, files=files)
    assert r.status_code == 200, r.text

    with stack.runtime.session_factory() as s:
        report = evaluate_project(s, pid)
    assert [im["file_name"] for im in report["images"]] == ["a.png", "b.png"]
    rows = {i["gt_id"]: i for im in report["images"] for i in im["instances"]}
    assert rows[11]["source"] == "instance" and rows[11]["clicks"] == pytest.approx(3.0)
    assert rows[21]["source"] == "instance" and rows[21]["clicks"] == pytest.approx(3.0)
    assert rows[12]["source"] == "annotation" and rows[12]["clicks"] == pytest.approx(4.0)
    assert rows[12]["iou"] == pytest.approx(4 / 6)
    assert rows[22]["mask_id"] is None and rows[22]["clicks"] is None and rows[22]["iou"] == 0
    assert all(r["category"] == "cable" for r in rows.values())
    assert report["missed"] == 1 and report["instances"] == 4
    by = report["by_source"]
    assert by["instance"]["labels"] == 2 and by["instance"]["mean_iou"] == pytest.approx(1.0)
    assert by["instance"]["iou_per_click"] == pytest.approx(1 / 3)
    assert by["annotation"]["mean_clicks"] == pytest.approx(4.0)
    assert by["annotation"]["iou_per_click"] == pytest.approx((4 / 6) / 4)
    # the touches divide over the images the instance labels: one image left, 6 per label
    with stack.runtime.session_factory() as s:
        s.query(Mask).filter(Mask.image_id == iids[1]).delete()
        s.commit()
        report = evaluate_project(s, pid)
    rows = {i["gt_id"]: i for im in report["images"] for i in im["instances"]}
    assert rows[11]["clicks"] == pytest.approx(6.0) and rows[21]["mask_id"] is None
