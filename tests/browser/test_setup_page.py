"""The project set-up page (issue 33) in system Chromium against a live API, signed in with a
password: a camera from checkerboard photos the test renders (a photo without a board refused
by name first), edited by hand; the tracker calibration fitted from pasted pairs (each pair's
residual shown) and the table height set; a trajectory planned, downloaded, saved and shown in
3D; a recording zip imported with its progress bar (a refused one listing what was wrong); pen
points uploaded as CSV, one instance edited and one deleted. No console errors but the refusals'."""

from __future__ import annotations

import io
import json
import shutil
import uuid
import zipfile
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from tests.backend.board_photos import BOARD, INTR, blank_png, board_pngs
from workers.labeling.geometry import make_transform, rotvec_to_matrix

pytestmark = [pytest.mark.browser]

SCREENSHOTS = Path(__file__).resolve().parents[2] / "var" / "screenshots"
PASSWORD = "set up the bench"


def _api(server: Any, method: str, path: str, token: str | None = None, **kw: Any) -> Any:
    headers = {"Authorization": f"Bearer {token}"} if token else server.admin
    r = httpx.request(method, f"{server.url}/api/v1{path}", headers=headers, timeout=30, **kw)
    assert r.status_code < 400, r.text
    return r.json() if r.content else None


def _shot(page: Any, tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(path), full_page=True)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, SCREENSHOTS / name)


def _has(page: Any, selector: str, text: str) -> None:
    """Wait until the element's text contains `text`."""
    js = "([s, t]) => (document.querySelector(s)?.textContent || '').includes(t)"
    page.wait_for_function(js, arg=[selector, text])


def _shot_of(page: Any, selector: str, tmp_path: Path, name: str) -> None:
    """A screenshot of one element (a step's card)."""
    path = tmp_path / name
    page.locator(selector).screenshot(path=str(path))
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, SCREENSHOTS / name)


def _files(pngs: list[tuple[str, bytes]]) -> list[dict[str, Any]]:
    return [{"name": n, "mimeType": "image/png", "buffer": b} for n, b in pngs]


def _zip(camera_id: int, names: list[str], present: list[str]) -> bytes:
    """A recording: poses.json naming `names` (flange poses on a small arc), the `present` ones
    in the archive as 640 x 480 photos."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        images = []
        for k, name in enumerate(names):
            T = make_transform(rotvec_to_matrix([0, 0, 0.2 * k]), [0.4, 0.05 * k, 0.5])
            images.append({"file": name, "T_robot_flange": T.tolist()})
        z.writestr("poses.json", json.dumps({"camera_id": camera_id, "images": images}))
        for k, name in enumerate(present):
            img = np.full((INTR.height, INTR.width, 3), 200, np.uint8)
            cv2.line(img, (50, 60 + 40 * k), (590, 300), (30, 30, 160), 9)
            z.writestr(name, cv2.imencode(".png", img)[1].tobytes())
    return buf.getvalue()


def _sign_in(page: Any, server: Any) -> tuple[str, int]:
    """A new annotator with a password and a project of theirs, signed in through the form ->
    (their token, the project's id)."""
    name = f"setup-{uuid.uuid4().hex[:6]}"
    user = _api(
        server, "POST", "/users", json={"name": name, "role": "annotator", "password": PASSWORD}
    )
    pid = _api(
        server,
        "POST",
        "/projects",
        user["token"],
        json={"name": "bench", "categories": ["cable", "rope"]},
    )["id"]
    page.goto(server.url + "/#/")
    page.fill("#login-name", name)
    page.fill("#login-password", PASSWORD)
    page.click("#password-login-btn")
    page.wait_for_selector("[data-page='projects']")
    return user["token"], pid


def _camera_from_photos(page: Any) -> int:
    """A photo without a board is refused by name (nothing stored); the five board photos give
    a camera near the intrinsics they were rendered with, each photo drawn with its corners."""
    page.fill("#board-cols", str(BOARD.cols))
    page.fill("#board-rows", str(BOARD.rows))
    page.fill("#board-square", str(BOARD.square_m * 1000))
    pngs = [(f"board{k}.png", b) for k, b in enumerate(board_pngs())]
    page.set_input_files(
        "#board-files", files=_files([*pngs[:3], ("empty table.png", blank_png())])
    )
    page.click("#board-run")
    page.wait_for_selector("#board-refused:not([hidden])")
    refused = page.inner_text("#board-refused")
    assert "files.3: empty table.png: no checkerboard of 7x5 inner corners found" in refused
    assert "1 photo refused" in page.inner_text("#board-status")
    assert "422" in page.inner_text("#banner-text") and "Nothing was saved" in page.inner_text(
        "#banner-text"
    )
    assert page.locator("#camera-rows tr").count() == 0

    page.set_input_files("#board-files", files=_files(pngs))
    page.click("#board-run")
    page.wait_for_selector("#board-result:not([hidden]) #board-photo-4")
    assert page.is_hidden("#banner")
    assert page.get_attribute("#board-box", "data-progress") == "100"
    cam_id = int(page.get_attribute("#board-result", "data-camera-id"))
    figures = page.locator("#board-result figure.board-photo")
    assert figures.count() == len(pngs)
    for k in range(len(pngs)):
        fig = figures.nth(k)
        assert fig.get_attribute("data-file") == f"board{k}.png"
        assert fig.locator("canvas").get_attribute("data-corners") == str(BOARD.cols * BOARD.rows)
        assert float(fig.locator(".reproj").inner_text().split()[0]) < 0.5
    row = page.locator(f"#camera-rows tr[data-id='{cam_id}']")
    cells = row.locator("td")
    assert cells.nth(2).inner_text() == "640 × 480"
    assert abs(float(cells.nth(3).inner_text()) - INTR.fx) < 0.03 * INTR.fx

    # edited by hand: the name changes, the intrinsics stay
    row.get_by_role("button", name="Edit").click()
    assert page.input_value("#cam-width") == "640"
    page.fill("#cam-name", "bench camera")
    page.click("#cam-save")
    _has(page, f"#camera-rows tr[data-id='{cam_id}'] td:nth-child(2)", "bench camera")
    assert "1 camera: bench camera" in page.inner_text("#cameras-produced")
    return cam_id


def _tracker_and_table(page: Any) -> None:
    """Six pairs pasted as CSV (one of them 3 mm off): the RMS and each residual, the off one
    marked; then the table height, which keeps the fit."""
    T = make_transform(rotvec_to_matrix([0.05, -0.1, 0.6]), [0.45, -0.12, 0.03])
    P = np.random.default_rng(3).uniform(-0.3, 0.3, (6, 3))
    Q = P @ T[:3, :3].T + T[:3, 3]
    Q[4, 2] += 0.003
    csv = "tx,ty,tz,rx,ry,rz\n" + "\n".join(
        ",".join(f"{v:.6f}" for v in [*p, *q]) for p, q in zip(P, Q, strict=True)
    )
    page.fill("#tracker-csv", csv)
    page.click("#tracker-fit")
    page.wait_for_selector("#tracker-residuals")
    rows = page.locator("#tracker-residuals tbody tr")
    assert rows.count() == 6
    assert page.get_attribute("#tracker-residuals tr.worst", "data-pair") == "5"
    res = [float(rows.nth(k).locator("td.residual").inner_text()) for k in range(6)]
    rms = float(page.inner_text("#tracker-rms").split()[0])
    assert rms == pytest.approx(float(np.sqrt(np.mean(np.square(res)))), abs=0.01)
    assert 0.5 < rms < 3
    page.wait_for_function(
        "document.querySelector('#calibration-produced').textContent.includes('6 pairs')"
    )

    # hand-eye from board poses: flange poses rotating about two axes, the board seen through
    # a known flange-to-camera transform
    X = make_transform(rotvec_to_matrix([0.02, -0.03, 1.5]), [0.01, -0.04, 0.06])
    board = make_transform(rotvec_to_matrix([0, 0, 0.3]), [0.6, 0.05, 0.0])
    flanges = [
        make_transform(rotvec_to_matrix(r), t)
        for r, t in [
            ([3.0, 0.1, 0.0], [0.5, 0.0, 0.45]),
            ([2.8, -0.3, 0.2], [0.55, 0.08, 0.42]),
            ([3.1, 0.35, -0.3], [0.45, -0.06, 0.47]),
            ([2.9, 0.0, 0.5], [0.6, 0.02, 0.4]),
        ]
    ]
    seen = [np.linalg.inv(F @ X) @ board for F in flanges]
    poses = {
        "T_robot_flange": [F.tolist() for F in flanges],
        "T_camera_board": [B.tolist() for B in seen],
    }
    page.fill("#handeye-json", json.dumps(poses))
    page.click("#handeye-fit")
    page.wait_for_selector("#handeye-result:not([hidden])")
    assert float(page.inner_text("#handeye-rotation").rstrip("°")) < 0.01
    _has(page, "#calibration-produced", "T_flange_camera from 4 views")

    page.fill("#table-z", "0.015")
    page.click("#table-save")
    page.wait_for_function(
        "document.querySelector('#table-status').textContent.startsWith('Saved')"
    )
    page.wait_for_function(
        "document.querySelector('#calibration-produced').textContent.includes('0.0150 m')"
    )
    assert "6 pairs" in page.inner_text("#calibration-produced")
    assert "4 views" in page.inner_text("#calibration-produced")


def _trajectory(page: Any, server: Any, pid: int, token: str) -> None:
    """Six poses planned: the table, the JSON download, saved as the project's, and the 3D
    view opened on the project with a ticket."""
    page.fill("#traj-count", "6")
    page.click("#traj-plan")
    page.wait_for_selector("#traj-table[data-count='6']")
    assert page.locator("#traj-rows tr").count() == 6
    with page.expect_download() as dl:
        page.click("#traj-download")
    planned = json.loads(Path(dl.value.path()).read_text())
    assert len(planned["poses"]) == 6 and planned["request"]["count"] == 6
    first = planned["poses"][0]["T_robot_camera"]
    assert page.locator("#traj-rows tr").first.locator("td").nth(1).inner_text() == (
        "(" + ", ".join(f"{first[i][3]:.3f}" for i in range(3)) + ")"
    )
    page.click("#traj-save")
    page.wait_for_function(
        "document.querySelector('#trajectory-produced').textContent.includes('6 poses')"
    )
    assert len(_api(server, "GET", f"/projects/{pid}/trajectory", token)["poses"]) == 6
    with page.context.expect_page() as tab, page.expect_response("**/viewer/tickets") as r:
        page.click("#traj-3d")
    assert r.value.status == 201 and r.value.request.post_data_json == {"project_id": pid}
    tab.value.close()


def _import(page: Any, server: Any, pid: int, token: str, cam_id: int, tmp_path: Path) -> None:
    """A zip whose poses.json names two photos it lacks is refused with both listed; the whole
    one goes in with its bar at 100 % (into a recording where the server has them)."""
    bad = _zip(cam_id, ["a.png", "missing.png", "gone.png"], ["a.png"])
    page.set_input_files(
        "#import-file", files=[{"name": "bad.zip", "mimeType": "application/zip", "buffer": bad}]
    )
    page.click("#import-run")
    page.wait_for_selector("#import-errors:not([hidden])")
    errors = page.inner_text("#import-errors")
    assert "poses.json.images.1.file: 'missing.png' is not in the archive" in errors
    assert "poses.json.images.2.file: 'gone.png' is not in the archive" in errors
    assert page.locator("#import-errors li").count() == 2
    assert page.inner_text("#import-status").startswith("Not imported: bad.zip was refused")
    _shot_of(page, "#step-import", tmp_path, "setup_import_refused.png")
    page.click("#banner-close")

    recording = None
    if page.is_visible("#import-recording-box"):
        recording = _api(
            server, "POST", f"/projects/{pid}/recordings", token, json={"name": "morning"}
        )["id"]
        page.click("#setup-nav a[data-step='import']")
        page.wait_for_selector("[data-page='setup'][data-step='import'][data-ready='1']")
        page.select_option("#import-recording", str(recording))
    names = ["v0.png", "v1.png", "v2.png"]
    page.set_input_files(
        "#import-file",
        files=[
            {
                "name": "morning.zip",
                "mimeType": "application/zip",
                "buffer": _zip(cam_id, names, names),
            }
        ],
    )
    page.click("#import-run")
    page.wait_for_selector("#import-result:not([hidden]) li")
    assert page.get_attribute("#import-box", "data-progress") == "100"
    assert page.locator("#import-result li").count() == 3
    assert page.inner_text("#import-status").startswith("Imported 3 images from morning.zip")
    images = _api(server, "GET", f"/projects/{pid}/images", token)["items"]
    assert sorted(i["file_name"] for i in images) == names
    if recording is not None:
        assert {i["recording_id"] for i in images} == {recording}
    page.wait_for_function(
        "document.querySelector('#import-produced').textContent.includes('3 images')"
    )


def _instances(page: Any, server: Any, pid: int, token: str) -> None:
    """Two DLOs of pen points in one CSV (instance, x, y, z) at 6 mm; one edited to 9 mm rope,
    the other deleted."""
    page.once("dialog", lambda d: d.accept())
    page.set_input_files(
        "#inst-file",
        files=[{"name": "pen.csv", "mimeType": "text/csv", "buffer": (
            "instance,x,y,z\n"
            + "\n".join(f"1,{0.30 + 0.04 * k:.3f},0.000,0.010" for k in range(6))
            + "\n"
            + "\n".join(f"2,{0.30 + 0.04 * k:.3f},0.080,0.010" for k in range(5))
        ).encode()}],
    )  # fmt: skip
    page.fill("#inst-diameter", "6")
    page.select_option("#inst-frame", "robot")
    page.click("#inst-add")
    page.wait_for_function("document.querySelectorAll('#inst-rows tr').length === 2")
    assert "Added 2 3D instances" in page.inner_text("#inst-status")
    rows = page.locator("#inst-rows tr")
    assert rows.nth(0).locator("td.diameter").inner_text() == "6.00"
    assert [rows.nth(k).locator("td").nth(4).inner_text() for k in range(2)] == ["6", "5"]
    first, second = (rows.nth(k).get_attribute("data-id") for k in range(2))

    rows.nth(0).get_by_role("button", name="Edit").click()
    edit = page.locator(f"#inst-rows tr.editing[data-id='{first}']")
    edit.locator(".edit-category").select_option("rope")
    edit.locator(".edit-diameter").fill("9")
    edit.get_by_role("button", name="Save").click()
    page.wait_for_selector(
        f"#inst-rows tr:not(.editing)[data-id='{first}'] td.category:text('rope')"
    )
    stored = _api(server, "GET", f"/projects/{pid}/instances/{first}", token)
    assert stored["category"] == "rope" and stored["diameter"] == pytest.approx(0.009)

    page.locator(f"#inst-rows tr[data-id='{second}']").get_by_role("button", name="Delete").click()
    page.wait_for_function("document.querySelectorAll('#inst-rows tr').length === 1")
    assert _api(server, "GET", f"/projects/{pid}/instances", token)["total"] == 1
    assert "1 3D instance, 6 pen points" in page.inner_text("#instances-produced")

    # pasted as JSON, in the tracker frame
    page.fill(
        "#inst-text", json.dumps({"points": [[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.1, 0.01, 0.0]]})
    )
    page.select_option("#inst-frame", "tracker")
    page.click("#inst-add")
    page.wait_for_function("document.querySelectorAll('#inst-rows tr').length === 2")
    assert page.locator("#inst-rows tr").nth(1).locator("td").nth(3).inner_text() == "tracker"


def test_set_up_a_project_in_the_browser(page: Any, server: Any, tmp_path: Path) -> None:
    console: list[str] = []
    page.on("console", lambda m: m.type == "error" and console.append(m.text))
    token, pid = _sign_in(page, server)
    page.goto(f"{server.url}/#/p/{pid}")
    page.click("#project-setup")
    page.wait_for_selector("#view > [data-page='setup'][data-ready='1']")
    assert page.url.endswith(f"#/p/{pid}/setup")
    assert "no camera yet" in page.inner_text("#cameras-produced")

    cam_id = _camera_from_photos(page)
    _shot_of(page, "#step-cameras", tmp_path, "setup_camera_photos.png")
    _tracker_and_table(page)
    _shot_of(page, "#step-calibration", tmp_path, "setup_calibration.png")
    _trajectory(page, server, pid, token)
    _import(page, server, pid, token, cam_id, tmp_path)
    _shot_of(page, "#step-import", tmp_path, "setup_import.png")
    page.goto(f"{server.url}/#/p/{pid}/setup")
    page.wait_for_selector("[data-page='setup'][data-ready='1']")
    _instances(page, server, pid, token)
    _shot(page, tmp_path, "setup.png")

    # a step alone, opened by its hash
    page.goto(f"{server.url}/#/p/{pid}/setup/cameras")
    page.wait_for_selector("[data-page='setup'][data-step='cameras'][data-ready='1']")
    assert page.is_visible("#step-cameras") and page.is_hidden("#step-import")
    _shot(page, tmp_path, "setup_cameras.png")
    assert not page.errors, page.errors
    # the browser's notes of the two refusals (422) and the app's reports of them, nothing else
    assert all("422" in c for c in console), console
