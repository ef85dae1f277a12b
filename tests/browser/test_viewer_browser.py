"""The 3D view in system Chromium: sign in through the modal, pick the demo project and see
it drawn, then a planning session and its step slider; no console errors."""

from __future__ import annotations

import re
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from tests.browser.conftest import ADMIN, REPO

pytestmark = [pytest.mark.browser]

SHOTS = REPO / "var" / "screenshots"
MODAL_TITLE = "Sign in to the dlolab 3D view"
# Chromium here draws WebGL in software: a screenshot waits for a frame, which on a loaded
# 2-core machine took over 15 s once (the page's default timeout)
SHOT_TIMEOUT_MS = 120_000


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def viewer(server: Any) -> Iterator[tuple[str, int, int]]:
    """The demo seeded on the API's database (no worker: its label job waits), a second
    planning step, and a ViewerApp polling it; yields the view's URL, project and session."""
    from sqlalchemy import select

    from backend.demo import DEMO_NAME, seed_demo
    from backend.orm import PlanningSession, Project
    from backend.runtime import build_runtime
    from backend.viewer.server import ViewerApp

    seed_demo(server.settings, n_views=4)
    runtime = build_runtime(server.settings)
    with runtime.session_factory() as s:
        pid = s.execute(select(Project.id).where(Project.name == DEMO_NAME)).scalar_one()
        # (by name: other tests on this session-wide server create planning sessions too)
        sid = s.execute(
            select(PlanningSession.id).where(PlanningSession.name == "demo: U")
        ).scalar_one()
    assert sid is not None
    steps = httpx.get(
        f"{server.url}/api/v1/planning/sessions/{sid}/steps", headers=server.admin
    ).json()
    items = steps["items"] if isinstance(steps, dict) else steps
    shape = items[-1].get("predicted") or items[-1]["observed"]
    r = httpx.post(
        f"{server.url}/api/v1/planning/sessions/{sid}/observations",
        json={"shape": shape},
        headers=server.admin,
        timeout=60,
    )
    assert r.status_code == 201, r.text
    app = ViewerApp(server.settings, runtime.session_factory, port=_free_port())
    stop = threading.Event()

    def poll() -> None:
        while not stop.is_set():
            app.poll_once()
            stop.wait(1.0)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{app.port}", pid, sid
    stop.set()
    thread.join(timeout=5)
    app.stop()
    runtime.engine.dispose()


def _input(page: Any, label: str) -> Any:
    """viser's input beside its label (the label's `for` names no input, so no get_by_label)."""
    row = page.locator("div.mantine-Flex-root").filter(
        has=page.locator("label", has_text=re.compile(f"^{re.escape(label)}$"))
    )
    return row.locator("input").first


def _pick(page: Any, label: str, option_prefix: str) -> None:
    """Choose the option starting with `option_prefix` in viser's dropdown named `label`."""
    _input(page, label).click()
    page.get_by_role("option").filter(has_text=option_prefix).first.click()


def _click_a_frustum(page: Any, tmp_path: Path) -> None:
    """Click over the cameras (above the table, where the view frames them) until one
    answers: its image panel shows the image and its link into the web app."""
    w, h = page.viewport_size["width"], page.viewport_size["height"]
    for y in np.linspace(0.12, 0.4, 8):
        for x in np.linspace(0.3, 0.65, 12):
            page.mouse.click(float(x * w), float(y * h))
            if page.get_by_text("Open in the web app").count():
                page.get_by_text("Open in the web app").wait_for()
                shot = tmp_path / "viewer_clicked.png"
                page.screenshot(path=str(shot), timeout=SHOT_TIMEOUT_MS)
                shutil.copy(shot, SHOTS / shot.name)
                link = page.get_by_role("link", name="Open in the web app")
                assert "/#/p/" in (link.get_attribute("href") or "")
                return
            time.sleep(0.05)
    raise AssertionError("no frustum answered a click")


def _canvas_shot(page: Any, path: Path) -> np.ndarray:
    page.screenshot(path=str(path), timeout=SHOT_TIMEOUT_MS)
    img = cv2.imread(str(path))
    assert img is not None
    return img


def test_sign_in_pick_the_demo_and_step_a_session(page: Any, viewer: Any, tmp_path: Path):
    url, pid, sid = viewer
    console: list[str] = []
    page.on("console", lambda m: console.append(m.text) if m.type == "error" else None)
    page.goto(url + "/")
    page.get_by_text(MODAL_TITLE).wait_for(timeout=30000)
    # nothing of the project before signing in
    assert "demo: synthetic cables" not in page.content()
    _input(page, "API token").fill("not a token")
    page.get_by_role("button", name="Sign in with token").click()
    page.get_by_text("That token was not accepted.").wait_for()
    _input(page, "API token").fill(ADMIN)
    page.get_by_role("button", name="Sign in with token").click()
    page.get_by_text("Signed in as").wait_for()
    page.get_by_text(MODAL_TITLE).wait_for(state="detached")

    _pick(page, "Project", "demo: synthetic cables")
    page.get_by_text("posed images").wait_for(timeout=30000)
    time.sleep(2.5)  # the scene's messages and a few frames
    shot = tmp_path / "viewer_project.png"
    img = _canvas_shot(page, shot)
    SHOTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(shot, SHOTS / shot.name)
    h, w = img.shape[:2]
    scene_part = img[:, : int(w * 0.7)]  # the control panel floats on the right
    assert float(scene_part.std()) > 8.0, "the 3D view looks blank"
    assert MODAL_TITLE not in page.content()
    _click_a_frustum(page, tmp_path)

    _pick(page, "Planning session", "demo: U")
    page.get_by_text("steps.").wait_for(timeout=30000)
    time.sleep(1.0)
    before = _canvas_shot(page, tmp_path / "viewer_session_last.png")
    slider = page.get_by_role("slider").first
    slider.focus()
    page.keyboard.press("Home")
    time.sleep(1.5)
    after = _canvas_shot(page, tmp_path / "viewer_session_first.png")
    for name in ("viewer_session_last.png", "viewer_session_first.png"):
        shutil.copy(tmp_path / name, SHOTS / name)
    diff = np.abs(before.astype(int) - after.astype(int)).mean()
    assert diff > 0.05, "moving the slider changed nothing on screen"
    page.get_by_role("button", name="Play the step's motion").click()
    time.sleep(1.0)
    assert "has no action to play" not in page.content()
    page.get_by_role("button", name="Sign out").click()
    page.get_by_text(MODAL_TITLE).wait_for()
    assert "demo: synthetic cables" not in page.content()
    real = [m for m in console if "favicon" not in m]
    assert not real, real
    assert not page.errors, page.errors  # type: ignore[attr-defined]


def test_a_ticket_link_opens_the_view_signed_in(page: Any, viewer: Any, server: Any):
    """POST /viewer/tickets as a user; its link opens the view on the project, signed in,
    and works once."""
    url, pid, _ = viewer
    user = httpx.post(
        f"{server.url}/api/v1/users",
        json={"name": "ticket-browser", "role": "admin"},
        headers=server.admin,
    ).json()
    r = httpx.post(
        f"{server.url}/api/v1/viewer/tickets",
        json={"project_id": pid},
        headers={"Authorization": f"Bearer {user['token']}"},
    )
    assert r.status_code == 201, r.text
    link = r.json()["url"]
    assert user["token"] not in link
    port = url.rsplit(":", 1)[1]
    link = link.replace("127.0.0.1:8080", f"127.0.0.1:{port}").replace(
        "127.0.0.1%3A8080", f"127.0.0.1%3A{port}"
    )
    page.goto(link)
    page.get_by_text("Signed in as").wait_for(timeout=30000)
    page.get_by_text("posed images").wait_for(timeout=30000)
    assert MODAL_TITLE not in page.content()
    page.goto("about:blank")
    page.goto(link)
    page.get_by_text("expired or was used already").wait_for(timeout=30000)
    assert not page.errors, page.errors  # type: ignore[attr-defined]


def test_the_web_apps_open_in_3d_opens_the_project_signed_in(page: Any, viewer: Any, server: Any):
    """The project page's "Open in 3D" mints a ticket (never the token in the URL) and opens
    the view signed in on that project in a new tab. The ticket's host is the configured
    public address (127.0.0.1:8080); the test points it at this test's view."""
    url, pid, _ = viewer
    user = httpx.post(
        f"{server.url}/api/v1/users",
        json={"name": "open-in-3d", "role": "annotator"},
        headers=server.admin,
    ).json()
    r = httpx.post(
        f"{server.url}/api/v1/projects/{pid}/members",
        json={"user_id": user["id"], "role": "annotator"},
        headers=server.admin,
    )
    assert r.status_code < 300, r.text
    port = url.rsplit(":", 1)[1]
    minted: list[str] = []

    def to_this_view(route: Any) -> None:
        response = route.fetch()
        body = response.json()
        minted.append(body["url"])
        body["url"] = (
            body["url"]
            .replace("127.0.0.1:8080", f"127.0.0.1:{port}")
            .replace("127.0.0.1%3A8080", f"127.0.0.1%3A{port}")
        )
        route.fulfill(response=response, json=body)

    page.route("**/api/v1/viewer/tickets", to_this_view)
    page.goto(server.url + "/")
    page.fill("#token-input", user["token"])
    page.click("#login-btn")
    page.goto(f"{server.url}/#/p/{pid}")
    page.wait_for_selector("#project-3d")
    with page.context.expect_page() as opened:
        page.click("#project-3d")
    view = opened.value
    view.get_by_text("Signed in as").wait_for(timeout=30000)
    view.get_by_text("posed images").wait_for(timeout=30000)
    assert MODAL_TITLE not in view.content()
    assert minted and user["token"] not in minted[0]
    assert "/ticket/" in view.url
    view.close()
