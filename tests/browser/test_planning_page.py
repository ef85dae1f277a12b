"""The planning page in system Chromium against a live API: a session created in the page, three
photo observations of a simulated rope (rendered with a camera above the table) sent through
the page, the table, arrow and plots following each step, a bad observation's 422 in the banner
with what to fix, and the simulated closed loop (the experiment job) with its progress and plot."""

from __future__ import annotations

import json
import shutil
import uuid
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

pytestmark = [pytest.mark.browser]

SCREENSHOTS = Path(__file__).resolve().parents[2] / "var" / "screenshots"
INTR = {"width": 480, "height": 360, "fx": 450.0, "fy": 450.0, "cx": 239.5, "cy": 179.5}
T = np.eye(4)
T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down from z = 0.8
T[:3, 3] = [0.45, 0.0, 0.8]
CAMERA = {"intrinsics": INTR, "T_robot_camera": T.tolist(), "table_z": 0.0}
RED, WOOD = (200, 40, 30), (170, 140, 100)  # the page's default colour key


def _uv(xy: np.ndarray) -> np.ndarray:
    """Table points (N, 2) m -> their pixels (N, 2) in the camera above."""
    pc = (np.column_stack([xy, np.zeros(len(xy))]) - T[:3, 3]) @ T[:3, :3]
    return pc[:, :2] / pc[:, 2:] * INTR["fx"] + [INTR["cx"], INTR["cy"]]


def _mask(*shapes: np.ndarray) -> np.ndarray:
    """The ropes' 16 nodes (16, 2) m as the camera sees them: (H, W) uint8 0 / 255."""
    mask = np.zeros((INTR["height"], INTR["width"]), np.uint8)
    for s in shapes:
        t = np.linspace(0, len(s) - 1, 10 * (len(s) - 1) + 1)
        dense = np.stack([np.interp(t, np.arange(len(s)), s[:, k]) for k in (0, 1)], 1)
        uv = np.round(_uv(dense) * 4).astype(np.int32)
        cv2.polylines(mask, [uv], False, 255, thickness=7, shift=2)
    return mask


def _photo_png(shape: np.ndarray) -> bytes:
    """An RGB photo of the red rope on the wooden table, PNG."""
    img = np.empty((INTR["height"], INTR["width"], 3), np.uint8)
    img[:] = WOOD
    img[_mask(shape) > 0] = RED
    return cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()


def _shot(page: Any, tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    page.evaluate("window.scrollTo(0, 0)")  # (the sticky top bar stays at the top)
    page.screenshot(path=str(path), full_page=True)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, SCREENSHOTS / name)


def _steps(server: Any, sid: int) -> list[dict]:
    r = httpx.get(f"{server.url}/api/v1/planning/sessions/{sid}/steps", headers=server.admin)
    assert r.status_code == 200, r.text
    return r.json()


def _send(page: Any, name: str, data: bytes, n_after: int) -> None:
    page.set_input_files(
        "#pl-obs-file", files=[{"name": name, "mimeType": "image/png", "buffer": data}]
    )
    page.click("#pl-obs-send")
    page.wait_for_selector(f"#pl-table[data-steps='{n_after}']", timeout=120000)


def _sign_in_and_open_list(page: Any, server: Any) -> None:
    """A new annotator (the configured admin token is nobody the 3D view could sign in as),
    signed in; the planning list opened from the top bar's link."""
    r = httpx.post(
        f"{server.url}/api/v1/users",
        json={"name": f"planner-{uuid.uuid4().hex[:6]}", "role": "annotator"},
        headers=server.admin,
    )
    assert r.status_code == 201, r.text
    page.goto(server.url + "/")
    page.evaluate(f"localStorage.setItem('dlolab.token', '{r.json()['token']}')")
    page.goto(server.url + "/#/")
    page.wait_for_selector("[data-page='projects']")
    page.click("#planning-link")
    page.wait_for_selector("[data-page='planning'] #pl-sessions[data-count]")


def _draw_target_and_create(page: Any, server: Any, tmp_path: Path) -> int:
    """Clicks on the drawing canvas become the target's points, in order (then cleared); a
    session with the U target created in the page -> its id."""
    page.select_option("#pl-target", "draw")
    box = page.locator("#pl-draw").bounding_box()
    for fx in (0.3, 0.5, 0.7):
        page.mouse.click(box["x"] + fx * box["width"], box["y"] + 0.5 * box["height"])
    assert page.locator("#pl-draw").get_attribute("data-points") == "3"
    _shot(page, tmp_path, "planning_list_drawn_target.png")
    page.click("#pl-draw-clear")
    assert page.locator("#pl-draw").get_attribute("data-points") == "0"

    page.select_option("#pl-target", "U")
    page.fill("#pl-name", "browser cell")
    page.fill("#pl-length", "0.3")
    page.fill("#pl-tolerance", "3")
    page.click("#pl-create")
    page.wait_for_url("**/#/planning/*")
    sid = int(page.url.rsplit("/", 1)[1])
    page.wait_for_selector(f"[data-page='planning'][data-sid='{sid}'][data-steps='0']")
    sess = httpx.get(f"{server.url}/api/v1/planning/sessions/{sid}", headers=server.admin).json()
    assert sess["name"] == "browser cell" and sess["target_kind"] == "U"
    assert sess["options"]["tolerance"] == pytest.approx(0.003)
    return sid


def _three_photos(page: Any, server: Any, sid: int) -> None:
    """Three photos of the simulated rope sent in the page; after each the rope runs the
    planned action, and the table's arrow, the poses and the error chart follow the step."""
    from workers.planning.simsystem import SimulatedRope

    rope = SimulatedRope(0.3, 0.05, 10.0, 0.5, seed=1, noise=0.0, centre=(0.45, 0.0))
    page.select_option("#pl-obs-kind", "image")
    page.fill("#pl-obs-camera", json.dumps(CAMERA))
    table = page.locator("#pl-table")
    arrows = []
    for i in range(3):
        _send(page, f"photo{i}.png", _photo_png(rope.state), i + 1)
        step = _steps(server, sid)[-1]
        assert step["index"] == i and step["observation"]["kind"] == "image"
        assert page.locator("#pl-obs-result").get_attribute("data-index") == str(i)
        assert page.locator("#pl-chart-error").get_attribute("data-points") == str(i + 1)
        assert step["action"] is not None, step["hold_reason"]
        edge = str(step["action"]["edge"])
        assert table.get_attribute("data-action-edge") == edge
        assert page.locator("#pl-action").get_attribute("data-edge") == edge
        assert page.locator("#pl-poses tr[data-pose]").count() == 4
        arrows.append(json.loads(table.get_attribute("data-arrow")))
        rope.execute(step["action"])
    steps = _steps(server, sid)
    assert len(steps) == 3
    assert arrows[0] != arrows[1]  # the arrow follows the new step
    assert steps[-1]["error"] < steps[0]["error"]


def _bad_mask(page: Any) -> None:
    """A mask with two ropes: the 422 in the banner, naming the problem and what to fix, and
    the session unchanged."""
    straight = np.stack([np.linspace(0.32, 0.58, 16), np.zeros(16)], 1)
    page.select_option("#pl-obs-kind", "mask")
    two = cv2.imencode(".png", _mask(straight + [0, 0.06], straight - [0, 0.06]))[1].tobytes()
    page.set_input_files(
        "#pl-obs-file", files=[{"name": "two.png", "mimeType": "image/png", "buffer": two}]
    )
    page.click("#pl-obs-send")
    page.wait_for_selector("#banner:not([hidden])")
    banner = page.locator("#banner-text").inner_text()
    assert "several DLOs" in banner and "to fix" in banner, banner
    assert page.locator("#pl-table").get_attribute("data-steps") == "3"


def _experiment(page: Any) -> None:
    """The simulated closed loop with its smallest options: live progress, its plot when done."""
    page.evaluate("""() => {
        window.__seen = [];
        new MutationObserver(() => window.__seen.push(
            document.querySelector('#pl-exp-box').dataset.status)).observe(
            document.querySelector('#pl-exp-box'), {attributes: true});
    }""")
    page.fill("#pl-exp-shapes", "I")
    page.fill("#pl-exp-steps", "1")
    page.fill("#pl-exp-lengths", "0.3")
    page.click("#pl-exp-run")
    page.wait_for_selector("#pl-exp-box[data-status='succeeded']", timeout=300000)
    page.wait_for_selector("#pl-exp-plot[data-ready='1']")
    seen = page.evaluate("window.__seen")
    assert {"queued", "running"} & set(seen), seen
    assert page.locator("#pl-exp-bar").get_attribute("aria-valuenow") == "100"
    assert "mean final error" in page.locator("#pl-exp-summary").inner_text()
    assert page.evaluate("document.querySelector('#pl-exp-plot').naturalWidth") > 100


@pytest.mark.usefixtures("worker")
def test_planning_page_session_observations_and_experiment(
    page: Any, server: Any, tmp_path: Path
) -> None:
    errors: list[str] = []
    page.on("console", lambda m: m.type == "error" and errors.append(m.text))
    _sign_in_and_open_list(page, server)
    sid = _draw_target_and_create(page, server, tmp_path)

    _three_photos(page, server, sid)
    # every step's mask with its line graph drawn on it; the estimates plotted per step
    page.wait_for_selector(".pl-step canvas[data-ready='1'] >> nth=2")
    assert page.locator(".pl-step").count() == 3
    assert int(page.locator(".pl-step canvas >> nth=0").get_attribute("data-graph-points")) > 20
    for chart in ("#pl-chart-ratio", "#pl-chart-kd", "#pl-chart-kb"):
        assert page.locator(chart).get_attribute("data-points") == "3"
    assert page.locator("#pl-chart-ratio .pl-band").count() == 1  # learned: an uncertainty
    _shot(page, tmp_path, "planning_session.png")

    _bad_mask(page)
    _shot(page, tmp_path, "planning_bad_observation.png")
    page.click("#banner-close")
    assert [e for e in errors if "several DLOs" not in e and "422" not in e] == []
    errors.clear()

    _experiment(page)
    _shot(page, tmp_path, "planning_experiment.png")

    # "Open in 3D": a single-use ticket for this session opens the 3D view in a new tab
    with page.context.expect_page() as tab, page.expect_response("**/viewer/tickets") as r:
        page.click("#pl-3d")
    assert r.value.status == 201 and r.value.request.post_data_json == {"session_id": sid}
    tab.value.close()

    # the list shows the session; no console errors
    page.goto(server.url + "/#/planning")
    page.wait_for_selector(f"#pl-rows tr[data-id='{sid}']")
    assert errors == [] and page.errors == []
