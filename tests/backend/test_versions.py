"""Row versions (optimistic locking): annotations, instances, masks and the calibration carry a
version; a write with If-Match (or the body's `version`) on another version is a 409 naming the
current one; a write that another committed under is a 409 too, never a lost update."""

from __future__ import annotations

import numpy as np
import pytest

from backend.errors import Conflict, NotFound

API = "/api/v1"


def _png(h: int = 40, w: int = 60) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.zeros((h, w, 3), np.uint8))
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def project(stack) -> dict[str, int]:
    """A project with one image, one 2D annotation and one 3D instance."""
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "versions", "categories": ["cable"]}, headers=h)
    pid = pid.json()["id"]
    image = c.post(
        f"{API}/projects/{pid}/images", headers=h, files={"file": ("a.png", _png(), "image/png")}
    )
    assert image.status_code == 201, image.text
    iid = image.json()["id"]
    return {"pid": pid, "iid": iid}


def _new_annotation(stack, project) -> str:
    pid, iid = project["pid"], project["iid"]
    r = stack.client.post(
        f"{API}/projects/{pid}/images/{iid}/annotations",
        headers=stack.admin,
        json={"category": "cable", "width_px": 3.0, "points": [[2, 2], [30, 20]]},
    )
    assert r.status_code == 201, r.text
    assert r.json()["version"] == 1
    return f"{API}/projects/{pid}/annotations/{r.json()['id']}"


def _new_instance(stack, project) -> str:
    pid = project["pid"]
    r = stack.client.post(
        f"{API}/projects/{pid}/instances",
        headers=stack.admin,
        json={"category": "cable", "diameter": 0.01, "points": [[0, 0, 0], [0.1, 0, 0]]},
    )
    assert r.status_code == 201, r.text
    assert r.json()["version"] == 1
    return f"{API}/projects/{pid}/instances/{r.json()['id']}"


def _change(kind: str, i: int) -> dict[str, float]:
    """A change that differs from the i-th before it (an unchanged row keeps its version)."""
    return {"width_px": 4.0 + i} if kind == "annotation" else {"diameter": 0.01 + i / 1000}


@pytest.mark.parametrize("kind", ["annotation", "instance"])
def test_patch_with_if_match_applies_only_on_its_version(stack, project, kind):
    c, h = stack.client, stack.admin
    url = (_new_annotation if kind == "annotation" else _new_instance)(stack, project)
    got = c.get(url, headers=h)
    assert got.json()["version"] == 1 and got.headers["etag"] == '"1"'
    # without If-Match the write applies (old clients keep working) and bumps the version
    r = c.patch(url, headers=h, json=_change(kind, 1))
    assert r.status_code == 200, r.text
    assert r.json()["version"] == 2 and r.headers["etag"] == '"2"'
    # a stale If-Match: 409 naming the current version; the row is unchanged
    stale = c.patch(url, headers={**h, "If-Match": '"1"'}, json={**_change(kind, 2)})
    assert stale.status_code == 409, stale.text
    assert "version 2" in stale.json()["detail"] and "not 1" in stale.json()["detail"]
    assert c.get(url, headers=h).json()["version"] == 2
    # the current one (bare, quoted or weak): applies
    for tag, after in (("2", 3), ('"3"', 4), ('W/"4"', 5)):
        r = c.patch(url, headers={**h, "If-Match": tag}, json=_change(kind, 10 + after))
        assert r.status_code == 200, (tag, r.text)
        assert r.json()["version"] == after and r.headers["etag"] == f'"{after}"'
    # `*`: any version
    r = c.patch(url, headers={**h, "If-Match": "*"}, json=_change(kind, 4))
    assert r.json()["version"] == 6
    # the version in the body does the same as If-Match
    stale = c.patch(url, headers=h, json={**_change(kind, 5), "version": 5})
    assert stale.status_code == 409 and "version 6" in stale.json()["detail"]
    ok = c.patch(url, headers=h, json={**_change(kind, 6), "version": 6})
    assert ok.status_code == 200 and ok.json()["version"] == 7
    # the version is not a field a client sets: it only names what the change was made on
    assert c.get(url, headers=h).json()["version"] == 7


@pytest.mark.parametrize("kind", ["annotation", "instance"])
def test_bad_if_match_is_a_422_naming_it(stack, project, kind):
    c, h = stack.client, stack.admin
    url = (_new_annotation if kind == "annotation" else _new_instance)(stack, project)
    for tag in ("abc", "0", "-1", '"1.5"', str(2**63)):
        r = c.patch(url, headers={**h, "If-Match": tag}, json=_change(kind, 7))
        assert r.status_code == 422, (tag, r.text)
        assert r.json()["detail"][0]["loc"] == ["header", "if-match"]
    # header and body disagree
    r = c.patch(url, headers={**h, "If-Match": "1"}, json={**_change(kind, 8), "version": 2})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "version"]
    for bad in (0, -3, 2**63, "x"):
        r = c.patch(url, headers=h, json={**_change(kind, 9), "version": bad})
        assert r.status_code == 422, (bad, r.text)
    assert c.get(url, headers=h).json()["version"] == 1  # nothing applied


def test_calibration_version_is_the_projects(stack, project):
    c, h = stack.client, stack.admin
    url = f"{API}/projects/{project['pid']}/calibration"
    got = c.get(url, headers=h)
    v = got.json()["version"]
    assert got.headers["etag"] == f'"{v}"'
    put = c.put(url, headers={**h, "If-Match": str(v)}, json={"table_z": 0.01})
    assert put.status_code == 200, put.text
    assert put.json()["version"] == v + 1 and put.headers["etag"] == f'"{v + 1}"'
    stale = c.put(url, headers={**h, "If-Match": str(v)}, json={"table_z": 0.02})
    assert stale.status_code == 409 and f"version {v + 1}" in stale.json()["detail"]
    assert c.get(url, headers=h).json()["table_z"] == pytest.approx(0.01)
    body = c.put(url, headers=h, json={"table_z": 0.03, "version": v + 1})
    assert body.status_code == 200 and body.json()["version"] == v + 2
    # the tracker fit changes the project row: it bumps the version too
    pts = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    r = c.post(f"{url}/tracker", headers=h, json={"tracker_points": pts, "robot_points": pts})
    assert r.status_code == 200, r.text
    assert c.get(url, headers=h).json()["version"] == v + 3


def test_person_mask_is_edited_in_place_under_its_version(stack, project):
    c, h = stack.client, stack.admin
    pid, iid = project["pid"], project["iid"]
    aid = int(_new_annotation(stack, project).rsplit("/", 1)[1])
    url = f"{API}/projects/{pid}/images/{iid}/masks"
    square = [[5, 5], [20, 5], [20, 20], [5, 20]]
    edit = {"source": "annotation", "source_id": aid, "polygon": square}
    # If-Match on a DLO with no person's mask yet: nothing to match
    none_yet = c.post(url, headers={**h, "If-Match": "1"}, json=edit)
    assert none_yet.status_code == 409 and "no person's mask" in none_yet.json()["detail"]
    first = c.post(url, headers=h, json=edit)
    assert first.status_code == 201, first.text
    mid = first.json()["id"]
    assert first.json()["version"] == 1 and first.headers["etag"] == '"1"'
    bigger = {**edit, "polygon": [[5, 5], [30, 5], [30, 30], [5, 30]]}
    again = c.post(url, headers={**h, "If-Match": "1"}, json=bigger)
    assert again.status_code == 201, again.text
    assert again.json()["id"] == mid and again.json()["version"] == 2
    assert again.json()["area"] > first.json()["area"]
    stale = c.post(url, headers={**h, "If-Match": "1"}, json=edit)
    assert stale.status_code == 409 and "version 2" in stale.json()["detail"]
    human = [m for m in c.get(url, headers=h).json() if m["annotation_id"] == aid]
    assert [(m["id"], m["version"], m["origin"]) for m in human] == [(mid, 2, "human")]
    # PATCH redraws it
    patch_url = f"{API}/projects/{pid}/masks/{mid}"
    stale = c.patch(patch_url, headers={**h, "If-Match": "1"}, json={"polygon": square})
    assert stale.status_code == 409 and "version 2" in stale.json()["detail"]
    ok = c.patch(patch_url, headers={**h, "If-Match": "2"}, json={"polygon": square})
    assert ok.status_code == 200, ok.text
    assert ok.json()["version"] == 3 and ok.json()["area"] == first.json()["area"]
    bad = c.patch(patch_url, headers=h, json={"polygon": [[1, 1]]})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "polygon"]


def test_machine_mask_is_not_patched_in_place(stack, project):
    from backend.orm import Mask

    pid, iid = project["pid"], project["iid"]
    aid = int(_new_annotation(stack, project).rsplit("/", 1)[1])
    with stack.runtime.session_factory() as s:
        row = Mask(
            project_id=pid,
            image_id=iid,
            source="annotation",
            annotation_id=aid,
            category="cable",
            origin="machine",
            rle={"size": [40, 60], "counts": "0"},
            area=0,
            bbox=[0, 0, 0, 0],
            correction="none",
        )
        s.add(row)
        s.commit()
        mid = row.id
    r = stack.client.patch(
        f"{API}/projects/{pid}/masks/{mid}",
        headers=stack.admin,
        json={"polygon": [[5, 5], [20, 5], [20, 20]]},
    )
    assert r.status_code == 409 and "machine's" in r.json()["detail"]


def test_write_under_a_concurrent_commit_is_a_409_not_a_lost_update(stack, project):
    """Two sessions read version 1; the second to commit gets 409 naming the winner's version
    (even without If-Match: its change was computed from a row that no longer exists)."""
    from backend.orm import Annotation
    from backend.services.common import update_row

    aid = int(_new_annotation(stack, project).rsplit("/", 1)[1])
    factory = stack.runtime.session_factory
    with factory() as a, factory() as b:
        row_a, row_b = a.get(Annotation, aid), b.get(Annotation, aid)
        assert row_a.version == row_b.version == 1
        update_row(b, row_b, {"width_px": 7.0})
        with pytest.raises(Conflict, match="now version 2"):
            update_row(a, row_a, {"width_px": 9.0})
    with factory() as s:
        final = s.get(Annotation, aid)
        assert (final.version, final.width_px) == (2, 7.0)


def test_delete_of_a_changed_row_deletes_it_and_of_a_deleted_row_is_a_404(stack, project):
    from backend.orm import Annotation
    from backend.services.common import delete_row, update_row

    factory = stack.runtime.session_factory
    changed = int(_new_annotation(stack, project).rsplit("/", 1)[1])
    gone = int(_new_annotation(stack, project).rsplit("/", 1)[1])
    with factory() as a, factory() as b:
        row_a = a.get(Annotation, changed)
        update_row(b, b.get(Annotation, changed), {"width_px": 8.0})
        delete_row(a, row_a)  # a delete names no version: it applies
        row_a = a.get(Annotation, gone)
        delete_row(b, b.get(Annotation, gone))
        with pytest.raises(NotFound, match="deleted by another request"):
            delete_row(a, row_a)
    with factory() as s:
        assert s.get(Annotation, changed) is None and s.get(Annotation, gone) is None
