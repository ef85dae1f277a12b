"""A refused recording zip: one 422 lists every entry's problem (what the set-up page shows),
and nothing of it is stored."""

from __future__ import annotations

import io
import json
import zipfile

import cv2
import numpy as np

API = "/api/v1"


def _png() -> bytes:
    return cv2.imencode(".png", np.full((48, 64, 3), 128, np.uint8))[1].tobytes()


def test_a_refused_zip_lists_every_entrys_problem(stack):
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "zip problems"}, headers=h).json()["id"]
    eye = np.eye(4).tolist()
    images = [
        {"file": "a.png", "T_robot_flange": eye},
        {"file": "gone.png", "T_robot_flange": eye},
        {"file": "c.png", "T_robot_flange": [[1, 0, 0]]},
        {"file": "d.png", "T_robot_flange": eye, "camera_id": 99999},
        7,
    ]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("poses.json", json.dumps({"images": images}))
        for name in ("a.png", "c.png", "d.png"):
            z.writestr(name, _png())
    r = c.post(
        f"{API}/projects/{pid}/images/import",
        headers=h,
        files={"file": ("rec.zip", buf.getvalue(), "application/zip")},
    )
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    locs = [".".join(d["loc"][1:]) for d in detail]
    assert locs[0] == "poses.json.images.1.file" and "'gone.png'" in detail[0]["msg"]
    assert locs[1].startswith("poses.json.images.2.T_robot_flange")
    assert locs[2] == "poses.json.images.3.camera_id"
    assert locs[3] == "poses.json.images.4" and len(detail) == 4
    assert c.get(f"{API}/projects/{pid}/images", headers=h).json()["total"] == 0
