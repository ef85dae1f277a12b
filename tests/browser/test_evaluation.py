"""The evaluation page (issue 33): upload a COCO ground-truth file, run the evaluate job and
watch its bar, read mean IoU, the histograms, IoU per click of 3D-pen and 2D labels, and open
the worst instance in the image view."""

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

pytestmark = [pytest.mark.browser]

W, H = 320, 240
SCREENSHOTS = Path(__file__).resolve().parents[2] / "var" / "screenshots"


def _api(server: Any, method: str, path: str, **kw: Any) -> Any:
    r = httpx.request(method, server.url + "/api/v1" + path, headers=server.admin, timeout=30, **kw)
    assert r.status_code < 400, r.text
    return r.json() if r.content else None


def _png(i: int) -> bytes:
    img = np.full((H, W, 3), 225, np.uint8)
    cv2.line(img, (20, 60), (300, 60), (35, 30, 30), 8)
    cv2.line(img, (20, 160), (300, 160), (40, 40, 160), 8)
    cv2.putText(img, str(i), (10, 230), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (200, 40, 40), 2)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _band(y0: int, y1: int) -> dict[str, Any]:
    """The band of rows y0..y1-1 across columns 20..299 as an uncompressed COCO RLE (runs in
    column-major order), the same pixels for a stored mask and for the ground truth."""
    mask = np.zeros((H, W), np.uint8)
    mask[y0:y1, 20:300] = 1
    flat = mask.flatten(order="F")
    edges = np.flatnonzero(np.diff(flat)) + 1
    runs = np.diff(np.concatenate([[0], edges, [flat.size]])).tolist()
    if flat[0]:
        runs = [0, *runs]
    return {"size": [H, W], "counts": runs}


def _labelled_project(server: Any) -> tuple[int, list[int], dict[str, Any]]:
    """Three images, each with a 3D instance's mask (6 touches over 3 images: 2 per label) on
    the band at y 56..64 and a 2D annotation's mask (5 clicks) on y 156..164, all as a person's
    masks (no label job); the ground truth agrees but for image 2's 2D DLO, drawn 4 px lower
    (IoU 4 rows / 12 = 1/3) -> (project id, image ids, the COCO ground truth)."""
    pid = _api(server, "POST", "/projects", json={"name": "eval-page", "categories": ["cable"]})[
        "id"
    ]
    iids = []
    for i in range(3):
        files = {"file": (f"eval-{i}.png", io.BytesIO(_png(i)), "image/png")}
        iids.append(_api(server, "POST", f"/projects/{pid}/images", files=files)["id"])
    inst = _api(
        server,
        "POST",
        f"/projects/{pid}/instances",
        json={
            "category": "cable",
            "diameter": 0.008,
            "frame": "robot",
            "points": [[0.4 + 0.03 * k, 0.0, 0.01] for k in range(6)],
        },
    )
    gt: dict[str, Any] = {"images": [], "categories": [{"id": 1, "name": "cable"}]}
    gt["annotations"] = []
    for i, iid in enumerate(iids):
        ann = _api(
            server,
            "POST",
            f"/projects/{pid}/images/{iid}/annotations",
            json={
                "category": "cable",
                "width_px": 8,
                "points": [[20 + 70 * k, 160] for k in range(5)],
            },
        )
        for source, source_id, rle in (
            ("instance", inst["id"], _band(56, 64)),
            ("annotation", ann["id"], _band(156, 164)),
        ):
            _api(
                server,
                "POST",
                f"/projects/{pid}/images/{iid}/masks",
                json={"source": source, "source_id": source_id, "rle": rle},
            )
        gt["images"].append({"id": 100 + i, "file_name": f"eval-{i}.png", "width": W, "height": H})
        low = 4 if i == 2 else 0
        for k, rle in enumerate((_band(56, 64), _band(156 + low, 164 + low))):
            gt["annotations"].append(
                {
                    "id": 1000 + 10 * i + k,
                    "image_id": 100 + i,
                    "category_id": 1,
                    "segmentation": rle,
                }
            )
    return pid, iids, gt


def _shot(page: Any, tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    page.screenshot(path=str(path), full_page=True)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, SCREENSHOTS / name)


@pytest.mark.usefixtures("worker")
def test_upload_ground_truth_evaluate_and_open_the_worst(
    page: Any, server: Any, tmp_path: Path
) -> None:
    pid, iids, gt = _labelled_project(server)
    console: list[str] = []
    page.on("console", lambda m: m.type == "error" and console.append(m.text))
    page.goto(server.url + "/")
    page.evaluate(f"localStorage.setItem('dlolab.token', '{server.token}')")
    page.goto(f"{server.url}/#/p/{pid}/evaluation")
    page.wait_for_selector("#view > [data-page='evaluation'] #gt-form")
    page.wait_for_function(
        "document.querySelector('#gt-status').textContent.includes('Upload the ground truth')"
    )

    gt_file = tmp_path / "ground_truth.json"
    gt_file.write_text(json.dumps(gt))
    page.set_input_files("#gt-file", str(gt_file))
    page.click("#gt-upload")
    page.wait_for_function("document.querySelector('#gt-status').textContent.startsWith('Saved')")
    assert "6 DLOs in 3 images" in page.inner_text("#gt-status")

    page.click("#eval-run")
    page.wait_for_selector("#eval-box[data-status='succeeded']", timeout=60000)
    page.wait_for_selector("#eval-results:not([hidden]) #eval-hist-instances")
    assert page.inner_text("#eval-progress") == "100%"
    job = _api(server, "GET", f"/projects/{pid}/jobs?kind=evaluate&limit=1")["items"][0]
    result = job["result"]
    # 5 of the 6 DLOs match their mask exactly, one by a third
    assert result["mean_iou"] == pytest.approx((5 + 1 / 3) / 6, abs=1e-3)
    assert page.inner_text("#eval-mean") == f"{result['mean_iou']:.3f}"
    assert page.inner_text("#eval-missed") == "0"
    counts = page.get_attribute("#eval-hist-instances", "data-counts")
    assert [int(c) for c in counts.split(",")] == [0, 0, 0, 1, 0, 0, 0, 0, 0, 5]
    assert page.locator("#eval-hist-instances rect.bar").count() == 10
    assert page.locator("#eval-hist-images rect.bar").count() == 10
    # IoU per click: the pen's 6 touches over 3 images (2 a label) against 5 clicks a label
    pen = page.locator("#eval-sources tr[data-source='instance'] td")
    clicks = page.locator("#eval-sources tr[data-source='annotation'] td")
    assert pen.nth(3).inner_text() == "2.0" and clicks.nth(3).inner_text() == "5.0"
    assert pen.nth(2).inner_text() == "1.000"
    assert float(clicks.nth(2).inner_text()) == pytest.approx((2 + 1 / 3) / 3, abs=0.001)
    worst = page.locator("#eval-worst tbody tr").first
    assert worst.get_attribute("data-image-id") == str(iids[2])
    assert worst.locator("td.iou").inner_text() == "0.333"
    assert page.locator("#eval-worst-images tbody tr").first.get_attribute("data-image-id") == str(
        iids[2]
    )
    _shot(page, tmp_path, "evaluation.png")

    # the page opens again by its hash with the last result; the worst one links to its image
    page.goto("about:blank")
    page.goto(f"{server.url}/#/p/{pid}/evaluation")
    page.wait_for_selector("#eval-results:not([hidden]) #eval-worst")
    # and says what ground truth the project holds (GET .../ground-truth)
    page.wait_for_function("document.querySelector('#gt-status').textContent.includes('holds')")
    assert "holds 6 ground-truth DLOs in 3 images" in page.inner_text("#gt-status")
    page.locator("#eval-worst tbody tr").first.locator("a.image-link").click()
    page.wait_for_selector("#view > [data-page='image'] #canvas[data-ready='1']")
    assert page.url.endswith(f"#/p/{pid}/i/{iids[2]}")
    assert not page.errors, page.errors
    assert not console, console


def test_refused_ground_truth_says_nothing_was_saved(
    page: Any, server: Any, tmp_path: Path
) -> None:
    """A ground-truth file naming an image the project lacks: the 422 names the part, and the
    page says the file was not saved."""
    pid = _api(server, "POST", "/projects", json={"name": "eval-bad-gt", "categories": ["cable"]})[
        "id"
    ]
    console: list[str] = []
    page.on("console", lambda m: m.type == "error" and console.append(m.text))
    page.goto(server.url + "/")
    page.evaluate(f"localStorage.setItem('dlolab.token', '{server.token}')")
    page.goto(f"{server.url}/#/p/{pid}/evaluation")
    page.wait_for_selector("#view > [data-page='evaluation'] #gt-form")
    bad = {
        "images": [{"id": 1, "file_name": "nowhere.png", "width": W, "height": H}],
        "categories": [{"id": 1, "name": "cable"}],
        "annotations": [],
    }
    gt_file = tmp_path / "bad.json"
    gt_file.write_text(json.dumps(bad))
    page.set_input_files("#gt-file", str(gt_file))
    page.click("#gt-upload")
    page.wait_for_function("!document.querySelector('#banner').hidden")
    text = page.inner_text("#banner-text")
    assert "422: images.0: no image 'nowhere.png' in the project" in text
    assert "Nothing was saved" in text and "Correct the field named" in text
    assert page.inner_text("#gt-status").startswith("Not saved: bad.json was refused")
    r = httpx.get(f"{server.url}/api/v1/projects/{pid}", headers=server.admin)
    assert r.status_code == 200
    # the browser's note of the 422 and the app's report of it, nothing else
    assert all("422" in c for c in console), console
    assert not page.errors, page.errors


def test_unknown_project_says_what_to_do(page: Any, server: Any) -> None:
    """The evaluation page of a project that is not there: the 404 in words, with what to do."""
    page.goto(server.url + "/")
    page.evaluate(f"localStorage.setItem('dlolab.token', '{server.token}')")
    console: list[str] = []
    page.on("console", lambda m: m.type == "error" and console.append(m.text))
    page.goto(f"{server.url}/#/p/987654/evaluation")
    page.wait_for_selector("#view > [data-page='evaluation']")
    page.wait_for_selector("#banner:not([hidden])")
    text = page.inner_text("#banner-text")
    assert text.startswith("404: ") and "It may have been deleted: reload the page." in text
    assert page.locator("#eval-results").is_hidden()
    assert not page.errors, page.errors
    # the browser's note of the 404 and the app's report of it, nothing else
    assert console and all("404" in c for c in console), console
