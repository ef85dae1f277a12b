"""Text the databases cannot store is a 422 naming where it is, on SQLite and on PostgreSQL,
and nothing is stored: a NUL (U+0000; PostgreSQL's driver raised on it, a 500 the
schemathesis test found), and an uploaded file's name longer than its column (PostgreSQL
raised, a 500; SQLite stored it whole)."""

from __future__ import annotations

import cv2
import numpy as np

from tests.backend.board_photos import BOARD, board_pngs

API = "/api/v1"


def _projects(stack) -> int:
    return stack.client.get(f"{API}/projects", headers=stack.admin).json()["total"]


def test_a_nul_in_a_json_body_or_a_query_is_a_422_naming_it(stack):
    c, h = stack.client, stack.admin
    before = _projects(stack)
    r = c.post(f"{API}/projects", json={"name": "rope\x00lab"}, headers=h)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "name"]
    assert "NUL" in r.json()["detail"][0]["msg"]
    body = {"name": "ok", "categories": ["cable", "ho\x00se"]}
    r = c.post(f"{API}/projects", json=body, headers=h)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "categories", 1]
    # the escape spelled out as text (a backslash and u0000) is text like any other
    r = c.post(f"{API}/projects", json={"name": "literal \\u0000"}, headers=h)
    assert r.status_code == 201, r.text
    assert r.json()["name"] == "literal \\u0000"
    r = c.get(f"{API}/projects", params={"q": "a\x00"}, headers=h)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "q"]
    assert _projects(stack) == before + 1


def test_a_nul_in_a_form_field_is_refused_before_the_database(stack):
    """A multipart form's text reaches no JSON check: the engine's backstop refuses it, the
    request's transaction rolls back (no camera stored)."""
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "nul form"}, headers=h).json()["id"]
    files = [("files", (f"b{k}.png", b, "image/png")) for k, b in enumerate(board_pngs())]
    form = {
        "board_cols": str(BOARD.cols),
        "board_rows": str(BOARD.rows),
        "square_m": str(BOARD.square_m),
        "name": "wrist\x00cam",
    }
    r = c.post(f"{API}/projects/{pid}/cameras/calibrate/photos", headers=h, data=form, files=files)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "name"], r.text
    assert c.get(f"{API}/projects/{pid}/cameras", headers=h).json()["total"] == 0
    # the same form without the NUL stores the camera
    form["name"] = "wrist cam"
    r = c.post(f"{API}/projects/{pid}/cameras/calibrate/photos", headers=h, data=form, files=files)
    assert r.status_code == 201, r.text


def test_a_file_name_longer_than_its_column_is_a_422(stack):
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "long names"}, headers=h).json()["id"]
    ok, png = cv2.imencode(".png", np.full((20, 30, 3), 200, np.uint8))
    assert ok
    url = f"{API}/projects/{pid}/images"
    r = c.post(url, headers=h, files={"file": ("x" * 700 + ".png", png.tobytes(), "image/png")})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "file_name"]
    assert "at most 500 characters (704 given)" in r.json()["detail"][0]["msg"]
    assert c.get(url, headers=h).json()["total"] == 0
    r = c.post(url, headers=h, files={"file": ("x" * 496 + ".png", png.tobytes(), "image/png")})
    assert r.status_code == 201, r.text  # 500 exactly is the column's
