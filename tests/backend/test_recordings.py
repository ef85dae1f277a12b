"""Recordings: several scenes in one project, each with its images, instances and calibration.

A label job labels each instance only in its own recording's posed images, projected with
that recording's calibration; recording ids of another project are a 422 naming the field;
a recording that holds anything is not deleted (409)."""

from __future__ import annotations

import io
import json
import zipfile

import cv2
import numpy as np

from workers.labeling.coco import decode_rle

API = "/api/v1"
W, H = 160, 120
CAMERA = {"width": W, "height": H, "fx": 100.0, "fy": 100.0, "cx": 80.0, "cy": 60.0}
# the camera 0.5 m above the robot's origin, looking straight down (x right, y flipped)
LOOK_DOWN = [[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, 0.5], [0, 0, 0, 1.0]]
# the pen's touches in the tracker frame: a line along x through the origin
TOUCHES = [[-0.1, 0.0, 0.0], [0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]


def _translation(y: float) -> list[list[float]]:
    T = np.eye(4)
    T[1, 3] = y
    return T.tolist()


def _png() -> bytes:
    return cv2.imencode(".png", np.full((H, W, 3), 200, np.uint8))[1].tobytes()


def _post(c, url, h, **kw):
    r = c.post(url, headers=h, **kw)
    assert r.status_code == 201, r.text
    return r.json()


def _image(c, h, pid, cam, recording_id=None) -> int:
    meta = {"camera_id": cam, "T_robot_flange": LOOK_DOWN, "recording_id": recording_id}
    files = {"file": ("v.png", _png(), "image/png")}
    return _post(
        c, f"{API}/projects/{pid}/images", h, files=files, data={"meta": json.dumps(meta)}
    )["id"]


def _instance(c, h, pid, recording_id=None) -> int:
    body = {"category": "cable", "diameter": 0.01, "frame": "tracker", "points": TOUCHES}
    return _post(
        c, f"{API}/projects/{pid}/instances", h, json={**body, "recording_id": recording_id}
    )["id"]


def _rows_of(mask: dict) -> float:
    """The mean row (v, px) of a mask's pixels."""
    return float(np.nonzero(decode_rle(mask["rle"]))[0].mean())


def test_recordings_label_their_own_images_with_their_own_calibration(stack, consumer):
    c, h = stack.client, stack.admin
    pid = _post(c, f"{API}/projects", h, json={"name": "recs", "categories": ["cable"]})["id"]
    cam = _post(c, f"{API}/projects/{pid}/cameras", h, json=CAMERA)["id"]
    a = _post(c, f"{API}/projects/{pid}/recordings", h, json={"name": "scene A"})
    b = _post(c, f"{API}/projects/{pid}/recordings", h, json={"name": "scene B"})
    assert a["images"] == 0 and not a["own_calibration"]
    # B's tracker sits 5 cm along robot +y: its pen line is seen 10 px higher (v = 50)
    r = c.put(
        f"{API}/projects/{pid}/recordings/{b['id']}/calibration",
        headers=h,
        json={"T_robot_tracker": _translation(0.05)},
    )
    assert r.status_code == 200, r.text
    assert r.json()["own"] == ["T_robot_tracker"] and r.json()["table_z"] == 0.0
    got = c.get(f"{API}/projects/{pid}/recordings/{b['id']}/calibration", headers=h).json()
    assert (
        got["T_robot_tracker"] == _translation(0.05)
        and got["T_flange_camera"] == np.eye(4).tolist()
    )
    img_a, img_b = _image(c, h, pid, cam, a["id"]), _image(c, h, pid, cam, b["id"])
    img_default = _image(c, h, pid, cam)
    inst_a, inst_b = _instance(c, h, pid, a["id"]), _instance(c, h, pid, b["id"])

    listed = c.get(f"{API}/projects/{pid}/recordings", headers=h).json()
    counts = {r["id"]: (r["images"], r["instances"], r["own_calibration"]) for r in listed["items"]}
    assert counts == {a["id"]: (1, 1, False), b["id"]: (1, 1, True)}
    assert listed["default"] == {"images": 1, "instances": 0}
    only_b = c.get(f"{API}/projects/{pid}/images?recording_id={b['id']}", headers=h).json()
    assert [im["id"] for im in only_b["items"]] == [img_b]
    assert only_b["items"][0]["recording_id"] == b["id"]
    default = c.get(f"{API}/projects/{pid}/images?recording_id=0", headers=h).json()
    assert [im["id"] for im in default["items"]] == [img_default]
    insts = c.get(f"{API}/projects/{pid}/instances?recording_id={a['id']}", headers=h).json()
    assert [i["id"] for i in insts["items"]] == [inst_a]

    job = c.post(
        f"{API}/projects/{pid}/jobs", headers=h, json={"kind": "label", "correction": "none"}
    )
    assert job.status_code == 202, job.text
    done = stack.wait_job(job.json()["id"])
    assert done["status"] == "succeeded", done
    assert [p["recording_id"] for p in done["result"]["recordings"]] == [a["id"], b["id"], None]

    def masks(image_id: int) -> list[dict]:
        return c.get(f"{API}/projects/{pid}/images/{image_id}/masks", headers=h).json()

    in_a, in_b = masks(img_a), masks(img_b)
    assert [m["instance_id"] for m in in_a] == [inst_a]
    assert [m["instance_id"] for m in in_b] == [inst_b]
    assert masks(img_default) == []  # no instance of the default recording
    assert abs(_rows_of(in_a[0]) - 60.0) < 1.5, _rows_of(in_a[0])
    assert abs(_rows_of(in_b[0]) - 50.0) < 1.5, _rows_of(in_b[0])


def test_recording_ids_of_other_projects_are_422_and_full_recordings_stay(stack):
    c, h = stack.client, stack.admin
    pid = _post(c, f"{API}/projects", h, json={"name": "r1", "categories": ["cable"]})["id"]
    other = _post(c, f"{API}/projects", h, json={"name": "r2", "categories": ["cable"]})["id"]
    foreign = _post(c, f"{API}/projects/{other}/recordings", h, json={"name": "theirs"})["id"]
    mine = _post(c, f"{API}/projects/{pid}/recordings", h, json={"name": "mine"})["id"]

    def loc(r) -> list:
        assert r.status_code == 422, r.text
        return r.json()["detail"][0]["loc"]

    meta = {"recording_id": foreign}
    r = c.post(
        f"{API}/projects/{pid}/images",
        headers=h,
        files={"file": ("v.png", _png(), "image/png")},
        data={"meta": json.dumps(meta)},
    )
    assert loc(r) == ["body", "meta", "recording_id"]
    body = {"category": "cable", "diameter": 0.01, "points": TOUCHES, "recording_id": foreign}
    assert loc(c.post(f"{API}/projects/{pid}/instances", headers=h, json=body)) == [
        "body",
        "recording_id",
    ]

    def zipped(recording_id: int) -> dict:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            poses = {"images": [{"file": "a.png"}], "recording_id": recording_id}
            z.writestr("poses.json", json.dumps(poses))
            z.writestr("a.png", _png())
        return {"file": ("rec.zip", buf.getvalue(), "application/zip")}

    url = f"{API}/projects/{pid}/images/import"
    r = c.post(url, headers=h, files=zipped(foreign))
    # (a zip entry's loc as every other one's: docs/LIMITS.md, "poses.json" split at its dot)
    assert loc(r) == ["body", "poses", "json", "recording_id"]
    r = c.post(url, headers=h, files=zipped(foreign), data={"recording_id": foreign})
    assert loc(r) == ["body", "recording_id"]
    also_mine = _post(c, f"{API}/projects/{pid}/recordings", h, json={"name": "also"})["id"]
    r = c.post(url, headers=h, files=zipped(also_mine), data={"recording_id": mine})
    assert loc(r) == ["body", "recording_id"]  # (the form and poses.json disagree)
    assert c.get(f"{API}/projects/{pid}/images", headers=h).json()["total"] == 0

    # an import into a recording, then that recording is not deleted while it holds them
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("poses.json", json.dumps({"a.png": LOOK_DOWN}))
        z.writestr("a.png", _png())
    files = {"file": ("rec.zip", buf.getvalue(), "application/zip")}
    r = c.post(
        f"{API}/projects/{pid}/images/import", headers=h, files=files, data={"recording_id": mine}
    )
    assert r.status_code == 201, r.text
    image = r.json()["images"][0]
    assert image["recording_id"] == mine
    r = c.delete(f"{API}/projects/{pid}/recordings/{mine}", headers=h)
    assert r.status_code == 409 and "1 image(s)" in r.text, r.text
    assert c.get(f"{API}/projects/{pid}/images/{image['id']}", headers=h).status_code == 200
    # moved to the default recording, the recording is empty and goes
    r = c.patch(
        f"{API}/projects/{pid}/images/{image['id']}", headers=h, json={"recording_id": foreign}
    )
    assert loc(r) == ["body", "recording_id"]
    r = c.patch(
        f"{API}/projects/{pid}/images/{image['id']}", headers=h, json={"recording_id": None}
    )
    assert r.status_code == 200 and r.json()["recording_id"] is None, r.text
    r = c.patch(f"{API}/projects/{pid}/recordings/{mine}", headers=h, json={"name": "renamed"})
    assert r.status_code == 200 and r.json()["name"] == "renamed", r.text
    assert (
        c.patch(
            f"{API}/projects/{pid}/recordings/{mine}", headers=h, json={"name": None}
        ).status_code
        == 422
    )
    assert c.delete(f"{API}/projects/{pid}/recordings/{mine}", headers=h).status_code == 204
    assert c.get(f"{API}/projects/{pid}/recordings/{mine}", headers=h).status_code == 404
    # another project's recording is not this one's
    assert c.get(f"{API}/projects/{pid}/recordings/{foreign}", headers=h).status_code == 404
