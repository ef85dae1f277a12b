"""The project page (issue 33): every page's data-page opened by its hash, the gallery of cached
thumbnails in pages, the label job panel (options, progress, result in words), and correct and
save in one step on the image view; the recordings listed (issue 38)."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from playwright.sync_api import TimeoutError as PlaywrightTimeout

pytestmark = [pytest.mark.browser]

W, H = 320, 240
SCREENSHOTS = Path(__file__).resolve().parents[2] / "var" / "screenshots"


def _api(server: Any, method: str, path: str, **kw: Any) -> Any:
    r = httpx.request(method, server.url + "/api/v1" + path, headers=server.admin, timeout=30, **kw)
    assert r.status_code < 400, r.text
    return r.json() if r.content else None


def _png(i: int = 0) -> bytes:
    img = np.full((H, W, 3), 225, np.uint8)
    cv2.line(img, (40, 60), (280, 180), (35, 30, 30), 5, cv2.LINE_AA)
    cv2.putText(img, str(i), (10, 220), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (200, 40, 40), 2)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _project(server: Any, name: str, n_images: int = 1) -> tuple[int, list[int]]:
    pid = _api(server, "POST", "/projects", json={"name": name, "categories": ["cable"]})["id"]
    iids = []
    for i in range(n_images):
        files = {"file": (f"{name}-{i:03d}.png", io.BytesIO(_png(i)), "image/png")}
        iids.append(_api(server, "POST", f"/projects/{pid}/images", files=files)["id"])
    return pid, iids


def _sign_in(page: Any, server: Any) -> None:
    page.console_errors = []
    page.on("console", lambda m: m.type == "error" and page.console_errors.append(m.text))
    page.goto(server.url + "/")
    page.evaluate(f"localStorage.setItem('dlolab.token', '{server.token}')")


def _shot(page: Any, tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    page.screenshot(path=str(path), full_page=True)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, SCREENSHOTS / name)


def _no_errors(page: Any) -> None:
    assert not page.errors, page.errors
    assert not page.console_errors, page.console_errors


def test_every_page_opens_by_its_hash(page: Any, server: Any) -> None:
    """Signed out, any hash shows the sign-in page, and signing in lands on that hash; signed
    in, each page opens directly from its URL with its data-page."""
    pid, (iid,) = _project(server, "pages-by-hash")
    page.console_errors = []
    page.on("console", lambda m: m.type == "error" and page.console_errors.append(m.text))
    page.goto(f"{server.url}/#/users")
    page.wait_for_selector("[data-page='login']")
    page.fill("#token-input", server.token)
    page.click("#login-btn")
    page.wait_for_selector("[data-page='users'] #user-form")
    assert page.url.endswith("#/users")
    for hash_, name in [
        ("#/", "projects"),
        (f"#/p/{pid}", "project"),
        (f"#/p/{pid}/i/{iid}", "image"),
        ("#/users", "users"),
    ]:
        page.goto("about:blank")
        page.goto(f"{server.url}/{hash_}")
        page.wait_for_selector(f"#view > [data-page='{name}']")
        assert page.locator("#view > [data-page]").count() == 1
    page.click("#logout")
    page.wait_for_selector("[data-page='login']")
    _no_errors(page)


def test_gallery_uses_thumbnails_and_pages(page: Any, server: Any, tmp_path: Path) -> None:
    """50 images: the first page shows 48 thumbnails from the thumbnail route (no full-size
    file is fetched), Next shows the last 2, Prev the first 48 again."""
    pid, iids = _project(server, "gallery-pages", 50)
    _sign_in(page, server)
    requests: list[str] = []
    page.on("request", lambda r: "/api/v1/" in r.url and requests.append(r.url))
    page.goto(f"{server.url}/#/p/{pid}")
    page.wait_for_function(
        "document.querySelectorAll('#image-grid .thumb img[src^=\"blob:\"]').length === 48"
    )
    assert page.locator("#image-grid .thumb").count() == 48
    assert page.locator("#image-range").inner_text() == "1–48 of 50 images"
    assert page.locator("#stat-images").inner_text().startswith("50")
    thumbs = [u for u in requests if "/thumbnail" in u]
    assert len(thumbs) == 48 and all("size=" in u for u in thumbs)
    assert not [u for u in requests if u.split("?")[0].endswith("/file")], requests
    # a thumbnail is a small JPEG, not the stored PNG
    r = httpx.get(thumbs[0], headers=server.admin)
    assert r.headers["content-type"] == "image/jpeg" and r.content[:2] == b"\xff\xd8"
    assert page.locator("#image-prev").is_disabled()
    _shot(page, tmp_path, "project_gallery.png")

    page.click("#image-next")
    page.wait_for_function(
        "document.querySelectorAll('#image-grid .thumb img[src^=\"blob:\"]').length === 2"
    )
    assert page.locator("#image-range").inner_text() == "49–50 of 50 images"
    ids = [
        int(x)
        for x in page.locator("#image-grid .thumb").evaluate_all(
            "els => els.map((e) => e.dataset.id)"
        )
    ]
    assert sorted(ids) == sorted(iids)[48:]
    assert page.locator("#image-next").is_disabled()
    page.click("#image-prev")
    page.wait_for_function("document.querySelectorAll('#image-grid .thumb').length === 48")
    assert not [u for u in requests if u.split("?")[0].endswith("/file")]
    # a thumbnail opens its image view
    page.locator("#image-grid .thumb").first.click()
    page.wait_for_selector("[data-page='image'] #canvas[data-ready='1']")
    _no_errors(page)


def test_the_project_page_lists_its_recordings(page: Any, server: Any, tmp_path: Path) -> None:
    """Two images in no recording and one in "morning": two recordings, each a tag with its
    images (the default one too: the contract's images without a recording), and the card of
    the image in "morning" says so."""
    pid, _ = _project(server, "recordings-listed", 2)
    rid = _api(server, "POST", f"/projects/{pid}/recordings", json={"name": "morning"})["id"]
    files = {"file": ("m.png", io.BytesIO(_png(9)), "image/png")}
    meta = {"meta": json.dumps({"recording_id": rid})}
    _api(server, "POST", f"/projects/{pid}/images", files=files, data=meta)
    _sign_in(page, server)
    page.goto(f"{server.url}/#/p/{pid}")
    page.wait_for_selector("#stat-recordings .rec-tag")
    assert page.locator("#stat-recordings > b").inner_text() == "2"
    tags = page.locator("#stat-recordings .rec-tag")
    assert tags.all_inner_texts() == ["morning · 1 image", "default · 2 images"]
    assert tags.first.get_attribute("data-recording") == str(rid)
    page.wait_for_selector("#image-grid .thumb")
    cards = page.locator("#image-grid .thumb-meta .muted").all_inner_texts()
    assert sorted(c.endswith(" · morning") for c in cards) == [False, False, True], cards
    _shot(page, tmp_path, "project_recordings.png")
    _no_errors(page)


def test_label_job_cancel(page: Any, server: Any) -> None:
    """A queued job shows Cancel; Cancel stops it (POST /jobs/{id}/cancel) and says so. (Runs
    before the worker fixture starts a consumer when this file runs alone; skipped where another
    file's worker already ran the job.)"""
    pid, _ = _project(server, "job-cancel")
    _sign_in(page, server)
    page.goto(f"{server.url}/#/p/{pid}")
    page.wait_for_selector("[data-page='project'] #job-form")
    page.select_option("#job-correction", "none")
    page.click("#job-run")
    page.wait_for_selector("#job-box[data-status]")
    if page.locator("#job-box").get_attribute("data-status") not in ("queued", "running"):
        pytest.skip("a worker already ran the job")
    try:
        page.click("#job-cancel", timeout=5000)
    except PlaywrightTimeout:  # the session's worker (another file's) ran it meanwhile
        if page.locator("#job-box").get_attribute("data-status") in ("succeeded", "failed"):
            pytest.skip("a worker finished the job before the cancel")
        raise
    page.wait_for_selector("#job-box[data-status='cancelled'], #job-box[data-status='succeeded']")
    if page.locator("#job-box").get_attribute("data-status") == "succeeded":
        pytest.skip("a worker finished the job before the cancel")
    assert page.locator("#job-cancel").is_hidden()
    assert page.locator("#job-error").inner_text().startswith("Cancelled")
    assert page.locator("#job-list li .pill").first.inner_text() == "cancelled"
    _no_errors(page)


@pytest.mark.usefixtures("worker")
def test_label_job_panel(page: Any, server: Any, tmp_path: Path) -> None:
    """The panel shows LabelJobParams' options at their defaults; a job runs to 100 % and its
    result is said in words; the options sent are the form's."""
    pid, (iid,) = _project(server, "job-panel")
    _api(
        server,
        "POST",
        f"/projects/{pid}/images/{iid}/annotations",
        json={"category": "cable", "width_px": 6, "points": [[40, 60], [160, 120], [280, 180]]},
    )
    _sign_in(page, server)
    page.goto(f"{server.url}/#/p/{pid}")
    page.wait_for_selector("[data-page='project'] #job-form")
    assert page.locator("#job-correction").input_value() == "cnn"
    assert page.locator("#job-refine").is_checked() and page.locator("#job-polish").is_checked()
    assert page.locator("#job-refine-views").input_value() == "8"
    assert page.locator("#job-refine-rounds").input_value() == "2"
    assert page.locator("#job-refine-extra").input_value() == "2"
    form = page.locator("#job-form").inner_text()
    assert "default cnn" in form and "default on" in form
    page.click("#job-more summary")
    _shot(page, tmp_path, "label_job_options.png")

    page.select_option("#job-correction", "none")
    page.fill("#job-refine-views", "3")
    page.click("#job-run")
    page.wait_for_selector(
        "#job-box[data-status='succeeded'], #job-box[data-status='failed']", timeout=150000
    )
    assert page.locator("#job-box").get_attribute("data-status") == "succeeded", page.locator(
        "#job-error"
    ).inner_text()
    assert page.locator("#job-bar").evaluate("e => e.style.width") == "100%"
    assert page.locator("#job-progress").inner_text() == "100%"
    assert page.locator("#job-cancel").is_hidden()
    words = page.locator("#job-result").inner_text()
    assert "1 image, 1 mask" in words, words
    assert "Correction: none" in words and "No refinement" in words, words
    job = _api(server, "GET", f"/jobs/{page.locator('#job-box').get_attribute('data-job-id')}")
    assert job["params"]["correction"] == "none" and job["params"]["refine_views"] == 3
    assert job["params"]["polish"] is True and job["params"]["refine_rounds"] == 2
    _shot(page, tmp_path, "label_job_done.png")
    _no_errors(page)


def test_correct_and_save_in_one_step(page: Any, server: Any, tmp_path: Path) -> None:
    """S (or the button) stores the clicks as an annotation and its corrected mask at once, for
    that one annotation, and shows the mask."""
    pid, (iid, other) = _project(server, "correct-save", 2)
    _sign_in(page, server)
    page.goto(f"{server.url}/#/p/{pid}/i/{iid}")
    page.wait_for_selector("[data-page='image'] #canvas[data-ready='1']")
    box = page.locator("#canvas").bounding_box()
    for t in np.linspace(0, 1, 5):
        u, v = 40 + 240 * t, 60 + 120 * t + 2
        page.mouse.click(
            box["x"] + (u + 0.5) * box["width"] / W, box["y"] + (v + 0.5) * box["height"] / H
        )
    assert page.locator("#canvas").get_attribute("data-points") == "5"
    page.select_option("#correct-method", "none")
    page.locator("#canvas").focus()
    page.keyboard.press("s")
    page.wait_for_function(
        "document.querySelector('#canvas').dataset.savedMask !== undefined"
        " || !document.querySelector('#banner').hidden",
        timeout=60000,
    )
    assert page.locator("#banner").is_hidden(), page.locator("#banner-text").inner_text()
    anns = _api(server, "GET", f"/projects/{pid}/images/{iid}/annotations")["items"]
    assert len(anns) == 1 and len(anns[0]["points"]) == 5
    masks = _api(server, "GET", f"/projects/{pid}/images/{iid}/masks")
    assert len(masks) == 1 and masks[0]["annotation_id"] == anns[0]["id"]
    assert masks[0]["area"] > 0 and masks[0]["correction"] == "none"
    assert page.locator("#canvas").get_attribute("data-saved-mask") == str(anns[0]["id"])
    assert page.locator("#canvas").get_attribute("data-masks") == "1"
    assert page.locator("#mask-list li").count() == 1
    assert page.locator("#canvas").get_attribute("data-points") == "0"
    assert "and its mask saved" in page.locator("#correct-info").inner_text()
    assert _api(server, "GET", f"/projects/{pid}/images/{other}/masks") == []  # that one only
    _shot(page, tmp_path, "correct_and_save.png")

    # again from the annotation's own Correct button (the default cnn where it loads): the
    # machine mask is replaced, not added
    page.select_option("#correct-method", "cnn")
    page.evaluate("document.querySelector('#correct-info').textContent = ''")
    page.click(".annotation-item .correct-annotation")
    page.wait_for_function(
        "document.querySelector('#correct-info').textContent.includes('and its mask saved')"
        " || !document.querySelector('#banner').hidden",
        timeout=60000,
    )
    assert page.locator("#banner").is_hidden(), page.locator("#banner-text").inner_text()
    assert len(_api(server, "GET", f"/projects/{pid}/images/{iid}/masks")) == 1
    _no_errors(page)
