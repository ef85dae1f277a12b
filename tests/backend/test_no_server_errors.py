"""Every route answers malformed input with a 4xx, never a 500 (a sweep over the OpenAPI routes)."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
from fastapi.testclient import TestClient

API = "/api/v1"

# JSON bodies of the wrong shape, wrong types, NaN (which the parser accepts) and degenerate
# geometry: each route must refuse them (or, where a field is optional, accept them) with < 500
BODIES = [
    "{}",
    "[]",
    '"x"',
    "5",
    '{"x": 1}',
    '{"points": [[3, 4], [3, 4]], "width_px": 4, "category": "cable", "diameter": 0.01}',
    '{"points": "x", "shape": 7, "target": {}, "params": [], "action": null}',
    '{"points": [[1, NaN], [2, 3]], "width_px": NaN, "shape": [[NaN, 0], [1, 1]]}',
]
FILES = [
    b"",
    b"garbage",
    b"\x89PNG\r\n\x1a\n\x00\x00",
    b"PK\x03\x04broken",
    b"ply\nformat",
    b'{"images": [1], "categories": [2], "annotations": [3]}',  # COCO of the wrong types
    b"[[1, 2, 3], [4, 5]]",
]


def _fixtures(c, h) -> dict[str, int]:
    pid = c.post(f"{API}/projects", json={"name": "sweep", "categories": ["cable"]}, headers=h)
    pid = pid.json()["id"]
    cam = c.post(
        f"{API}/projects/{pid}/cameras",
        headers=h,
        json={"width": 30, "height": 20, "fx": 50, "fy": 50, "cx": 15, "cy": 10},
    ).json()["id"]
    ok, png = cv2.imencode(".png", np.full((20, 30, 3), 200, np.uint8))
    image = c.post(
        f"{API}/projects/{pid}/images",
        headers=h,
        files={"file": ("a.png", png.tobytes(), "image/png")},
        data={"meta": json.dumps({"camera_id": cam, "T_robot_flange": np.eye(4).tolist()})},
    ).json()["id"]
    inst = c.post(
        f"{API}/projects/{pid}/instances",
        headers=h,
        json={"category": "cable", "diameter": 0.005, "points": [[0, 0, 0], [0.1, 0, 0]]},
    ).json()["id"]
    ann = c.post(
        f"{API}/projects/{pid}/images/{image}/annotations",
        headers=h,
        json={"category": "cable", "width_px": 3, "points": [[2, 2], [25, 15]]},
    ).json()["id"]
    return {
        "project_id": pid,
        "camera_id": cam,
        "image_id": image,
        "instance_id": inst,
        "annotation_id": ann,
        "mask_id": 999999,
        "job_id": 999999,
        "user_id": 999999,
        "session_id": 999999,
        "dataset_id": 999999,
    }


def test_malformed_requests_get_4xx_on_every_route(stack):
    client = TestClient(stack.client.app, raise_server_exceptions=False)
    h = stack.admin
    ids = _fixtures(client, h)
    failures, seen = [], 0
    for path, ops in client.app.openapi()["paths"].items():
        url = re.sub(r"\{(\w+)\}", lambda m: str(ids.get(m.group(1), 999999)), path)
        for method, op in ops.items():
            if method == "delete":  # (keep the fixtures; deletes take no body)
                continue
            content = op.get("requestBody", {}).get("content", {})
            tries = []
            if "application/json" in content:
                tries = [
                    dict(content=b, headers={**h, "content-type": "application/json"})
                    for b in BODIES
                ]
            elif "multipart/form-data" in content:
                tries = [
                    dict(files={"file": ("f.png", f, "image/png")}, data={"meta": "{"}, headers=h)
                    for f in FILES
                ]
                tries.append(dict(data={"meta": "[1]"}, headers=h))
            elif method == "get":
                tries = [dict(params=q, headers=h) for q in ({"offset": 10**20}, {"limit": -1}, {})]
            for kw in tries:
                r = client.request(method.upper(), url, **kw)
                seen += 1
                if r.status_code >= 500:
                    sent = kw.get("content") or kw.get("files") or kw.get("params")
                    failures.append((method, path, str(sent)[:60], r.status_code, r.text[:100]))
    assert seen > 150
    assert not failures, failures
