"""The review queue: every machine mask of a project, lowest score first, filtered and paged,
with the DLO's centreline; decisions stored with who and when; decided masks kept by the next
label job; rejected ones left out of the export; images with every mask decided are "done"."""

from __future__ import annotations

import json

import numpy as np

from tests.backend.test_recordings import CAMERA, LOOK_DOWN, TOUCHES, _png
from tests.conftest import make_user

API = "/api/v1"
# three 2D lines: two on image 1, one on image 2 (the pen's line, v = 60, is on both)
LINES = {1: [[[20, 30], [140, 30]], [[20, 95], [140, 95]]], 2: [[[30, 20], [30, 100]]]}


def _ok(r, code: int = 200) -> dict:
    assert r.status_code == code, r.text
    return r.json()


def _project(stack) -> dict:
    """A project with two posed images, one 3D instance seen in both and three annotations,
    labelled once (correction none): 5 machine masks; a reviewer member."""
    c, h = stack.client, stack.admin
    pid = _ok(
        c.post(f"{API}/projects", headers=h, json={"name": "rev", "categories": ["cable"]}), 201
    )["id"]
    cam = _ok(c.post(f"{API}/projects/{pid}/cameras", headers=h, json=CAMERA), 201)["id"]
    meta = json.dumps({"camera_id": cam, "T_robot_flange": LOOK_DOWN})
    images, anns = {}, {}
    for k in (1, 2):
        files = {"file": (f"v{k}.png", _png(), "image/png")}
        url = f"{API}/projects/{pid}/images"
        images[k] = _ok(c.post(url, headers=h, files=files, data={"meta": meta}), 201)["id"]
        for pts in LINES[k]:
            body = {"category": "cable", "width_px": 5, "points": pts}
            url = f"{API}/projects/{pid}/images/{images[k]}/annotations"
            anns[tuple(map(tuple, pts))] = _ok(c.post(url, headers=h, json=body), 201)["id"]
    body = {"category": "cable", "diameter": 0.01, "frame": "tracker", "points": TOUCHES}
    inst = _ok(c.post(f"{API}/projects/{pid}/instances", headers=h, json=body), 201)["id"]
    reviewer, uid = make_user(stack, "reviewer")
    member = {"user_id": uid, "role": "annotator"}
    _ok(c.post(f"{API}/projects/{pid}/members", headers=h, json=member), 201)
    job = _label(stack, pid)
    return {"pid": pid, "images": images, "anns": anns, "inst": inst, "job": job,
            "reviewer": reviewer, "uid": uid}  # fmt: skip


def _label(stack, pid: int) -> int:
    r = stack.client.post(
        f"{API}/projects/{pid}/jobs",
        headers=stack.admin,
        json={"kind": "label", "correction": "none", "refine": False},
    )
    job = _ok(r, 202)["id"]
    done = stack.wait_job(job)
    assert done["status"] == "succeeded", done
    return job


def _queue(stack, pid: int, query: str = "") -> dict:
    return _ok(stack.client.get(f"{API}/projects/{pid}/review?{query}", headers=stack.admin))


def _decide(stack, p: dict, mask_id: int, decision: str, if_match: str | None = None):
    url = f"{API}/projects/{p['pid']}/masks/{mask_id}/review"
    headers = {**p["reviewer"], **({"If-Match": if_match} if if_match else {})}
    return stack.client.put(url, headers=headers, json={"decision": decision})


def test_queue_is_lowest_score_first_filtered_and_paged(stack, consumer):
    p = _project(stack)
    pid, (img1, img2) = p["pid"], (p["images"][1], p["images"][2])
    from backend.orm import Mask

    # distinct scores, not in id order, so that the order can only come from the score
    with stack.runtime.session_factory.begin() as s:
        masks = s.query(Mask).filter(Mask.project_id == pid).order_by(Mask.id).all()
        assert len(masks) == 5 and all(m.origin == "machine" for m in masks)
        for m, score in zip(masks, (0.7, 0.1, 0.9, 0.3, 0.5), strict=True):
            m.score = score
    page = _queue(stack, pid)
    scores = [m["score"] for m in page["items"]]
    assert scores == [0.1, 0.3, 0.5, 0.7, 0.9] and page["total"] == 5
    assert page["counts"] == {
        "images": 2,
        "images_with_masks": 2,
        "images_done": 0,
        "masks": {"pending": 5, "accepted": 0, "rejected": 0},
    }
    paged = _queue(stack, pid, "offset=2&limit=2")
    assert [m["score"] for m in paged["items"]] == [0.5, 0.7] and paged["total"] == 5

    only = _queue(stack, pid, f"image_id={img2}")["items"]
    assert {m["image_id"] for m in only} == {img2} and len(only) == 2
    by_inst = _queue(stack, pid, f"instance_id={p['inst']}")["items"]
    assert {m["image_id"] for m in by_inst} == {img1, img2}
    assert all(m["source"] == "instance" for m in by_inst)
    assert len(_queue(stack, pid, f"job_id={p['job']}")["items"]) == 5
    assert _queue(stack, pid, f"job_id={p['job'] + 1000}")["total"] == 0
    line = LINES[1][0]
    ann = p["anns"][tuple(map(tuple, line))]
    (one,) = _queue(stack, pid, f"annotation_id={ann}")["items"]
    # the centreline drawn over the crop: an annotation's points; an instance's projection
    assert one["centreline_px"] == line and one["rle"]["size"] == [120, 160]
    uv = np.asarray(by_inst[0]["centreline_px"])
    assert np.allclose(uv[:, 1], 60.0, atol=0.5) and uv[:, 0].min() < 70 < 90 < uv[:, 0].max()
    # bad filters name the field
    r = stack.client.get(f"{API}/projects/{pid}/review?image_id=0", headers=stack.admin)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "image_id"]


def test_decisions_are_kept_by_label_jobs_and_rejected_masks_not_exported(stack, consumer):
    p = _project(stack)
    pid, img1 = p["pid"], p["images"][1]
    c = stack.client
    in_img1 = _queue(stack, pid, f"image_id={img1}")["items"]
    inst_mask = next(m for m in in_img1 if m["source"] == "instance")
    a1, a2 = (m for m in in_img1 if m["source"] == "annotation")

    r = _decide(stack, p, inst_mask["id"], "accepted")
    got = _ok(r)
    assert got["review"] == "accepted" and got["reviewed_by"] == p["uid"]
    assert got["reviewed_at"] is not None and r.headers["ETag"]
    rejected = _ok(_decide(stack, p, a1["id"], "rejected"))
    assert rejected["review"] == "rejected" and rejected["reviewed_by"] == p["uid"]
    counts = _queue(stack, pid)["counts"]
    assert counts["images_done"] == 0  # a2 is still pending
    assert counts["masks"] == {"pending": 3, "accepted": 1, "rejected": 1}
    _ok(_decide(stack, p, a2["id"], "accepted"))
    assert _queue(stack, pid)["counts"]["images_done"] == 1
    assert [m["id"] for m in _queue(stack, pid, "review=rejected")["items"]] == [a1["id"]]

    # a stale version is refused, a bad decision names the field, another project's mask is 404
    r = _decide(stack, p, a2["id"], "rejected", if_match='"1"')
    assert r.status_code == 409, r.text
    r = _decide(stack, p, a2["id"], "maybe")
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "decision"]
    other = _ok(c.post(f"{API}/projects", headers=stack.admin, json={"name": "x"}), 201)["id"]
    r = c.put(
        f"{API}/projects/{other}/masks/{a2['id']}/review",
        headers=stack.admin,
        json={"decision": "accepted"},
    )
    assert r.status_code == 404, r.text

    # the next label job keeps the decided masks (same rows) and adds none for their DLOs;
    # the pending ones of image 2 are replaced
    job2 = _label(stack, pid)
    after = _queue(stack, pid)["items"]
    assert len(after) == 5
    kept = {m["id"]: m for m in after if m["image_id"] == img1}
    assert set(kept) == {inst_mask["id"], a1["id"], a2["id"]}
    assert kept[a1["id"]]["review"] == "rejected" and kept[a1["id"]]["job_id"] == p["job"]
    fresh = [m for m in after if m["image_id"] != img1]
    # (by job: SQLite may hand a deleted last row's id out again)
    assert len(fresh) == 2 and all(m["job_id"] == job2 for m in fresh)

    coco = _ok(c.get(f"{API}/projects/{pid}/export/coco", headers=stack.admin))
    exported = {a["id"]: a for a in coco["annotations"]}
    assert a1["id"] not in exported and len(exported) == 4
    assert exported[inst_mask["id"]]["dlolab_review"] == "accepted"

    # undo: pending again (who and when cleared), replaced by the next job, exported again
    undone = _ok(_decide(stack, p, a1["id"], "pending"))
    assert undone["reviewed_by"] is None and undone["reviewed_at"] is None
    _label(stack, pid)
    coco = _ok(c.get(f"{API}/projects/{pid}/export/coco", headers=stack.admin))
    again = [a for a in coco["annotations"] if a["dlolab_instance_id"] == p["anns"][
        tuple(map(tuple, LINES[1][0]))] and a["dlolab_source"] == "annotation"]  # fmt: skip
    assert len(again) == 1 and again[0]["dlolab_review"] == "pending"
    assert _queue(stack, pid)["counts"]["images_done"] == 0
