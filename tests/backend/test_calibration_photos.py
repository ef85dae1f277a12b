"""A camera from checkerboard photos (the server finds the corners), and the tracker fit's
per-pair residuals, through REST."""

from __future__ import annotations

import numpy as np

from tests.backend.board_photos import BOARD, INTR, blank_png, board_pngs
from workers.labeling.geometry import make_transform, rotvec_to_matrix

API = "/api/v1"


def _form(cols: int = BOARD.cols) -> dict[str, str]:
    return {"board_cols": str(cols), "board_rows": str(BOARD.rows), "square_m": str(BOARD.square_m)}


def test_camera_from_photos_corners_errors_and_refusals(stack):
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "photos"}, headers=h).json()["id"]
    pngs = board_pngs()
    files = [("files", (f"board{k}.png", b, "image/png")) for k, b in enumerate(pngs)]
    r = c.post(
        f"{API}/projects/{pid}/cameras/calibrate/photos",
        headers=h,
        data={**_form(), "name": "bench cam"},
        files=files,
    )
    assert r.status_code == 201, r.text
    cam = r.json()
    assert abs(cam["fx"] - INTR.fx) < 0.03 * INTR.fx and abs(cam["cx"] - INTR.cx) < 10
    assert (cam["width"], cam["height"]) == (INTR.width, INTR.height)
    assert [p["file_name"] for p in cam["photos"]] == [f"board{k}.png" for k in range(len(pngs))]
    for p in cam["photos"]:
        assert np.asarray(p["corners_px"]).shape == (BOARD.cols * BOARD.rows, 2)
        assert 0 <= p["reprojection_rms_px"] < 0.5
    stored = c.get(f"{API}/projects/{pid}/cameras/{cam['camera_id']}", headers=h).json()
    assert stored["name"] == "bench cam" and stored["fx"] == cam["fx"]

    # a photo without a board, and one whose grid does not match: each named, nothing stored
    before = c.get(f"{API}/projects/{pid}/cameras", headers=h).json()["total"]
    bad = [*files[:3], ("files", ("empty table.png", blank_png(), "image/png"))]
    r = c.post(f"{API}/projects/{pid}/cameras/calibrate/photos", headers=h, data=_form(), files=bad)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert [d["loc"] for d in detail] == [["body", "files", 3]]
    assert "empty table.png" in detail[0]["msg"] and "7x5" in detail[0]["msg"]
    r = c.post(
        f"{API}/projects/{pid}/cameras/calibrate/photos", headers=h, data=_form(6), files=files
    )
    assert r.status_code == 422 and len(r.json()["detail"]) == len(files)
    assert c.get(f"{API}/projects/{pid}/cameras", headers=h).json()["total"] == before

    # too few photos, and a missing board size: 422 naming the field
    r = c.post(
        f"{API}/projects/{pid}/cameras/calibrate/photos", headers=h, data=_form(), files=files[:2]
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "files"]
    r = c.post(
        f"{API}/projects/{pid}/cameras/calibrate/photos",
        headers=h,
        data={"board_rows": "5", "square_m": "0.025"},
        files=files,
    )
    assert r.status_code == 422 and "board_cols" in r.json()["detail"][0]["loc"]
    # a grid OpenCV cannot look for (under 3 inner corners a side): 422 naming it, not a 500
    r = c.post(
        f"{API}/projects/{pid}/cameras/calibrate/photos", headers=h, data=_form(2), files=files
    )
    assert r.status_code == 422 and "board_cols" in r.json()["detail"][0]["loc"], r.text


def test_tracker_fit_returns_each_pairs_residual(stack):
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "pairs"}, headers=h).json()["id"]
    rng = np.random.default_rng(4)
    T = make_transform(rotvec_to_matrix([0.1, -0.2, 0.7]), [0.4, -0.1, 0.05])
    P = rng.uniform(-0.3, 0.3, (6, 3))
    Q = P @ T[:3, :3].T + T[:3, 3]
    Q[2] += [0.004, 0, 0]  # one pair 4 mm off
    body = {"tracker_points": P.tolist(), "robot_points": Q.tolist()}
    r = c.post(f"{API}/projects/{pid}/calibration/tracker", headers=h, json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    res = np.asarray(out["residuals"])
    assert res.shape == (6,) and int(np.argmax(res)) == 2
    assert np.isclose(np.sqrt(np.mean(res**2)), out["rms_error"])


def test_setting_the_table_height_keeps_the_tracker_fit(stack):
    """PUT /calibration with the fitted T_robot_tracker sent back and a new table_z keeps the
    fit's figures in info; a changed T_robot_tracker drops them."""
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "table"}, headers=h).json()["id"]
    P = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], float)
    body = {"tracker_points": P.tolist(), "robot_points": (P + [0.5, 0, 0]).tolist()}
    fit = c.post(f"{API}/projects/{pid}/calibration/tracker", headers=h, json=body).json()
    cal = c.get(f"{API}/projects/{pid}/calibration", headers=h).json()
    put = {k: cal[k] for k in ("T_robot_tracker", "T_flange_camera")}
    r = c.put(f"{API}/projects/{pid}/calibration", headers=h, json={**put, "table_z": 0.02})
    assert r.status_code == 200, r.text
    assert r.json()["table_z"] == 0.02
    assert r.json()["info"]["tracker"]["rms_error"] == fit["rms_error"]
    moved = np.asarray(cal["T_robot_tracker"])
    moved[0, 3] += 0.01
    r = c.put(
        f"{API}/projects/{pid}/calibration",
        headers=h,
        json={**put, "T_robot_tracker": moved.tolist(), "table_z": 0.02},
    )
    assert r.status_code == 200 and "tracker" not in r.json()["info"]
