"""The segmenter in the service: a `train-segmenter` job trains on a project's current masks
(rejected ones never), its model version is listed, made active and downloaded; a `label` job
with `segmenter` stores its masks as machine masks in the review queue; a planning session
with a segmenter perceives RGB photos; the downloaded TorchScript model gives the service's
masks.

One model is trained (through the job, in this process, a few CPU seconds on tiny photos of a
red rope on a wooden table) and shared by the module's tests."""

from __future__ import annotations

import importlib.util
import io
import json
import os
import sys
import zipfile

import cv2
import numpy as np
import pytest
import torch

from workers.labeling.coco import decode_rle, encode_rle, rle_area, rle_bbox

torch.set_num_threads(1)  # (a shared CPU: one thread trains faster than two that wait)
pytestmark = pytest.mark.parametrize(
    "stack", os.environ.get("DLOLAB_TEST_SEGMENTER_DBS", "sqlite").split(","), indirect=True
)

API = "/api/v1"
W, H = 320, 240
INTR = {"width": W, "height": H, "fx": 300.0, "fy": 300.0, "cx": 159.5, "cy": 119.5}
T = np.eye(4)
T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down from z = 0.8
T[:3, 3] = [0.45, 0.0, 0.8]
META = {"intrinsics": INTR, "T_robot_camera": T.tolist(), "table_z": 0.0, "kind": "image"}
RED, WOOD = [200, 40, 30], [170, 140, 100]
THICK = 8  # px: the rope's width in the photos


def _uv(xy: np.ndarray, pose: np.ndarray = T) -> np.ndarray:
    """Robot-frame table points (m) -> pixels of the camera above (at `pose`)."""
    pc = (np.column_stack([xy, np.zeros(len(xy))]) - pose[:3, 3]) @ pose[:3, :3]
    return pc[:, :2] / pc[:, 2:] * 300.0 + [159.5, 119.5]


def _shape(rng: np.random.Generator) -> np.ndarray:
    """A random rope of about 0.3 m on the table (40 robot-frame points)."""
    s = np.linspace(0, 1, 40)
    x0, y0 = rng.uniform(0.29, 0.33), rng.uniform(-0.04, 0.04)
    amp, phase = rng.uniform(0.01, 0.05), rng.uniform(0, 2 * np.pi)
    return np.stack([x0 + 0.28 * s, y0 + amp * np.sin(2 * np.pi * s + phase)], 1)


def _photo(shape: np.ndarray, seed: int, pose: np.ndarray = T) -> tuple[np.ndarray, np.ndarray]:
    """The rope (red) on a wooden table, a lighting gradient and sensor noise -> (RGB, mask)."""
    rng = np.random.default_rng(seed)
    m = np.zeros((H, W), np.uint8)
    uv = np.round(_uv(shape, pose) * 4).astype(np.int32)
    cv2.polylines(m, [uv], False, 255, THICK, shift=2)
    img = np.empty((H, W, 3), np.float64)
    img[:] = WOOD
    img[m > 0] = RED
    img = img * np.linspace(0.8, 1.1, W)[None, :, None] + rng.normal(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), m > 0


def _png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()


def _post(c, url, h, **kw) -> dict:
    r = c.post(url, headers=h, **kw)
    assert r.status_code in (201, 202), r.text
    return r.json()


def _upload(stack, pid: int, rgb: np.ndarray) -> int:
    files = {"file": ("p.png", _png(rgb), "image/png")}
    return _post(stack.client, f"{API}/projects/{pid}/images", stack.admin, files=files)["id"]


def _machine_mask(stack, pid: int, image_id: int, mask: np.ndarray, **columns) -> int:
    """A machine mask row as a label job writes one (the tests' way to a given score)."""
    from backend.orm import Mask

    rle = encode_rle(mask)
    row = dict(
        project_id=pid,
        image_id=image_id,
        category="rope",
        origin="machine",
        rle=rle,
        area=rle_area(rle),
        bbox=rle_bbox(rle),
        correction="cnn",
        info={},
    )
    with stack.runtime.session_factory.begin() as s:
        m = Mask(**{**row, **columns})
        s.add(m)
        s.flush()
        return int(m.id)


def _review(stack, pid: int, mask_id: int, decision: str) -> None:
    r = stack.client.put(
        f"{API}/projects/{pid}/masks/{mask_id}/review",
        headers=stack.admin,
        json={"decision": decision},
    )
    assert r.status_code == 200, r.text


def _run(stack, pid: int, body: dict) -> dict:
    """Submit a job through the API and run it here, now (no consumer process)."""
    from backend.jobs.runner import execute_job

    job = _post(stack.client, f"{API}/projects/{pid}/jobs", stack.admin, json=body)
    execute_job(stack.runtime, job["id"])
    done = stack.client.get(f"{API}/jobs/{job['id']}", headers=stack.admin).json()
    assert done["status"] == "succeeded", done
    return done


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _field(r) -> list[str]:
    return [".".join(map(str, e["loc"])) for e in r.json()["detail"]]


@pytest.fixture(scope="module")
def trained(stack, tmp_path_factory) -> dict:
    """A project of 8 photos whose masks are of every kind, and the model the job trained."""
    from backend.jobs.context import JobContext

    c, h = stack.client, stack.admin
    pid = _post(c, f"{API}/projects", h, json={"name": "seg", "categories": ["rope"]})["id"]
    rng = np.random.default_rng(7)
    images, truth, ann = [], [], []
    for k in range(8):
        shape = _shape(rng)
        rgb, m = _photo(shape, seed=k)
        image_id = _upload(stack, pid, rgb)
        clicks = np.round(_uv(shape[::6]), 1).tolist()
        a = _post(
            c,
            f"{API}/projects/{pid}/images/{image_id}/annotations",
            h,
            json={"category": "rope", "width_px": THICK, "points": clicks},
        )
        images.append(image_id)
        truth.append(m)
        ann.append(a["id"])
    ids: dict[str, int] = {}

    def machine(k: int, score: float | None, name: str, **kw) -> None:
        mask = kw.pop("mask", truth[k])
        ids[name] = _machine_mask(
            stack, pid, images[k], mask, source=kw.pop("source", "annotation"), score=score, **kw
        )

    for k in range(4):  # good machine masks
        machine(k, 0.9, f"machine{k}", annotation_id=ann[k])
    _review(stack, pid, ids["machine0"], "accepted")
    blob = np.zeros((H, W), bool)
    blob[10:40, 10:40] = True  # a segmenter's false detection, rejected: only it drops
    machine(1, 0.95, "false_blob", source="segmenter", mask=blob)
    _review(stack, pid, ids["false_blob"], "rejected")
    human = {
        "source": "annotation",
        "source_id": ann[4],
        "rle": encode_rle(truth[4]),
    }
    ids["human4"] = _post(c, f"{API}/projects/{pid}/images/{images[4]}/masks", h, json=human)["id"]
    wrong = np.roll(truth[5], 40, axis=0)  # a machine mask off the rope, rejected
    machine(5, 0.9, "rejected5", annotation_id=ann[5], mask=wrong)
    _review(stack, pid, ids["rejected5"], "rejected")
    machine(6, 0.2, "low6", annotation_id=ann[6])  # below min_score
    machine(7, 0.8, "machine7", annotation_id=ann[7], mask=np.roll(truth[7], 3, axis=1))
    ids["human7"] = _post(
        c,
        f"{API}/projects/{pid}/images/{images[7]}/masks",
        h,
        json={"source": "annotation", "source_id": ann[7], "rle": encode_rle(truth[7])},
    )["id"]

    messages: list[str] = []
    progress = JobContext.progress

    def recording(self, fraction, message=""):  # the job's live progress, as it is reported
        messages.append(message)
        return progress(self, fraction, message)

    body = {
        "kind": "train-segmenter",
        "name": "tiny",
        "epochs": 3,
        "crops_per_image": 12,
        "input_size": 160,
        "crop_px": 64,
        "val_fraction": 0.34,
        "min_score": 0.5,
        "seed": 0,
    }
    mp = pytest.MonkeyPatch()
    mp.setattr(JobContext, "progress", recording)
    try:
        job = _run(stack, pid, body)
    finally:
        mp.undo()
    return {
        "pid": pid,
        "images": images,
        "truth": truth,
        "ids": ids,
        "job": job,
        "messages": messages,
        "model_id": job["result"]["model_id"],
        "rng": rng,
    }


def test_training_uses_the_current_masks_and_never_rejected_ones(stack, trained):
    c, h, pid = stack.client, stack.admin, trained["pid"]
    ids, images = trained["ids"], trained["images"]
    result = trained["job"]["result"]
    assert set(result) >= {"model_id", "metrics"} and result["images"] == 6, result
    metrics = result["metrics"]
    assert metrics["val_iou"] > metrics["untrained_val_iou"], metrics
    epochs = [m for m in trained["messages"] if m.startswith("epoch ")]
    assert epochs[0].startswith("epoch 1/3: train loss") and "val IoU" in epochs[-1], epochs
    assert len(epochs) == metrics["epochs_run"]

    got = c.get(f"{API}/projects/{pid}/segmenters/{trained['model_id']}", headers=h)
    assert got.status_code == 200, got.text
    model = got.json()
    data = model["manifest"]["data"]
    trained_on = {m for ms in data["mask_ids"].values() for m in ms}
    assert ids["rejected5"] not in trained_on and ids["false_blob"] not in trained_on
    assert ids["low6"] not in trained_on and ids["machine7"] not in trained_on
    want = {ids["machine0"], ids["machine1"], ids["machine2"], ids["machine3"]}
    assert trained_on == want | {ids["human4"], ids["human7"]}
    # the image of a DLO whose only mask was rejected (or too unsure) is left out whole
    assert set(data["left_out"]) == {str(images[5]), str(images[6])}
    assert sorted(data["image_ids"]) == sorted(data["train_image_ids"] + data["val_image_ids"])
    assert images[1] in data["image_ids"] and data["counts"]["rejected"] == 2
    assert model["manifest"]["sha256"] == model["sha256"] == result["weights_sha256"]
    assert model["name"] == "tiny" and model["active"] is True and len(model["curve"]) >= 1

    listed = c.get(f"{API}/projects/{pid}/segmenters", headers=h).json()
    assert [m["id"] for m in listed["items"]] == [trained["model_id"]]
    curve = c.get(f"{API}/projects/{pid}/segmenters/{trained['model_id']}/curve.png", headers=h)
    assert curve.status_code == 200 and curve.content[:4] == b"\x89PNG"
    assert c.get(f"{API}/projects/{pid}/segmenters/999999", headers=h).status_code == 404


def test_a_project_without_usable_masks_is_a_422_and_trains_nothing(stack, trained):
    c, h = stack.client, stack.admin
    pid = _post(c, f"{API}/projects", h, json={"name": "seg-empty"})["id"]
    r = c.post(f"{API}/projects/{pid}/jobs", headers=h, json={"kind": "train-segmenter"})
    assert r.status_code == 422 and _field(r) == ["body.kind"], r.text
    rgb, m = _photo(_shape(trained["rng"]), seed=50)
    image_id = _upload(stack, pid, rgb)
    _machine_mask(stack, pid, image_id, m, source="segmenter", score=0.3)
    r = c.post(f"{API}/projects/{pid}/jobs", headers=h, json={"kind": "train-segmenter"})
    assert r.status_code == 422 and _field(r) == ["body.min_score"], r.text
    r = c.post(
        f"{API}/projects/{pid}/jobs", headers=h, json={"kind": "train-segmenter", "epochs": 0}
    )
    assert r.status_code == 422 and "epochs" in _field(r)[0], r.text
    assert c.get(f"{API}/projects/{pid}/segmenters", headers=h).json()["items"] == []


def test_a_prelabel_job_stores_masks_that_enter_the_review_queue(stack, trained):
    c, h, pid, model_id = stack.client, stack.admin, trained["pid"], trained["model_id"]
    new = [_photo(_shape(trained["rng"]), seed=100 + k) for k in range(2)]
    image_ids = [_upload(stack, pid, rgb) for rgb, _ in new]
    job = _run(stack, pid, {"kind": "label", "segmenter": "active", "image_ids": image_ids})
    assert job["params"]["segmenter"] == model_id  # "active" is stored as the model's id
    assert job["result"]["segmenter"] == model_id and job["result"]["images"] == 2
    for image_id, (_, truth) in zip(image_ids, new, strict=True):
        masks = c.get(f"{API}/projects/{pid}/images/{image_id}/masks", headers=h).json()
        assert masks, f"image {image_id}: no masks"
        for m in masks:
            assert (m["source"], m["origin"], m["review"]) == ("segmenter", "machine", "pending")
            assert 0.0 < m["score"] <= 1.0 and m["model"] == f"segmenter:{model_id}"
        union = np.logical_or.reduce([decode_rle(m["rle"]) for m in masks])
        assert _iou(union, truth) > 0.5, _iou(union, truth)
        queue = c.get(
            f"{API}/projects/{pid}/review?image_id={image_id}&review=pending", headers=h
        ).json()
        assert sorted(q["id"] for q in queue["items"]) == sorted(m["id"] for m in masks)
        assert [q["score"] for q in queue["items"]] == sorted(q["score"] for q in queue["items"])

    # a rejected prediction is never stored again; a new run replaces the pending ones
    first = c.get(f"{API}/projects/{pid}/images/{image_ids[0]}/masks", headers=h).json()
    _review(stack, pid, first[0]["id"], "rejected")
    again = _run(stack, pid, {"kind": "label", "segmenter": model_id, "image_ids": image_ids[:1]})
    assert again["result"]["not_again"] >= 1, again["result"]
    after = c.get(f"{API}/projects/{pid}/images/{image_ids[0]}/masks", headers=h).json()
    rejected = [m for m in after if m["review"] == "rejected"]
    assert [m["id"] for m in rejected] == [first[0]["id"]]
    assert len(after) == len(first)  # the others stored again, the rejected one not

    # an image whose DLO has a person's mask already gets no second mask of it
    rgb, truth = _photo(_shape(trained["rng"]), seed=150)
    labelled = _upload(stack, pid, rgb)
    a = _post(
        c,
        f"{API}/projects/{pid}/images/{labelled}/annotations",
        h,
        json={"category": "rope", "width_px": THICK, "points": [[10, 10], [50, 50]]},
    )
    human = {"source": "annotation", "source_id": a["id"], "rle": encode_rle(truth)}
    _post(c, f"{API}/projects/{pid}/images/{labelled}/masks", h, json=human)
    done = _run(stack, pid, {"kind": "label", "segmenter": model_id, "image_ids": [labelled]})
    assert done["result"]["not_again"] >= 1, done["result"]
    masks = c.get(f"{API}/projects/{pid}/images/{labelled}/masks", headers=h).json()
    assert all(_iou(decode_rle(m["rle"]), truth) < 0.5 for m in masks if m["source"] == "segmenter")

    other = _post(c, f"{API}/projects", h, json={"name": "seg-other"})["id"]
    r = c.post(f"{API}/projects/{other}/jobs", headers=h, json={"kind": "label", "segmenter": 1})
    assert r.status_code == 422 and _field(r) == ["body.segmenter"], r.text
    r = c.post(
        f"{API}/projects/{other}/jobs", headers=h, json={"kind": "label", "segmenter": "active"}
    )
    assert r.status_code == 422 and _field(r) == ["body.segmenter"], r.text


def test_a_planning_session_with_a_segmenter_sees_the_dlo_in_an_rgb_photo(stack, trained):
    c, h = stack.client, stack.admin
    body = {"length": 0.3, "mass": 0.05, "target": "U", "target_centre": [0.45, 0.0]}
    r = c.post(f"{API}/planning/sessions", headers=h, json={**body, "segmenter_id": 999999})
    assert r.status_code == 422 and _field(r) == ["body.segmenter_id"], r.text
    sess = _post(
        c, f"{API}/planning/sessions", h, json={**body, "segmenter_id": trained["model_id"]}
    )
    assert sess["segmenter_id"] == trained["model_id"]
    s = np.linspace(0, 1, 16)
    shape = np.stack([0.31 + 0.28 * s, 0.03 * np.sin(2 * np.pi * s)], 1)
    t = np.linspace(0, 15, 60)
    dense = np.stack([np.interp(t, np.arange(16), shape[:, k]) for k in (0, 1)], 1)
    rgb, truth = _photo(dense, seed=7)
    r = c.post(
        f"{API}/planning/sessions/{sess['id']}/observations",
        headers=h,
        files={"file": ("p.png", _png(rgb), "application/octet-stream")},
        data={"meta": json.dumps(META)},
    )
    assert r.status_code == 201, r.text
    step = r.json()
    obs = step["observation"]
    assert obs["kind"] == "image" and obs["segmenter"]["id"] == trained["model_id"]
    assert "colour_key" not in obs
    assert _iou(decode_rle(obs["mask"]), truth) > 0.5
    seen = np.array(step["observed"])
    assert np.linalg.norm(seen - shape, axis=1).mean() < 0.01, seen
    # no segmenter and no colour key: the photo is still a 422 naming the colour key
    plain = _post(c, f"{API}/planning/sessions", h, json=body)
    r = c.post(
        f"{API}/planning/sessions/{plain['id']}/observations",
        headers=h,
        files={"file": ("p.png", _png(rgb), "application/octet-stream")},
        data={"meta": json.dumps(META)},
    )
    assert r.status_code == 422 and _field(r) == ["body.meta.colour_key"], r.text


def test_the_downloaded_model_gives_the_services_masks(stack, trained, tmp_path):
    c, h, pid, model_id = stack.client, stack.admin, trained["pid"], trained["model_id"]
    rgb, _ = _photo(_shape(trained["rng"]), seed=200)
    image_id = _upload(stack, pid, rgb)
    _run(stack, pid, {"kind": "label", "segmenter": model_id, "image_ids": [image_id]})
    service = c.get(f"{API}/projects/{pid}/images/{image_id}/masks", headers=h).json()
    assert service

    r = c.get(f"{API}/projects/{pid}/segmenters/{model_id}/export", headers=h)
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip", r.text
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        assert set(zf.namelist()) >= {"segmenter.pt", "postprocess.py", "manifest.json"}
        zf.extractall(tmp_path)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["id"] == model_id and manifest["sha256"] == service[0]["weights_sha256"]
    spec = importlib.util.spec_from_file_location("cell_postprocess", tmp_path / "postprocess.py")
    assert spec is not None and spec.loader is not None
    post = importlib.util.module_from_spec(spec)
    sys.modules["cell_postprocess"] = post  # (dataclasses look their module up)
    try:
        spec.loader.exec_module(post)
        model = torch.jit.load(str(tmp_path / "segmenter.pt")).eval()
        cell = post.segment(model, rgb, manifest)
    finally:
        del sys.modules["cell_postprocess"]
    ours = [decode_rle(m["rle"]) for m in service]
    assert len(cell) == len(ours)
    for mask in ours:  # each service mask is one of the cell's
        assert max(_iou(mask, p.mask) for p in cell) > 0.99
    assert sorted(round(p.score, 3) for p in cell) == pytest.approx(
        sorted(round(m["score"], 3) for m in service), abs=2e-3
    )
    again = c.get(f"{API}/projects/{pid}/segmenters/{model_id}/export", headers=h)
    assert again.content == r.content  # made once per version


def test_a_cancelled_training_stores_no_model(stack, trained):
    from backend.jobs.context import JobContext
    from backend.jobs.runner import execute_job

    c, h, pid = stack.client, stack.admin, trained["pid"]
    body = {"kind": "train-segmenter", "epochs": 50, "input_size": 160, "crop_px": 64}
    job = _post(c, f"{API}/projects/{pid}/jobs", h, json=body)
    progress = JobContext.progress

    def cancel_when_training(self, fraction, message=""):
        progress(self, fraction, message)
        if message.startswith("training on"):  # (the trainer asks after each batch)
            assert c.post(f"{API}/jobs/{job['id']}/cancel", headers=h).status_code == 200

    mp = pytest.MonkeyPatch()
    mp.setattr(JobContext, "progress", cancel_when_training)
    try:
        execute_job(stack.runtime, job["id"])
    finally:
        mp.undo()
    done = c.get(f"{API}/jobs/{job['id']}", headers=h).json()
    assert done["status"] == "cancelled", done
    listed = c.get(f"{API}/projects/{pid}/segmenters", headers=h).json()
    assert [m["id"] for m in listed["items"]] == [trained["model_id"]]


def test_prelabelling_fits_the_3d_instances_to_the_masks_across_views(stack, trained):
    """A recording's pen line 10 mm off the rope: the pre-label job's fit across 4 posed views
    of the segmenter's masks brings the refined centreline onto the rope."""
    from backend.orm import Refinement

    c, h, pid, model_id = stack.client, stack.admin, trained["pid"], trained["model_id"]
    cam = _post(c, f"{API}/projects/{pid}/cameras", h, json=INTR)["id"]
    rope = _shape(np.random.default_rng(11))
    dense = np.stack(
        [np.interp(np.linspace(0, 39, 120), np.arange(40), rope[:, k]) for k in (0, 1)], 1
    )
    rec = _post(c, f"{API}/projects/{pid}/recordings", h, json={"name": "fit"})["id"]
    image_ids, poses = [], []
    for k, (dx, dy) in enumerate([(-0.04, -0.03), (0.04, -0.03), (-0.04, 0.03), (0.04, 0.03)]):
        pose = T.copy()
        pose[:2, 3] += [dx, dy]
        rgb, _ = _photo(dense, seed=400 + k, pose=pose)
        poses.append(pose)
        meta = {"camera_id": cam, "T_robot_flange": pose.tolist(), "recording_id": rec}
        files = {"file": ("v.png", _png(rgb), "image/png")}
        url = f"{API}/projects/{pid}/images"
        image_ids.append(_post(c, url, h, files=files, data={"meta": json.dumps(meta)})["id"])
    touches = np.column_stack([rope[::4] + [0.0, 0.010], np.full(len(rope[::4]), 0.008)])
    inst = {
        "category": "rope",
        "diameter": 0.008,
        "frame": "robot",
        "points": touches.tolist(),
        "recording_id": rec,
    }
    _post(c, f"{API}/projects/{pid}/instances", h, json=inst)
    job = _run(stack, pid, {"kind": "label", "segmenter": model_id, "image_ids": image_ids})
    fitted = job["result"]["fitted"]
    assert [(f["recording_id"], f["views"], f["instances"]) for f in fitted] == [(rec, 4, 1)]
    assert fitted[0]["fallback"] is None, fitted
    with stack.runtime.session_factory() as s:
        row = s.query(Refinement).filter_by(job_id=job["id"]).one()
        line = np.asarray(row.instances[0]["centreline_robot"])
        refined_poses = {v["image_id"]: np.asarray(v["T_robot_camera"]) for v in row.views}
    from scipy.spatial import cKDTree

    def px_off(points: np.ndarray, pose: np.ndarray, truth_pose: np.ndarray) -> float:
        """Mean px distance of 3D points seen from `pose` to the rope as photographed."""
        pc = (points - pose[:3, 3]) @ pose[:3, :3]
        uv = pc[:, :2] / pc[:, 2:] * 300.0 + [159.5, 119.5]
        return float(cKDTree(_uv(dense, truth_pose)).query(uv)[0].mean())

    pen = np.column_stack([touches[:, :2], touches[:, 2] - 0.004])
    for image_id, pose in zip(image_ids, poses, strict=True):
        before, after = px_off(pen, pose, pose), px_off(line, refined_poses[image_id], pose)
        assert before > 3.0 and after < 0.5 * before, (image_id, before, after)
    # (a shift common to all views is shared between the instance and the poses)
    moved = cKDTree(dense).query(line[:, :2])[0].mean()
    assert moved < 0.8 * cKDTree(dense).query(touches[:, :2])[0].mean()
