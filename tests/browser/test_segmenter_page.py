"""The segmenter page (issue 38): train a segmenter on a project's masks and watch its epochs,
see the versions with their curve, make another version active, download one, and pre-label
the images so that the masks wait in the review queue."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from tests.browser.test_project_page import _api, _no_errors, _shot, _sign_in

pytestmark = [pytest.mark.browser]

W, H = 320, 240
ROWS = ((56, 64), (156, 164))  # the two DLOs of every image: horizontal bands at these rows


def _png(i: int) -> bytes:
    img = np.full((H, W, 3), 215 + 4 * i, np.uint8)
    for k, (y0, y1) in enumerate(ROWS):
        img[y0:y1, 20:300] = (35, 30, 30) if k == 0 else (40, 40, 160)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _rle(y0: int, y1: int) -> dict[str, Any]:
    """Rows y0..y1-1 across columns 20..299 as an uncompressed COCO RLE (column-major runs)."""
    mask = np.zeros((H, W), np.uint8)
    mask[y0:y1, 20:300] = 1
    flat = mask.flatten(order="F")
    edges = np.flatnonzero(np.diff(flat)) + 1
    runs = np.diff(np.concatenate([[0], edges, [flat.size]])).tolist()
    return {"size": [H, W], "counts": [0, *runs] if flat[0] else runs}


def _labelled_project(server: Any, n_images: int = 4) -> tuple[int, list[int]]:
    """Images of two DLOs each, every DLO a 2D annotation with a person's mask."""
    pid = _api(server, "POST", "/projects", json={"name": "seg-page", "categories": ["cable"]})[
        "id"
    ]
    iids = []
    for i in range(n_images):
        files = {"file": (f"seg-{i}.png", io.BytesIO(_png(i)), "image/png")}
        iid = _api(server, "POST", f"/projects/{pid}/images", files=files)["id"]
        iids.append(iid)
        for y0, y1 in ROWS:
            ann = _api(
                server,
                "POST",
                f"/projects/{pid}/images/{iid}/annotations",
                json={
                    "category": "cable",
                    "width_px": y1 - y0,
                    "points": [[20 + 70 * k, (y0 + y1) / 2] for k in range(5)],
                },
            )
            _api(
                server,
                "POST",
                f"/projects/{pid}/images/{iid}/masks",
                json={"source": "annotation", "source_id": ann["id"], "rle": _rle(y0, y1)},
            )
    return pid, iids


def _train(page: Any, name: str, epochs: int) -> None:
    """Fill the form, press Train, and wait until that job (not an earlier one) has ended."""
    before = page.get_attribute("#seg-job", "data-job-id") or ""
    page.fill("#seg-name", name)
    page.fill("#seg-epochs", str(epochs))
    page.fill("#seg-input", "160")
    page.fill("#seg-val", "0.25")
    page.click("#seg-train")
    _wait_job(page, "#seg-job", before)


def _wait_job(page: Any, box: str, before: str) -> None:
    """Wait until the job line `box` shows a job other than `before` that has ended; it must
    have succeeded."""
    page.wait_for_function(
        """([sel, before]) => {
          const box = document.querySelector(sel);
          return box.dataset.jobId && box.dataset.jobId !== before
            && ['succeeded', 'failed', 'cancelled'].includes(box.dataset.status);
        }""",
        arg=[box, before],
        timeout=180000,
    )
    assert page.get_attribute(box, "data-status") == "succeeded", page.inner_text(box)


@pytest.mark.usefixtures("worker")
def test_train_activate_download_and_prelabel(page: Any, server: Any, tmp_path: Path) -> None:
    pid, iids = _labelled_project(server)
    _sign_in(page, server)
    page.goto(f"{server.url}/#/p/{pid}")
    page.click("#project-segmenters")
    page.wait_for_selector("#view > [data-page='segmenters'] #seg-train-form")
    assert page.is_visible("#seg-empty") and page.is_disabled("#seg-prelabel-run")

    _train(page, "first", 30)
    assert page.inner_text("#seg-job-progress") == "100%"
    job = _api(server, "GET", f"/projects/{pid}/jobs?kind=train-segmenter&limit=1")["items"][0]
    first = job["result"]["model_id"]
    assert f"version {first}: val IoU" in page.inner_text("#seg-job-message")
    assert job["params"]["epochs"] == 30 and job["params"]["input_size"] == 160
    page.wait_for_selector(f"#seg-table tr[data-id='{first}'][data-active='1']")
    model = _api(server, "GET", f"/projects/{pid}/segmenters/{first}")
    shown = page.inner_text(f"#seg-table tr[data-id='{first}'] td.seg-val-iou")
    assert shown == f"{model['metrics']['val_iou']:.3f}"
    curve = f"#seg-table tr[data-id='{first}'] img.seg-curve"
    page.wait_for_function(f'document.querySelector("{curve}")?.naturalWidth > 0')

    # a second version is listed first and is not active until made so
    _train(page, "second", 10)
    second = _api(server, "GET", f"/projects/{pid}/jobs?kind=train-segmenter&limit=1")["items"][0][
        "result"
    ]["model_id"]
    page.wait_for_selector(f"#seg-table tr[data-id='{second}'][data-active='0']")
    assert page.locator("#seg-table tbody tr").first.get_attribute("data-id") == str(second)
    page.click(f"#seg-table tr[data-id='{second}'] button[data-action='activate']")
    page.wait_for_selector(f"#seg-table tr[data-id='{second}'][data-active='1']")
    page.wait_for_selector(f"#seg-table tr[data-id='{first}'][data-active='0']")
    listed = _api(server, "GET", f"/projects/{pid}/segmenters")["items"]
    assert {m["id"]: m["active"] for m in listed} == {first: False, second: True}
    assert f"version {second}" in page.inner_text("#seg-prelabel-which")

    with page.expect_download() as dl:
        page.click(f"#seg-table tr[data-id='{second}'] button[data-action='export']")
    saved = tmp_path / dl.value.suggested_filename
    dl.value.save_as(saved)
    with zipfile.ZipFile(saved) as z:
        assert {"segmenter.pt", "postprocess.py", "manifest.json"} <= set(z.namelist())

    # the first (better) version made active again; pre-label: its masks of two new images,
    # which nobody labelled, wait in the review queue (the labelled DLOs are not made again)
    page.click(f"#seg-table tr[data-id='{first}'] button[data-action='activate']")
    page.wait_for_selector(f"#seg-table tr[data-id='{first}'][data-active='1']")
    assert f"version {first}" in page.inner_text("#seg-prelabel-which")
    new = []
    for i in (7, 8):
        files = {"file": (f"new-{i}.png", io.BytesIO(_png(i)), "image/png")}
        new.append(_api(server, "POST", f"/projects/{pid}/images", files=files)["id"])
    page.click("#seg-prelabel-run")
    _wait_job(page, "#seg-pl-job", "")
    pl = _api(server, "GET", f"/projects/{pid}/jobs?kind=label&limit=1")["items"][0]
    assert pl["params"]["segmenter"] == first and pl["result"]["images"] == len(iids) + 2
    queue = _api(server, "GET", f"/projects/{pid}/review?review=pending")["items"]
    assert pl["result"]["masks"] >= 2 and len(queue) == pl["result"]["masks"], pl["result"]
    assert all(q["source"] == "segmenter" for q in queue) and {q["image_id"] for q in queue} == set(
        new
    ), queue
    assert f"{pl['result']['masks']} masks stored" in page.inner_text("#seg-pl-job-message")
    _shot(page, tmp_path, "segmenters.png")
    page.click("#seg-pl-review")
    page.wait_for_selector("#view > [data-page='review']")
    _no_errors(page)


def test_training_a_project_without_masks_says_why(page: Any, server: Any) -> None:
    """Nothing to train on: the 422 names the field, the page says nothing was started."""
    pid = _api(server, "POST", "/projects", json={"name": "seg-empty", "categories": ["cable"]})[
        "id"
    ]
    _sign_in(page, server)
    page.goto(f"{server.url}/#/p/{pid}/segmenters")
    page.wait_for_selector("#view > [data-page='segmenters'] #seg-train-form")
    page.click("#seg-train")
    page.wait_for_function("!document.querySelector('#banner').hidden")
    assert "422" in page.inner_text("#banner-text")
    assert page.is_hidden("#seg-job")
    assert _api(server, "GET", f"/projects/{pid}/segmenters")["items"] == []
    assert all("422" in c for c in page.console_errors), page.console_errors
    assert not page.errors, page.errors
