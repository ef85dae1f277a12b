"""The review page (issue 33): the machine masks on their image crops, lowest score first; A
accepts, R rejects; a label job run again keeps both decisions, and the rejected mask is not
in the export; O opens the image view; the project page counts the images done."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from tests.browser.test_project_page import _api, _no_errors, _project, _shot, _sign_in

pytestmark = [pytest.mark.browser]

LINES = ([[40, 60], [160, 120], [280, 180]], [[40, 200], [160, 204], [280, 200]])


def _wait_job(server: Any, job_id: int, timeout: float = 150.0) -> dict:
    deadline = time.time() + timeout
    while True:
        job = _api(server, "GET", f"/jobs/{job_id}")
        if job["status"] in ("succeeded", "failed", "cancelled"):
            assert job["status"] == "succeeded", job
            return job
        assert time.time() < deadline, job
        time.sleep(0.3)


def _tiles(page: Any) -> list[dict]:
    return page.locator("#review-grid .review-tile").evaluate_all(
        "els => els.map((e) => ({id: +e.dataset.id, review: e.dataset.review,"
        " drawn: e.querySelector('canvas')?.dataset.drawn === '1'}))"
    )


@pytest.mark.usefixtures("worker")
def test_review_accept_reject_survive_a_label_job(page: Any, server: Any, tmp_path: Path) -> None:
    pid, (iid,) = _project(server, "review-queue")
    for line in LINES:
        body = {"category": "cable", "width_px": 6, "points": line}
        _api(server, "POST", f"/projects/{pid}/images/{iid}/annotations", json=body)
    job = _api(
        server, "POST", f"/projects/{pid}/jobs", json={"kind": "label", "correction": "none"}
    )
    _wait_job(server, job["id"])
    queue = _api(server, "GET", f"/projects/{pid}/review")
    assert queue["total"] == 2

    _sign_in(page, server)
    page.goto(f"{server.url}/#/p/{pid}")
    page.wait_for_selector("[data-page='project'] #stat-done")
    assert page.locator("#stat-done").inner_text() == "0 of 1 images reviewed"
    page.click("#project-review")
    page.wait_for_selector("#view > [data-page='review']")
    page.wait_for_function(
        "[...document.querySelectorAll('#review-grid canvas')]"
        ".filter((c) => c.dataset.drawn === '1').length === 2"
    )
    tiles = _tiles(page)
    # lowest score first, as the API orders them
    assert [t["id"] for t in tiles] == [m["id"] for m in queue["items"]]
    assert all(t["review"] == "pending" and t["drawn"] for t in tiles)
    # the crop shows the mask in colour and the centreline (not a blank canvas)
    lit = page.locator("#review-grid canvas").first.evaluate(
        "c => { const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
        " let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i] > 200 && d[i + 1] > 180"
        " && d[i + 2] < 120) n++; return n; }"
    )
    assert lit > 50, lit  # the centreline's yellow
    first, second = tiles[0]["id"], tiles[1]["id"]

    page.wait_for_selector(f"#review-grid[data-selected='{first}']")  # (the keys act on it)
    page.keyboard.press("a")
    page.wait_for_selector(f".review-tile[data-id='{first}'][data-review='accepted']")
    page.wait_for_selector(f"#review-grid[data-selected='{second}']")
    page.keyboard.press("r")
    page.wait_for_selector(f".review-tile[data-id='{second}'][data-review='rejected']")
    page.wait_for_function(
        "document.querySelector('#review-counts').textContent.startsWith("
        "'1 of 1 image with masks done')"
    )
    masks = {m["id"]: m for m in _api(server, "GET", f"/projects/{pid}/images/{iid}/masks")}
    assert masks[first]["review"] == "accepted" and masks[second]["review"] == "rejected"
    assert masks[first]["reviewed_at"] and masks[second]["reviewed_at"]
    _shot(page, tmp_path, "review_queue.png")

    # a label job again, from the project page's panel: both decisions stay
    page.click("#review-back")
    page.wait_for_selector("[data-page='project'] #job-form")
    assert page.locator("#stat-done").inner_text() == "1 of 1 images reviewed"
    page.select_option("#job-correction", "none")
    page.click("#job-run")
    page.wait_for_selector(
        "#job-box[data-status='succeeded'], #job-box[data-status='failed']", timeout=150000
    )
    assert page.locator("#job-box").get_attribute("data-status") == "succeeded"
    page.goto(f"{server.url}/#/p/{pid}/review")
    page.wait_for_selector(f".review-tile[data-id='{second}'][data-review='rejected']")
    assert {t["id"]: t["review"] for t in _tiles(page)} == {
        first: "accepted",
        second: "rejected",
    }
    coco = _api(server, "GET", f"/projects/{pid}/export/coco")
    exported = {a["id"] for a in coco["annotations"]}
    assert first in exported and second not in exported

    # the filter by decision, then O opens the selected mask's image in the image view
    page.select_option("#review-decision", "rejected")
    page.wait_for_function("document.querySelectorAll('#review-grid .review-tile').length === 1")
    page.locator("#review-grid canvas").first.click()  # (the select keeps the keys otherwise)
    page.keyboard.press("o")
    page.wait_for_selector("#view > [data-page='image']")
    assert page.url.endswith(f"#/p/{pid}/i/{iid}")
    _no_errors(page)
