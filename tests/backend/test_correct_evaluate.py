"""Interactive correction of clicks in one image, ground-truth import and the evaluate job."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np

from workers.labeling.coco import encode_rle
from workers.labeling.masks import mask_iou
from workers.labeling.projection import project_points
from workers.synth.scene import make_single_image

API = "/api/v1"


def _project_with_image(stack, name: str, rgb: np.ndarray, file_name: str) -> tuple[int, int]:
    """A new project with one category, "cable", and this RGB image -> (project id, image id)."""
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": name, "categories": ["cable"]}, headers=h)
    pid = pid.json()["id"]
    img = c.post(
        f"{API}/projects/{pid}/images",
        headers=h,
        files={"file": (file_name, png.tobytes(), "image/png")},
    )
    return pid, img.json()["id"]


def _scene_image(stack):
    rgb, masks, scene = make_single_image(
        5, n_dlos=1, image_size=(640, 360), diameter_range=(0.008, 0.010)
    )
    pid, iid = _project_with_image(stack, "correct", rgb, "v.png")
    dlo = scene.dlos[0]
    uv, depth = project_points(dlo.centreline_robot, scene.T_robot_camera(0), scene.intrinsics)
    inside = (
        np.isfinite(uv).all(1)
        & (uv[:, 0] > 5)
        & (uv[:, 0] < 635)
        & (uv[:, 1] > 5)
        & (uv[:, 1] < 355)
    )
    uv = uv[inside]
    width = float(masks[0].sum() / np.linalg.norm(np.diff(uv, axis=0), axis=1).sum())
    return pid, iid, uv, width, masks[0]


def test_correct_clicks_returns_masks_now(stack):
    pid, iid, uv, width, gt = _scene_image(stack)
    idx = np.linspace(0, len(uv) - 1, 10).round().astype(int)
    clicks = uv[idx]
    tangent = np.gradient(clicks, axis=0)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    shifted = np.clip(clicks + 4.0 * normal, 0, [639, 359])
    results = {}
    for correction in ("none", "cnn"):
        r = stack.client.post(
            f"{API}/projects/{pid}/images/{iid}/correct",
            headers=stack.admin,
            json={"points": shifted.tolist(), "width_px": width, "correction": correction},
        )
        assert r.status_code == 200, r.text
        body = r.json()
        assert len(body["masks"]) == 1 and body["seconds"] < 60
        m = body["masks"][0]
        from pycocotools import mask as mask_utils

        pred = mask_utils.decode(m["rle"]).astype(bool)
        results[body["correction"]] = mask_iou(pred, gt)
        assert len(m["points"]) >= 2
    assert "none" in results
    if "cnn" in results:  # shipped weights: the CNN must move the clicks back onto the cable
        assert results["cnn"] > results["none"] + 0.1, results
    bad = stack.client.post(
        f"{API}/projects/{pid}/images/{iid}/correct",
        headers=stack.admin,
        json={"points": [[1, 1], [900, 5]], "width_px": 4},
    )
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"][-2:] == ["points", "1"]
    bad = stack.client.post(
        f"{API}/projects/{pid}/images/{iid}/correct",
        headers=stack.admin,
        json={"points": [[1, 1], [9, 5]]},
    )
    assert bad.status_code == 422 and "width_px" in bad.json()["detail"][0]["loc"]
    for body, field, words in (
        ({"points": [[5, 5], [5, 5], [5, 5]], "width_px": 4}, "points", "one place"),
        (
            {"points": [[1, 1], [9, 5]], "width_px": 4, "annotation_ids": [1]},
            "annotation_ids",
            "not both",
        ),
    ):
        bad = stack.client.post(
            f"{API}/projects/{pid}/images/{iid}/correct", headers=stack.admin, json=body
        )
        assert bad.status_code == 422, bad.text
        assert field in bad.json()["detail"][0]["loc"] and words in bad.json()["detail"][0]["msg"]
    bad = stack.client.post(
        f"{API}/projects/{pid}/images/{iid}/correct",
        headers={**stack.admin, "content-type": "application/json"},
        content='{"points": [[1, 1], [9, 5]], "width_px": NaN}',
    )
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "width_px"]


def test_ground_truth_and_evaluate_job(stack, consumer):
    pid, iid, uv, width, gt = _scene_image(stack)
    c, h = stack.client, stack.admin
    r = c.post(
        f"{API}/projects/{pid}/images/{iid}/annotations",
        headers=h,
        json={"category": "cable", "width_px": width, "points": uv[::20].tolist()},
    )
    assert r.status_code == 201, r.text
    job = c.post(
        f"{API}/projects/{pid}/jobs", json={"kind": "label", "correction": "none"}, headers=h
    )
    assert stack.wait_job(job.json()["id"])["status"] == "succeeded"
    coco = {
        "images": [{"id": 77, "file_name": "v.png", "width": 640, "height": 360}],
        "categories": [{"id": 1, "name": "cable"}],
        "annotations": [
            {
                "id": 5,
                "image_id": 77,
                "category_id": 1,
                "iscrowd": 0,
                "segmentation": encode_rle(gt),
            }
        ],
    }
    gt_url = f"{API}/projects/{pid}/ground-truth"
    assert c.get(gt_url, headers=h).json() == {"images": 0, "annotations": 0}
    r = c.put(
        gt_url,
        headers=h,
        files={"file": ("gt.json", io.BytesIO(json.dumps(coco).encode()), "application/json")},
    )
    assert r.status_code == 200 and r.json() == {"images": 1, "annotations": 1}, r.text
    assert c.get(gt_url, headers=h).json() == {"images": 1, "annotations": 1}
    job = c.post(f"{API}/projects/{pid}/jobs", json={"kind": "evaluate"}, headers=h).json()
    result = stack.wait_job(job["id"])
    assert result["status"] == "succeeded", result
    report = result["result"]
    assert report["instances"] == 1 and report["images"][0]["image_id"] == iid
    inst = report["images"][0]["instances"][0]
    assert inst["gt_id"] == 5 and inst["source"] == "annotation" and inst["iou"] > 0.8
    # Ground truth naming an image the project does not have is refused whole.
    coco["images"][0]["file_name"] = "missing.png"
    r = c.put(
        f"{API}/projects/{pid}/ground-truth",
        headers=h,
        files={"file": ("gt.json", io.BytesIO(json.dumps(coco).encode()), "application/json")},
    )
    assert r.status_code == 422
    assert c.get(gt_url, headers=h).json() == {"images": 1, "annotations": 1}  # kept


def test_malformed_ground_truth_is_422_naming_the_part(stack):
    """COCO parts of the wrong type (an image that is a number, an id that is a list, a
    missing id) are 422s that name the part, and the ground truth already imported stays."""
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "gt", "categories": ["cable"]}, headers=h).json()[
        "id"
    ]
    ok, png = cv2.imencode(".png", np.zeros((20, 30, 3), np.uint8))
    c.post(
        f"{API}/projects/{pid}/images",
        headers=h,
        files={"file": ("a.png", png.tobytes(), "image/png")},
    )
    image = {"id": 5, "file_name": "a.png", "width": 30, "height": 20}
    square = [[1, 1, 10, 1, 10, 10, 1, 10]]

    def put(coco):
        body = json.dumps(coco).encode()
        return c.put(
            f"{API}/projects/{pid}/ground-truth",
            headers=h,
            files={"file": ("gt.json", io.BytesIO(body), "application/json")},
        )

    good = {"images": [image], "annotations": [{"id": 1, "image_id": 5, "segmentation": square}]}
    assert put(good).json() == {"images": 1, "annotations": 1}
    for coco, loc in (
        ({"images": [7], "annotations": []}, ["images", "0"]),
        ({"images": 7, "annotations": []}, ["images"]),
        (
            {"images": [{"file_name": "a.png", "width": 30, "height": 20}], "annotations": []},
            ["images", "0", "id"],
        ),
        ({"images": [image], "categories": [3], "annotations": []}, ["categories", "0"]),
        ({"images": [image], "annotations": [4]}, ["annotations", "0"]),
        (
            {"images": [image], "annotations": [{"image_id": [5], "segmentation": square}]},
            ["annotations", "0", "image_id"],
        ),
        (
            {"images": [image], "annotations": [{"image_id": 5, "segmentation": "x"}]},
            ["annotations", "0", "segmentation"],
        ),
    ):
        r = put(coco)
        assert r.status_code == 422, (coco, r.text)
        assert r.json()["detail"][0]["loc"] == ["body", *loc], r.text
    job = c.post(f"{API}/projects/{pid}/jobs", json={"kind": "evaluate"}, headers=h).json()
    assert stack.wait_job(job["id"])["result"]["instances"] == 1  # the good import stayed


def test_warm_up_loads_the_corrector_that_the_route_then_uses(tmp_path):
    from backend.runtime import build_runtime
    from backend.services.correction import get_corrector, warm_up
    from backend.settings import Settings

    runtime = build_runtime(Settings(data_dir=tmp_path, queue_name="dlolab-test-warm"))
    assert "corrector" not in runtime.cache
    seconds = warm_up(runtime)
    corrector = runtime.cache["corrector"]
    assert corrector is not None and corrector.weights_sha256
    assert seconds > 0
    assert get_corrector(runtime) is corrector  # loaded once, not again on the first request
    runtime.engine.dispose()


def test_clicks_beside_a_dlo_that_runs_off_the_image_are_corrected(stack):
    """Clicks 4 px beside a DLO that leaves the image: near the edge some lie a few px outside
    it. They are accepted (as the label job's projected points are), the CNN corrects them, and
    the mask is the DLO's up to the edge; a point far outside is still a 422 naming it."""
    from pycocotools import mask as mask_utils

    from models.polylines import polyline_tangents
    from workers.labeling.masks import polyline_mask_2d
    from workers.synth import crops as C

    rng = np.random.default_rng(7)
    h, w, width = 240, 320, 8.0
    img = C._background(rng, h, w)
    t = np.linspace(0, 1, 800)
    curve = np.stack([60 + 300 * t, 150 - 60 * t + 12 * np.sin(3 * t * np.pi)], 1)
    C._draw_tube(rng, img, curve, width, shadow=False)
    pid, iid = _project_with_image(stack, "edge", np.clip(img, 0, 255).astype(np.uint8), "edge.png")
    truth = polyline_mask_2d(curve, width, (h, w))
    c, hd = stack.client, stack.admin
    on = curve[curve[:, 0] <= w + 2.0]
    idx = np.linspace(0, len(on) - 1, 10).round().astype(int)
    tg = polyline_tangents(on)[idx]
    clicks = on[idx] + 4.0 * np.stack([tg[:, 1], -tg[:, 0]], 1)
    assert (clicks[:, 0] > w - 0.5).any()  # the last clicks lie outside the image
    ious = {}
    for correction in ("none", "cnn"):
        r = c.post(
            f"{API}/projects/{pid}/images/{iid}/correct",
            headers=hd,
            json={"points": clicks.tolist(), "width_px": width, "correction": correction},
        )
        assert r.status_code == 200, r.text
        m = r.json()["masks"][0]
        ious[r.json()["correction"]] = mask_iou(mask_utils.decode(m["rle"]).astype(bool), truth)
    if "cnn" in ious:
        assert ious["cnn"] > 0.85 and ious["cnn"] > ious["none"] + 0.2, ious
    r = c.post(
        f"{API}/projects/{pid}/images/{iid}/annotations",
        headers=hd,
        json={"category": "cable", "width_px": width, "points": clicks.tolist()},
    )
    assert r.status_code == 201, r.text
    for points, loc, words in (
        ([[10, 10], [w + 40, 10]], ["points", "1"], "more than 32 px outside the 320x240"),
        ([[-5, 10], [-10, 60]], ["points"], "no point lies inside the 320x240 image"),
    ):
        for route, extra in (("correct", {}), ("annotations", {"category": "cable"})):
            r = c.post(
                f"{API}/projects/{pid}/images/{iid}/{route}",
                headers=hd,
                json={"points": points, "width_px": 4, **extra},
            )
            assert r.status_code == 422, r.text
            detail = r.json()["detail"][0]
            assert detail["loc"][-len(loc) :] == loc and words in detail["msg"], detail
