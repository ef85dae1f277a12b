"""Hostile inputs of issue 36, one test each: every one gets its 4xx with a detail that names
the part at fault (never a 5xx), on SQLite and on PostgreSQL."""

from __future__ import annotations

import io
import json
import tracemalloc
import zipfile
from typing import Any

import cv2
import numpy as np
import pytest
from sqlalchemy import select

API = "/api/v1"
EYE = np.eye(4).tolist()


def _png(h: int = 20, w: int = 30, value: int = 200) -> bytes:
    ok, buf = cv2.imencode(".png", np.full((h, w, 3), value, np.uint8))
    assert ok
    return buf.tobytes()


def _locs(response: Any) -> list[list[Any]]:
    """The `loc` of every error of a 422 in FastAPI's list form."""
    detail = response.json()["detail"]
    assert isinstance(detail, list), detail
    return [e["loc"] for e in detail]


@pytest.fixture(scope="module")
def world(stack) -> dict[str, Any]:
    """A project with a camera, one posed image, a 3D instance and a 2D annotation."""
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "hostile", "categories": ["cable"]}, headers=h)
    assert pid.status_code == 201, pid.text
    pid = pid.json()["id"]
    cam = c.post(
        f"{API}/projects/{pid}/cameras",
        headers=h,
        json={"width": 30, "height": 20, "fx": 50, "fy": 50, "cx": 15, "cy": 10},
    )
    assert cam.status_code == 201, cam.text
    image = c.post(
        f"{API}/projects/{pid}/images",
        headers=h,
        files={"file": ("a.png", _png(), "image/png")},
        data={"meta": json.dumps({"camera_id": cam.json()["id"], "T_robot_flange": EYE})},
    )
    assert image.status_code == 201, image.text
    inst = c.post(
        f"{API}/projects/{pid}/instances",
        headers=h,
        json={"category": "cable", "diameter": 0.005, "points": [[0, 0, 0], [0.1, 0, 0]]},
    )
    assert inst.status_code == 201, inst.text
    ann = c.post(
        f"{API}/projects/{pid}/images/{image.json()['id']}/annotations",
        headers=h,
        json={"category": "cable", "width_px": 3, "points": [[2, 2], [25, 15]]},
    )
    assert ann.status_code == 201, ann.text
    return {
        "pid": pid,
        "camera": cam.json()["id"],
        "image": image.json()["id"],
        "instance": inst.json()["id"],
        "annotation": ann.json()["id"],
    }


def test_path_id_beyond_64_bits_is_422_naming_it(stack, world):
    c, h = stack.client, stack.admin
    r = c.get(f"{API}/projects/5226778585444417816328086224896", headers=h)
    assert r.status_code == 422, r.text
    assert ["path", "project_id"] in _locs(r)
    r = c.get(f"{API}/projects/{world['pid']}/images/{2**63}", headers=h)
    assert r.status_code == 422, r.text
    assert ["path", "image_id"] in _locs(r)
    for bad in ("0", "-1"):
        r = c.get(f"{API}/jobs/{bad}", headers=h)
        assert r.status_code == 422, r.text
        assert ["path", "job_id"] in _locs(r)
    # the largest id a database holds is a plain 404 (on PostgreSQL's 32-bit columns too)
    r = c.get(f"{API}/projects/{2**63 - 1}", headers=h)
    assert r.status_code == 404, r.text
    assert str(2**63 - 1) in r.json()["detail"]
    r = c.delete(f"{API}/projects/{world['pid']}/instances/{2**40}", headers=h)
    assert r.status_code == 404, r.text


def test_patch_instance_with_null_points_is_422(stack, world):
    c, h = stack.client, stack.admin
    url = f"{API}/projects/{world['pid']}/instances/{world['instance']}"
    r = c.patch(url, json={"points": None}, headers=h)
    assert r.status_code == 422, r.text
    assert ["body", "points"] in _locs(r)
    r = c.patch(url, json={"category": None, "diameter": None}, headers=h)
    assert r.status_code == 422, r.text
    assert {("body", "category"), ("body", "diameter")} <= {tuple(x) for x in _locs(r)}
    # left out, a field keeps its value
    r = c.patch(url, json={"diameter": 0.006}, headers=h)
    assert r.status_code == 200, r.text
    assert r.json()["points"] == [[0, 0, 0], [0.1, 0, 0]]


def test_planning_session_with_empty_target_is_422(stack):
    r = stack.client.post(
        f"{API}/planning/sessions",
        json={"length": 0.3, "mass": 0.05, "kd": 5, "kb": 0.5, "target": []},
        headers=stack.admin,
    )
    assert r.status_code == 422, r.text
    assert any(loc[:2] == ["body", "target"] for loc in _locs(r)), r.text


def test_dataset_with_90_bit_seed_is_422(stack):
    r = stack.client.post(
        f"{API}/datasets", json={"n": 100, "shard_size": 100, "seed": 2**90}, headers=stack.admin
    )
    assert r.status_code == 422, r.text
    assert ["body", "seed"] in _locs(r)
    # the largest seed is stored as it is (a 64-bit column, on PostgreSQL too)
    r = stack.client.post(
        f"{API}/datasets",
        json={"n": 100, "shard_size": 100, "seed": 2**63 - 1},
        headers=stack.admin,
    )
    assert r.status_code == 202, r.text
    assert r.json()["seed"] == 2**63 - 1
    # best-action passes its seed on only (to torch): any 0 .. 2^63-1; beyond it, 422
    shape = [[0.3 + 0.3 * k / 15, 0.0] for k in range(16)]
    r = stack.client.post(
        f"{API}/planning/best-action",
        json={
            "shape": shape,
            "target": shape,
            "params": {"kd": 5, "kb": 0.5, "length": 0.3, "mass": 0.05},
            "seed": 2**63,
        },
        headers=stack.admin,
    )
    assert r.status_code == 422, r.text
    assert ["body", "seed"] in _locs(r)


def _zip_with_bad_crc(camera_id: int) -> bytes:
    """A recording zip whose image entry's bytes were changed after its CRC was written."""
    png = _png(value=90)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr(
            "poses.json",
            json.dumps(
                {"camera_id": camera_id, "images": [{"file": "a.png", "T_robot_flange": EYE}]}
            ),
        )
        zf.writestr("a.png", png)
    data = bytearray(buf.getvalue())
    at = data.find(png) + len(png) // 2
    data[at] ^= 0xFF
    return bytes(data)


def test_zip_entry_with_bad_crc_is_422_naming_the_entry(stack, world):
    data = _zip_with_bad_crc(world["camera"])
    with pytest.raises(zipfile.BadZipFile):  # (the archive is what the test means it to be)
        zipfile.ZipFile(io.BytesIO(data)).read("a.png")
    r = stack.client.post(
        f"{API}/projects/{world['pid']}/images/import",
        files={"file": ("rec.zip", data, "application/zip")},
        headers=stack.admin,
    )
    assert r.status_code == 422, r.text
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "poses", "json", "images", "0", "file"], err
    assert "'a.png'" in err["msg"] and "CRC" in err["msg"], err


def test_missing_stored_file_is_410_naming_the_image(stack, world):
    from backend.orm import Image

    c, h, pid = stack.client, stack.admin, world["pid"]
    r = c.post(
        f"{API}/projects/{pid}/images",
        headers=h,
        files={"file": ("gone.png", _png(value=17), "image/png")},
    )
    assert r.status_code == 201, r.text
    image_id = r.json()["id"]
    with stack.runtime.session_factory() as s:
        key = s.execute(select(Image.storage_key).where(Image.id == image_id)).scalar_one()
    (stack.settings.images_dir / key).unlink()
    for method, url, kw in (
        ("GET", f"{API}/projects/{pid}/images/{image_id}/file", {}),
        ("GET", f"{API}/projects/{pid}/export/zip", {}),
        (
            "POST",
            f"{API}/projects/{pid}/images/{image_id}/correct",
            {"json": {"points": [[2, 2], [25, 15]], "width_px": 3}},
        ),
    ):
        r = c.request(method, url, headers=h, **kw)
        assert r.status_code == 410, (url, r.status_code, r.text)
        assert f"image {image_id}" in r.json()["detail"] and "gone.png" in r.json()["detail"]
    assert c.delete(f"{API}/projects/{pid}/images/{image_id}", headers=h).status_code == 204


def test_rle_with_a_bare_number_as_size_is_422(stack, world):
    r = stack.client.post(
        f"{API}/projects/{world['pid']}/images/{world['image']}/masks",
        json={"source": "instance", "source_id": world["instance"], "rle": {"size": 5}},
        headers=stack.admin,
    )
    assert r.status_code == 422, r.text
    assert ["body", "rle", "size"] in _locs(r)
    # a well-formed RLE of another size: 422 naming rle.size, before anything is decoded
    r = stack.client.post(
        f"{API}/projects/{world['pid']}/images/{world['image']}/masks",
        json={
            "source": "instance",
            "source_id": world["instance"],
            "rle": {"size": [20000, 20000], "counts": [0, 400_000_000]},
        },
        headers=stack.admin,
    )
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "rle", "size"]
    # uncompressed runs that do not cover the image: 422, not a mask padded out
    r = stack.client.post(
        f"{API}/projects/{world['pid']}/images/{world['image']}/masks",
        json={
            "source": "instance",
            "source_id": world["instance"],
            "rle": {"size": [20, 30], "counts": [1]},
        },
        headers=stack.admin,
    )
    assert r.status_code == 422, r.text
    assert "counts" in r.json()["detail"][0]["msg"], r.text


def test_ground_truth_rle_of_100000_squared_is_refused_before_decoding(stack, world):
    coco = {
        "images": [{"id": 1, "file_name": "a.png", "width": 30, "height": 20}],
        "categories": [{"id": 1, "name": "cable"}],
        "annotations": [
            {
                "id": 1,
                "image_id": 1,
                "category_id": 1,
                # uncompressed: 10^10 pixels, all background, were it decoded (10 GB)
                "segmentation": {"size": [100000, 100000], "counts": [10**10]},
            }
        ],
    }
    tracemalloc.start()
    try:
        r = stack.client.put(
            f"{API}/projects/{world['pid']}/ground-truth",
            files={"file": ("gt.json", json.dumps(coco).encode(), "application/json")},
            headers=stack.admin,
        )
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert r.status_code == 422, r.text
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "annotations", "0", "segmentation", "size"], err
    assert "[20, 30]" in err["msg"], err
    assert peak < 200 * 1024 * 1024, f"{peak / 2**20:.0f} MiB allocated: it was decoded"
    # runs that do not add up to the image, a polygon pycocotools would rasterise forever
    for seg, loc in (
        ({"size": [20, 30], "counts": [1]}, ["segmentation", "counts"]),
        ([[1e308, 1e308, -1e308, 2.0, 3.0, 4.0]], ["segmentation", "0"]),
    ):
        coco["annotations"][0]["segmentation"] = seg
        r = stack.client.put(
            f"{API}/projects/{world['pid']}/ground-truth",
            files={"file": ("gt.json", json.dumps(coco).encode(), "application/json")},
            headers=stack.admin,
        )
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["loc"] == ["body", "annotations", "0", *loc], r.text
    # the same with the image's size imports
    coco["annotations"][0]["segmentation"] = {"size": [20, 30], "counts": [100, 500]}
    r = stack.client.put(
        f"{API}/projects/{world['pid']}/ground-truth",
        files={"file": ("gt.json", json.dumps(coco).encode(), "application/json")},
        headers=stack.admin,
    )
    assert r.status_code == 200, r.text
    assert r.json() == {"images": 1, "annotations": 1}


def test_strings_longer_than_their_column_are_422(stack, world):
    c, h, pid = stack.client, stack.admin, world["pid"]
    long = "x" * 201
    for url, body, loc in (
        (f"{API}/projects", {"name": long}, ["body", "name"]),
        (f"{API}/projects", {"name": "p", "categories": [long]}, ["body", "categories", 0]),
        (f"{API}/users", {"name": long, "role": "viewer"}, ["body", "name"]),
        (
            f"{API}/projects/{pid}/cameras",
            {"width": 30, "height": 20, "fx": 5, "fy": 5, "cx": 1, "cy": 1, "name": long},
            ["body", "name"],
        ),
        (
            f"{API}/projects/{pid}/instances",
            {"category": long, "diameter": 0.01, "points": [[0, 0, 0], [1, 0, 0]]},
            ["body", "category"],
        ),
        (
            f"{API}/planning/sessions",
            {"name": long, "length": 0.3, "mass": 0.05, "kd": 5, "kb": 0.5},
            ["body", "name"],
        ),
    ):
        r = c.post(url, json=body, headers=h)
        assert r.status_code == 422, (url, r.status_code, r.text)
        assert loc in _locs(r), (url, r.text)
    # at the column's length it fits (on PostgreSQL's varchar(200) too)
    r = c.post(f"{API}/projects", json={"name": "y" * 200}, headers=h)
    assert r.status_code == 201, r.text


def test_points_list_over_the_cap_is_422(stack, world):
    from backend.schemas_labeling import MAX_POINTS

    points = [[2 + (k % 20), 2 + (k % 15)] for k in range(MAX_POINTS + 1)]
    r = stack.client.post(
        f"{API}/projects/{world['pid']}/images/{world['image']}/annotations",
        json={"category": "cable", "width_px": 3, "points": points},
        headers=stack.admin,
    )
    assert r.status_code == 422, r.text
    assert ["body", "points"] in _locs(r)
    schema = stack.client.get("/openapi.json").json()["components"]["schemas"]
    assert schema["AnnotationCreate"]["properties"]["points"]["maxItems"] == MAX_POINTS


def test_json_body_over_the_json_limit_is_413_naming_it(stack, world):
    limit = stack.settings.max_json_bytes
    assert limit < stack.settings.max_upload_bytes
    body = b'{"name": "' + b"x" * limit + b'"}'
    r = stack.client.post(
        f"{API}/projects", content=body, headers={**stack.admin, "content-type": "application/json"}
    )
    assert r.status_code == 413, r.text
    assert str(limit) in r.json()["detail"] and "JSON" in r.json()["detail"]
    # an upload of the same size is past that limit's reach: judged as the image it is not
    r = stack.client.post(
        f"{API}/projects/{world['pid']}/images",
        files={"file": ("big.png", b"x" * (limit + 1), "image/png")},
        headers=stack.admin,
    )
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "file"]


def test_truncated_image_is_422_naming_the_file(stack, world):
    ok, jpg = cv2.imencode(".jpg", (np.random.default_rng(1).random((60, 80, 3)) * 255))
    assert ok
    for name, data in (("cut.png", _png(value=33)[:-40]), ("cut.jpg", jpg.tobytes()[:-200])):
        r = stack.client.post(
            f"{API}/projects/{world['pid']}/images",
            files={"file": (name, data, "image/png")},
            headers=stack.admin,
        )
        assert r.status_code == 422, (name, r.text)
        err = r.json()["detail"][0]
        assert err["loc"] == ["body", "file"] and "decode" in err["msg"], err


def test_implausible_intrinsics_are_422(stack, world):
    c, h, pid = stack.client, stack.admin, world["pid"]
    good = {"width": 30, "height": 20, "fx": 50, "fy": 50, "cx": 15, "cy": 10}
    for change, part in (
        ({"fx": 0}, "fx"),
        ({"fy": -5}, "fy"),
        ({"width": 0}, "width"),
        ({"height": 20001}, "height"),
        ({"cx": 100}, "cx"),
        ({"dist": [0, 0, 0]}, "dist"),
    ):
        r = c.post(f"{API}/projects/{pid}/cameras", json={**good, **change}, headers=h)
        assert r.status_code == 422, (change, r.text)
        assert part in json.dumps(r.json()["detail"]), (change, r.text)
    # a PATCH that moves the size away from the centre is judged on the merged values
    r = c.patch(f"{API}/projects/{pid}/cameras/{world['camera']}", json={"cx": 50}, headers=h)
    assert r.status_code == 422, r.text
    assert "cx" in json.dumps(r.json()["detail"])


def test_deeply_nested_json_is_4xx(stack, world):
    body = b"[" * 100_000 + b"]" * 100_000
    r = stack.client.post(
        f"{API}/projects", content=body, headers={**stack.admin, "content-type": "application/json"}
    )
    assert 400 <= r.status_code < 500, r.text
    r = stack.client.put(
        f"{API}/projects/{world['pid']}/ground-truth",
        files={"file": ("gt.json", body, "application/json")},
        headers=stack.admin,
    )
    assert 400 <= r.status_code < 500, r.text
    r = stack.client.post(
        f"{API}/projects/{world['pid']}/images",
        files={"file": ("a.png", _png(), "image/png")},
        data={"meta": "[" * 100_000},
        headers=stack.admin,
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "meta"], r.text
