"""Labelling through the REST routes, end to end on synthetic scenes, and its bad inputs."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO

from workers.labeling.masks import mask_iou
from workers.synth.scene import make_scene

API = "/api/v1"


def _png(h=20, w=30) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.zeros((h, w, 3), np.uint8))
    return buf.tobytes()


def _setup_scene_project(stack, scene, *, name="scene") -> tuple[int, list[int], list[int]]:
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": name, "categories": ["cable"]}, headers=h).json()[
        "id"
    ]
    intr = scene.intrinsics
    cam = c.post(
        f"{API}/projects/{pid}/cameras",
        headers=h,
        json=intr.to_dict(),
    )
    assert cam.status_code == 201, cam.text
    r = c.put(
        f"{API}/projects/{pid}/calibration",
        headers=h,
        json={
            "T_robot_tracker": scene.T_robot_tracker_believed.tolist(),
            "T_flange_camera": scene.T_flange_camera_believed.tolist(),
            "table_z": scene.table_z,
        },
    )
    assert r.status_code == 200, r.text
    image_ids = []
    for i in range(scene.n_views):
        meta = {"camera_id": cam.json()["id"], "T_robot_flange": scene.T_robot_flange(i).tolist()}
        r = c.post(
            f"{API}/projects/{pid}/images",
            headers=h,
            files={"file": (f"view{i}.png", scene.image_png(i), "image/png")},
            data={"meta": json.dumps(meta)},
        )
        assert r.status_code == 201, r.text
        image_ids.append(r.json()["id"])
    inst_ids = []
    for dlo in scene.dlos:
        r = c.post(
            f"{API}/projects/{pid}/instances",
            headers=h,
            json={
                "category": "cable",
                "diameter": dlo.diameter_m,
                "frame": "tracker",
                "points": dlo.keypoints_tracker.tolist(),
            },
        )
        assert r.status_code == 201, r.text
        inst_ids.append(r.json()["id"])
    return pid, image_ids, inst_ids


def _label_and_score(stack, scene, pid, image_ids, inst_ids) -> tuple[float, dict]:
    r = stack.client.post(
        f"{API}/projects/{pid}/jobs",
        json={"kind": "label", "correction": "none"},
        headers=stack.admin,
    )
    assert r.status_code == 202, r.text
    job = stack.wait_job(r.json()["id"], timeout=300)
    assert job["status"] == "succeeded", job
    return _score(stack, scene, pid, image_ids, inst_ids, with_coco=True)


def _score(stack, scene, pid, image_ids, inst_ids, *, with_coco=False):
    """Mean IoU of the exported masks against the renderer's coverage ground truth."""
    coco_json = stack.client.get(f"{API}/projects/{pid}/export/coco", headers=stack.admin).json()
    coco = COCO()
    coco.dataset = coco_json
    coco.createIndex()
    ious = []
    for view, image_id in enumerate(image_ids):
        gt = scene.gt_masks(view)
        for k, inst_id in enumerate(inst_ids):
            if gt[k].sum() < 50:
                continue
            anns = [a for a in coco.imgToAnns[image_id] if a["dlolab_instance_id"] == inst_id]
            assert len(anns) <= 1
            pred = (
                mask_utils.decode(anns[0]["segmentation"]).astype(bool)
                if anns
                else np.zeros_like(gt[k])
            )
            ious.append(mask_iou(pred, gt[k]))
    return (float(np.mean(ious)), coco_json) if with_coco else float(np.mean(ious))


def test_label_end_to_end_exact_and_perturbed(stack, consumer):
    exact = make_scene(
        11, n_dlos=3, n_views=4, diameter_range=(0.006, 0.012), keypoint_spacing_m=0.02
    )
    pid, image_ids, inst_ids = _setup_scene_project(stack, exact, name="exact")
    iou_exact, coco_json = _label_and_score(stack, exact, pid, image_ids, inst_ids)
    assert iou_exact >= 0.85, iou_exact
    # Every image is in the export, every annotation references a real image and category.
    assert {im["id"] for im in coco_json["images"]} == set(image_ids)
    assert all(
        a["dlolab_source"] == "instance" and a["iscrowd"] == 0 for a in coco_json["annotations"]
    )
    n_first = len(coco_json["annotations"])
    # Re-running replaces the masks: no duplicates.
    iou_again, coco_again = _label_and_score(stack, exact, pid, image_ids, inst_ids)
    assert len(coco_again["annotations"]) == n_first and iou_again == pytest.approx(iou_exact)

    noisy = make_scene(
        11,
        n_dlos=3,
        n_views=4,
        diameter_range=(0.006, 0.012),
        keypoint_spacing_m=0.02,
        operator_error_m=0.003,
        calib_error=(0.8, 0.004),
        perturb_hand_eye=True,
    )
    pid2, image_ids2, inst_ids2 = _setup_scene_project(stack, noisy, name="noisy")
    iou_noisy, _ = _label_and_score(stack, noisy, pid2, image_ids2, inst_ids2)
    # The large drop the CNN corrector has to win back.
    assert iou_noisy < 0.6 and iou_exact - iou_noisy > 0.25, (iou_exact, iou_noisy)


def test_annotations_masks_and_human_edits(stack, consumer):
    c, h = stack.client, stack.admin
    pid = c.post(
        f"{API}/projects", json={"name": "ann", "categories": ["cable"]}, headers=h
    ).json()["id"]
    img = c.post(
        f"{API}/projects/{pid}/images",
        headers=h,
        files={"file": ("a.png", _png(60, 80), "image/png")},
    ).json()
    r = c.post(
        f"{API}/projects/{pid}/images/{img['id']}/annotations",
        headers=h,
        json={"category": "cable", "width_px": 6, "points": [[5, 30], [40, 25], [75, 35]]},
    )
    assert r.status_code == 201, r.text
    ann_id = r.json()["id"]
    job = c.post(
        f"{API}/projects/{pid}/jobs", json={"kind": "label", "correction": "none"}, headers=h
    )
    assert stack.wait_job(job.json()["id"])["status"] == "succeeded"
    masks = c.get(f"{API}/projects/{pid}/images/{img['id']}/masks", headers=h).json()
    assert (
        len(masks) == 1
        and masks[0]["source"] == "annotation"
        and masks[0]["annotation_id"] == ann_id
    )
    assert masks[0]["area"] > 6 * 60
    # A person's polygon wins over the machine's mask in the export.
    r = c.post(
        f"{API}/projects/{pid}/images/{img['id']}/masks",
        headers=h,
        json={
            "source": "annotation",
            "source_id": ann_id,
            "polygon": [[0, 0], [10, 0], [10, 10], [0, 10]],
        },
    )
    assert r.status_code == 201, r.text
    coco = c.get(f"{API}/projects/{pid}/export/coco", headers=h).json()
    assert len(coco["annotations"]) == 1
    a = coco["annotations"][0]
    assert a["dlolab_origin"] == "human" and a["dlolab_instance_id"] == ann_id
    assert a["area"] == int(mask_utils.area(a["segmentation"])) and 100 <= a["area"] <= 130
    # The zip export carries the image bytes and the same annotations.
    r = c.get(f"{API}/projects/{pid}/export/zip", headers=h)
    assert r.headers["content-type"] == "application/zip"
    assert r.headers["content-disposition"] == f'attachment; filename="project_{pid}.zip"'
    assert int(r.headers["content-length"]) == len(r.content)
    z = zipfile.ZipFile(io.BytesIO(r.content))
    ann = json.loads(z.read("annotations.json"))
    assert len(ann["annotations"]) == 1 and z.read(ann["images"][0]["file_name"]) == _png(60, 80)
    # Bytes are served back as uploaded.
    assert c.get(f"{API}/projects/{pid}/images/{img['id']}/file", headers=h).content == _png(60, 80)
    # Deleting the annotation deletes its masks.
    assert c.delete(f"{API}/projects/{pid}/annotations/{ann_id}", headers=h).status_code == 204
    assert c.get(f"{API}/projects/{pid}/images/{img['id']}/masks", headers=h).json() == []


def test_tracker_calibration_route(stack):
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "cal"}, headers=h).json()["id"]
    rng = np.random.default_rng(0)
    tracker = rng.uniform(-0.5, 0.5, (6, 3))
    angle = 0.3
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    robot = tracker @ R.T + [0.1, -0.2, 0.3]
    r = c.post(
        f"{API}/projects/{pid}/calibration/tracker",
        headers=h,
        json={"tracker_points": tracker.tolist(), "robot_points": robot.tolist()},
    )
    assert r.status_code == 200, r.text
    T = np.array(r.json()["T_robot_tracker"])
    assert np.allclose(T[:3, :3], R, atol=1e-9) and r.json()["rms_error"] < 1e-9
    stored = c.get(f"{API}/projects/{pid}/calibration", headers=h).json()
    assert np.allclose(stored["T_robot_tracker"], T) and stored["table_z"] == 0
    assert np.allclose(stored["T_flange_camera"], np.eye(4))
    # Collinear pairs and too few pairs: 422 naming the field.
    line = [[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]]
    r = c.post(
        f"{API}/projects/{pid}/calibration/tracker",
        headers=h,
        json={"tracker_points": line, "robot_points": line},
    )
    assert r.status_code == 422 and "collinear" in r.json()["detail"][0]["msg"]
    r = c.post(
        f"{API}/projects/{pid}/calibration/tracker",
        headers=h,
        json={"tracker_points": line[:2], "robot_points": line[:2]},
    )
    assert r.status_code == 422


def test_trajectory_route_matches_contract(stack):
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "traj"}, headers=h).json()["id"]
    body = {
        "center": [0.5, 0.0, 0.0],
        "axes": [0.4, 0.3, 0.5],
        "zenith": [0.2, 0.6],
        "azimuth": [0.0, 3.0],
        "count": 5,
    }
    poses = c.post(f"{API}/projects/{pid}/trajectory", json=body, headers=h).json()["poses"]
    assert len(poses) == 5
    for i, p in enumerate(poses):
        t = i / 4
        zen, az = 0.2 + 0.4 * t, 3.0 * t
        T = np.array(p["T_robot_camera"])
        expect = [
            0.4 * np.sin(zen) * np.sin(az) + 0.5,
            -0.3 * np.sin(zen) * np.cos(az),
            0.5 * np.cos(zen),
        ]
        assert np.allclose(T[:3, 3], expect, atol=1e-9)
        z_axis = T[:3, 2]
        to_centre = np.array([0.5, 0, 0]) - T[:3, 3]
        assert np.allclose(z_axis, to_centre / np.linalg.norm(to_centre), atol=1e-9)
        assert abs(T[2, 0]) < 1e-9  # camera x is horizontal


@pytest.mark.parametrize(
    "matrix,why",
    [
        ([[1, 0, 0], [0, 1, 0], [0, 0, 1]], "4, 4"),
        ([[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "orthonormal"),
        ([[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "determinant"),
    ],
)
def test_bad_matrices_are_422(stack, matrix, why):
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "m"}, headers=h).json()["id"]
    r = c.put(f"{API}/projects/{pid}/calibration", json={"T_flange_camera": matrix}, headers=h)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"][0]
    assert "T_flange_camera" in detail["loc"] and why in detail["msg"]


def _png_bomb() -> bytes:
    """A PNG header claiming 100000 x 100000 px (a decompression bomb), no pixel data."""
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", 100000, 100000, 8, 2, 0, 0, 0)
    crc = struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + crc


def _raw_json(text: str) -> dict:
    """Request kwargs sending `text` as the JSON body (NaN, Infinity: the parser takes them)."""
    return {"content": text, "headers": {"content-type": "application/json"}}


def _png_file(name: str, data: bytes) -> dict:
    return {"file": (name, data, "image/png")}


INSTANCES, IMAGES = "/projects/{pid}/instances", "/projects/{pid}/images"
ANNOTATIONS = "/projects/{pid}/images/{iid}/annotations"
ONE_PLACE = {"category": "cable", "diameter": 0.005, "points": [[0.1, 0, 0]] * 3}
NAN_POINTS = '{"category": "cable", "diameter": 0.005, "points": [[0, 0, 0], [1, %s, 0]]}'

# (id, method, route, request kwargs, status, loc: a field in the first detail's loc (str) or
# the loc's tail (list), text: in the first detail's msg (or in the detail when it is a string))
BAD_LABELLING_INPUTS = [
    (
        "singular K",
        "post",
        "/projects/{pid}/cameras",
        {"json": {"width": 640, "height": 480, "fx": 0, "fy": 500, "cx": 320, "cy": 240}},
        422,
        "fx",
        None,
    ),
    ("not an image", "post", IMAGES, {"files": _png_file("x.png", b"hello")}, 422, "file", None),
    (
        "decompression bomb",
        "post",
        IMAGES,
        {"files": _png_file("b.png", _png_bomb())},
        413,
        None,
        "pixels",
    ),
    (
        "truncated PNG",
        "post",
        IMAGES,
        {"files": _png_file("t.png", _png()[:40])},
        422,
        "file",
        None,
    ),
    (
        "meta: unknown camera",
        "post",
        IMAGES,
        {"files": _png_file("a.png", _png()), "data": {"meta": json.dumps({"camera_id": 999})}},
        422,
        "camera_id",
        None,
    ),
    (
        "meta: not JSON",
        "post",
        IMAGES,
        {"files": _png_file("a.png", _png()), "data": {"meta": "{oops"}},
        422,
        "meta",
        None,
    ),
    (
        "instance: one point",
        "post",
        INSTANCES,
        {"json": {"category": "cable", "diameter": 0.005, "frame": "robot", "points": [[0, 0, 0]]}},
        422,
        "points",
        None,
    ),
    (
        "instance: unknown category",
        "post",
        INSTANCES,
        {
            "json": {
                "category": "rope",
                "diameter": 0.005,
                "frame": "robot",
                "points": [[0, 0, 0], [1, 0, 0]],
            }
        },
        422,
        "category",
        None,
    ),
    (
        "instance: a 2D point",
        "post",
        INSTANCES,
        {
            "json": {
                "category": "cable",
                "diameter": 0.005,
                "frame": "robot",
                "points": [[0, 0], [1, 0, 0]],
            }
        },
        422,
        ["points", 0],  # (the schema's: a point is 3 numbers)
        None,
    ),
    # all points at one place (a pen touched once): no line to label
    ("instance: one place", "post", INSTANCES, {"json": ONE_PLACE}, 422, None, "one place"),
    # NaN and infinities (accepted by the JSON parser) name their field
    (
        "instance: NaN",
        "post",
        INSTANCES,
        _raw_json(NAN_POINTS % "NaN"),
        422,
        ["points", 1, 1],
        None,
    ),
    (
        "instance: Infinity",
        "post",
        INSTANCES,
        _raw_json(NAN_POINTS % "Infinity"),
        422,
        ["points", 1, 1],
        None,
    ),
    (
        "calibration: NaN table_z",
        "put",
        "/projects/{pid}/calibration",
        _raw_json('{"table_z": NaN}'),
        422,
        "table_z",
        None,
    ),
    (
        "annotation: point outside the image",
        "post",
        ANNOTATIONS,
        {"json": {"category": "cable", "width_px": 3, "points": [[1, 1], [75, 5]]}},
        422,
        ["points", "1"],
        "more than 32 px outside the 30x20 image",
    ),
    # an image's pose or camera changed to something wrong: 422 at the body's own field
    (
        "image: bad pose",
        "patch",
        "/projects/{pid}/images/{iid}",
        {"json": {"T_robot_flange": [[1]]}},
        422,
        ["body", "T_robot_flange"],
        None,
    ),
    (
        "image: unknown camera",
        "patch",
        "/projects/{pid}/images/{iid}",
        {"json": {"camera_id": 999}},
        422,
        ["body", "camera_id"],
        None,
    ),
    # a double click: both points at one place
    (
        "annotation: one place",
        "post",
        ANNOTATIONS,
        {"json": {"category": "cable", "width_px": 3, "points": [[4, 5], [4, 5]]}},
        422,
        None,
        "one place",
    ),
]


@pytest.fixture(scope="module")
def bad_inputs_project(stack) -> tuple[int, int]:
    """A project with one category and one 30x20 px image (no camera) -> (pid, image id)."""
    c, h = stack.client, stack.admin
    pid = c.post(
        f"{API}/projects", json={"name": "bad", "categories": ["cable"]}, headers=h
    ).json()["id"]
    img = c.post(
        f"{API}/projects/{pid}/images", headers=h, files=_png_file("a.png", _png(20, 30))
    ).json()
    return pid, img["id"]


@pytest.mark.parametrize(
    "method,route,kwargs,status,loc,text",
    [case[1:] for case in BAD_LABELLING_INPUTS],
    ids=[case[0] for case in BAD_LABELLING_INPUTS],
)
def test_bad_labelling_input(stack, bad_inputs_project, method, route, kwargs, status, loc, text):
    """A bad input gets its 4xx naming the field, and nothing half-written stays behind."""
    c, h = stack.client, stack.admin
    pid, iid = bad_inputs_project
    kwargs = dict(kwargs, headers={**h, **kwargs.get("headers", {})})
    r = c.request(method, API + route.format(pid=pid, iid=iid), **kwargs)
    assert r.status_code == status, r.text
    detail = r.json()["detail"]
    first = detail if isinstance(detail, str) else detail[0]
    if isinstance(loc, str):
        assert loc in first["loc"], r.text
    elif loc is not None:
        assert first["loc"][-len(loc) :] == loc, r.text
    if text is not None:
        assert text in (first if isinstance(first, str) else first["msg"]), r.text
    assert c.get(f"{API}/projects/{pid}/images", headers=h).json()["total"] == 1
    assert c.get(f"{API}/projects/{pid}/instances", headers=h).json()["total"] == 0


def _project_with_small_camera(c, h, name):
    """A new project and its 30x20 px camera -> (project id, camera JSON)."""
    pid = c.post(f"{API}/projects", json={"name": name}, headers=h).json()["id"]
    cam = c.post(
        f"{API}/projects/{pid}/cameras",
        headers=h,
        json={"width": 30, "height": 20, "fx": 50, "fy": 50, "cx": 15, "cy": 10},
    ).json()
    return pid, cam


def test_bulk_import_is_all_or_nothing(stack):
    c, h = stack.client, stack.admin
    pid, cam = _project_with_small_camera(c, h, "zip")
    pose = np.eye(4).tolist()

    def make_zip(entries, files):
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            z.writestr("rec/poses.json", json.dumps({"camera_id": cam["id"], "images": entries}))
            for name, data in files.items():
                z.writestr(f"rec/{name}", data)
        return buf.getvalue()

    good = make_zip(
        [{"file": "a.png", "T_robot_flange": pose}, {"file": "b.png", "T_robot_flange": pose}],
        {"a.png": _png(), "b.png": _png()},
    )
    r = c.post(
        f"{API}/projects/{pid}/images/import",
        headers=h,
        files={"file": ("rec.zip", good, "application/zip")},
    )
    assert r.status_code == 201, r.text
    assert [im["camera_id"] for im in r.json()["images"]] == [cam["id"], cam["id"]]
    bad = make_zip(
        [{"file": "a.png", "T_robot_flange": pose}, {"file": "c.png", "T_robot_flange": pose}],
        {"a.png": _png(), "c.png": b"broken"},
    )
    r = c.post(
        f"{API}/projects/{pid}/images/import",
        headers=h,
        files={"file": ("rec.zip", bad, "application/zip")},
    )
    assert r.status_code == 422 and "images" in r.json()["detail"][0]["loc"]
    # poses.json of the wrong shape: a list, an entry that is not an object
    for poses, loc in (([1, 2], ["poses", "json"]), ({"images": [5]}, ["images", "0"])):
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            z.writestr("poses.json", json.dumps(poses))
            z.writestr("a.png", _png())
        r = c.post(
            f"{API}/projects/{pid}/images/import",
            headers=h,
            files={"file": ("rec.zip", buf.getvalue(), "application/zip")},
        )
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][-2:] == loc, r.text
    assert c.get(f"{API}/projects/{pid}/images", headers=h).json()["total"] == 2


def test_label_with_cnn_and_refinement_wins_back_the_drop(stack, consumer):
    from models.corrector import DEFAULT_WEIGHTS

    if not DEFAULT_WEIGHTS.exists():
        pytest.fail("the corrector weights must ship with the repository")
    noisy = make_scene(
        23,
        n_dlos=2,
        n_views=6,
        image_size=(640, 360),
        diameter_range=(0.007, 0.012),
        keypoint_spacing_m=0.02,
        operator_error_m=0.003,
        calib_error=(0.8, 0.004),
        perturb_hand_eye=True,
    )
    pid, image_ids, inst_ids = _setup_scene_project(stack, noisy, name="cnn")
    results = {}
    for correction in ("none", "cnn"):
        r = stack.client.post(
            f"{API}/projects/{pid}/jobs",
            json={"kind": "label", "correction": correction},
            headers=stack.admin,
        )
        job = stack.wait_job(r.json()["id"], timeout=600)
        assert job["status"] == "succeeded", job
        assert job["result"]["correction"] == correction
        results[correction] = _score(stack, noisy, pid, image_ids, inst_ids)
    assert job["result"]["refined"] is True
    masks = stack.client.get(
        f"{API}/projects/{pid}/images/{image_ids[0]}/masks", headers=stack.admin
    ).json()
    assert all(m["model"] and len(m["weights_sha256"]) == 64 for m in masks)
    assert results["cnn"] >= 0.8 and results["cnn"] - results["none"] >= 0.2, results


def test_camera_and_image_sizes_stay_consistent(stack):
    c, h = stack.client, stack.admin
    pid, cam = _project_with_small_camera(c, h, "sizes")
    other = c.post(
        f"{API}/projects/{pid}/cameras",
        headers=h,
        json={"width": 64, "height": 48, "fx": 50, "fy": 50, "cx": 32, "cy": 24},
    ).json()
    img = c.post(
        f"{API}/projects/{pid}/images",
        headers=h,
        files={"file": ("a.png", _png(20, 30), "image/png")},
        data={"meta": json.dumps({"camera_id": cam["id"]})},
    ).json()
    r = c.patch(
        f"{API}/projects/{pid}/images/{img['id']}", headers=h, json={"camera_id": other["id"]}
    )
    assert r.status_code == 422 and "camera_id" in r.json()["detail"][0]["loc"]
    r = c.patch(f"{API}/projects/{pid}/cameras/{cam['id']}", headers=h, json={"width": 40})
    assert r.status_code == 422 and "width" in r.json()["detail"][0]["loc"]
    r = c.patch(f"{API}/projects/{pid}/cameras/{cam['id']}", headers=h, json={"fx": 55})
    assert r.status_code == 200 and r.json()["fx"] == 55
