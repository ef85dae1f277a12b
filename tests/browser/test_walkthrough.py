"""The README walk-through "Label your first dataset in the browser" (docs/WALKTHROUGH.md), done
as a new user would on a fresh server: sign in with a password, create a project, open its
set-up page, upload photos, click along a cable and correct and save it, run a label job to
100 %, accept the masks in the review queue, upload ground truth and evaluate, download COCO
that pycocotools loads, open the planning page. Each step's screenshot is an artifact
under var/screenshots/walkthrough/ (and a small palette PNG of it under .../small/, the ones
docs/img/ holds)."""

from __future__ import annotations

import json
import uuid
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from PIL import Image

pytestmark = [pytest.mark.browser]

W, H = 480, 360
SHOTS = Path(__file__).resolve().parents[2] / "var" / "screenshots" / "walkthrough"
PASSWORD = "first-dataset-1"
# each photo's cable: a smooth curve y(x) = a + b sin(2 pi f x / W + phase), in pixels
CABLES = [(150, 60, 0.8, 0.3), (220, 70, 1.1, 2.0), (170, 90, 0.6, 4.0)]
CLICKS = 8  # clicks along each cable
THICK = 9


def _api(server: Any, method: str, path: str, **kw: Any) -> Any:
    r = httpx.request(method, server.url + "/api/v1" + path, headers=server.admin, timeout=30, **kw)
    assert r.status_code < 400, r.text
    return r.json() if r.content else None


def _curve(k: int, n: int) -> list[tuple[int, int]]:
    """n points along cable k, from x = 40 to x = W - 40."""
    a, b, f, phase = CABLES[k]
    xs = np.linspace(40, W - 40, n)
    ys = a + b * np.sin(2 * np.pi * f * xs / W + phase)
    return [(round(x), round(y)) for x, y in zip(xs, ys, strict=True)]


def _cable_mask(k: int) -> np.ndarray:
    mask = np.zeros((H, W), np.uint8)
    cv2.polylines(mask, [np.array(_curve(k, 200), np.int32)], False, 1, THICK)
    return mask


def _photo(k: int, path: Path) -> None:
    """A table top (the light falling off to the sides) with one dark cable on it."""
    yy, xx = np.mgrid[0:H, 0:W]
    light = 215 - 0.00025 * ((xx - W / 2) ** 2 + (yy - H / 2) ** 2)
    img = np.repeat(light[..., None], 3, axis=2)
    img[..., 0] -= 12  # a warm wooden tone (BGR)
    img[_cable_mask(k) > 0] = (38, 34, 30)
    cv2.imwrite(str(path), np.clip(img, 0, 255).astype(np.uint8))


def _rle(mask: np.ndarray) -> dict[str, Any]:
    """Uncompressed COCO RLE (column-major runs, starting with the zeros)."""
    flat = mask.flatten(order="F")
    edges = np.flatnonzero(np.diff(flat)) + 1
    runs = np.diff(np.concatenate([[0], edges, [flat.size]])).tolist()
    return {"size": [H, W], "counts": [0, *runs] if flat[0] else runs}


def _shot(page: Any, name: str, width: int = 1000, *, full_page: bool = False) -> None:
    """The page as it is now (the viewport) and a small palette copy for the docs."""
    SHOTS.mkdir(parents=True, exist_ok=True)
    (SHOTS / "small").mkdir(exist_ok=True)
    full = SHOTS / f"{name}.png"
    page.evaluate("document.querySelector('#toast').hidden = true")
    page.screenshot(path=str(full), full_page=full_page)
    img = Image.open(full).convert("RGB")
    img = img.resize((width, round(img.height * width / img.width)), Image.LANCZOS)
    img.quantize(colors=128, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE).save(
        SHOTS / "small" / f"{name}.png", optimize=True
    )


def _click_along(page: Any, points: list[tuple[int, int]]) -> None:
    """Clicks at image pixels `points` on the image view's canvas (fitted to the window)."""
    box = page.locator("#canvas").bounding_box()
    for u, v in points:
        page.mouse.click(
            box["x"] + (u + 0.5) * box["width"] / W, box["y"] + (v + 0.5) * box["height"] / H
        )


@pytest.mark.usefixtures("worker")
def test_label_your_first_dataset_in_the_browser(  # noqa: PLR0915
    page: Any, server: Any, tmp_path: Path
) -> None:
    name = f"ana-{uuid.uuid4().hex[:4]}"
    _api(server, "POST", "/users", json={"name": name, "role": "admin", "password": PASSWORD})
    console: list[str] = []
    page.on("console", lambda m: m.type == "error" and console.append(m.text))
    page.set_viewport_size({"width": 1280, "height": 860})

    # 1. sign in with a user name and password
    page.goto(server.url + "/")
    page.wait_for_selector("[data-page='login']")
    page.fill("#login-name", name)
    page.fill("#login-password", PASSWORD)
    _shot(page, "01-sign-in")
    page.click("#password-login-btn")
    page.wait_for_selector("#view > [data-page='projects']")

    # 2. create a project
    page.fill("#project-name", f"cables-{uuid.uuid4().hex[:4]}")
    page.fill("#project-categories", "cable")
    page.fill("#project-description", "my first dataset")
    _shot(page, "02-projects")
    page.click("#project-create")
    page.wait_for_selector("#view > [data-page='project'] #upload-form")
    pid = int(page.url.rsplit("/", 1)[1])

    # 3. the set-up page: cameras, calibration, trajectory, recordings, 3D instances
    page.click("#project-setup")
    page.wait_for_selector("#view > [data-page='setup'][data-ready='1']")
    _shot(page, "03-setup")
    page.goto(f"{server.url}/#/p/{pid}")
    page.wait_for_selector("#view > [data-page='project'] #upload-form")

    # 4. upload the photos
    files = []
    for k in range(len(CABLES)):
        files.append(tmp_path / f"bench-{k}.png")
        _photo(k, files[-1])
    page.set_input_files("#upload-files", [str(f) for f in files])
    page.click("#upload-btn")
    page.wait_for_function(
        "document.querySelectorAll('#image-grid .thumb img[src^=\"blob:\"]').length === 3"
    )
    assert "Uploaded 3 images" in page.inner_text("#upload-status")
    _shot(page, "04-project")

    # 5. click along each cable, then Correct & save: the annotation and its mask at once
    iids = [
        int(x)
        for x in page.locator("#image-grid .thumb").evaluate_all(
            "els => els.map((e) => e.dataset.id)"
        )
    ]
    by_name = {
        im["file_name"]: im["id"] for im in _api(server, "GET", f"/projects/{pid}/images")["items"]
    }
    for k in range(len(CABLES)):
        iid = by_name[f"bench-{k}.png"]
        assert iid in iids
        page.goto(f"{server.url}/#/p/{pid}/i/{iid}")
        page.wait_for_selector("[data-page='image'] #canvas[data-ready='1']")
        _click_along(page, _curve(k, CLICKS))
        assert page.get_attribute("#canvas", "data-points") == str(CLICKS)
        page.select_option("#correct-method", "none")
        page.eval_on_selector(
            "#width",
            "(el, w) => { el.value = w; el.dispatchEvent(new Event('input', {bubbles: true})); }",
            THICK,
        )
        if k == 0:
            _shot(page, "05-clicks")
        page.click("#correct-save")
        page.wait_for_function(
            "document.querySelector('#canvas').dataset.savedMask !== undefined"
            " || !document.querySelector('#banner').hidden",
            timeout=60000,
        )
        assert page.locator("#banner").is_hidden(), page.inner_text("#banner-text")
        if k == 0:
            _shot(page, "06-saved")

    # 6. the label job over the whole project, its bar to 100 %
    page.goto(f"{server.url}/#/p/{pid}")
    page.wait_for_selector("#view > [data-page='project'] #job-form")
    page.select_option("#job-correction", "none")
    page.click("#job-run")
    page.wait_for_selector("#job-box[data-status='succeeded']", timeout=90000)
    assert page.inner_text("#job-progress").startswith("100")
    page.wait_for_function(
        "document.querySelectorAll('#image-grid .thumb img[src^=\"blob:\"]').length === 3"
    )
    _shot(page, "07-label-job")

    # 7. review the machine's masks, lowest score first: A accepts (and moves on)
    page.click("#project-review")
    page.wait_for_selector("#view > [data-page='review']")
    page.wait_for_function(
        "[...document.querySelectorAll('#review-grid canvas')]"
        ".filter((c) => c.dataset.drawn === '1').length === 3"
    )
    ids = page.locator(".review-tile").evaluate_all("els => els.map((e) => e.dataset.id)")
    assert len(ids) == 3
    for tid in ids:
        page.wait_for_selector(f"#review-grid[data-selected='{tid}']")
        page.keyboard.press("a")
        page.wait_for_selector(f".review-tile[data-id='{tid}'][data-review='accepted']")
    _shot(page, "08-review")
    page.click("#review-back")
    page.wait_for_selector("#view > [data-page='project'] #project-evaluation")

    # 8. ground truth and evaluation
    gt: dict[str, Any] = {
        "images": [],
        "annotations": [],
        "categories": [{"id": 1, "name": "cable"}],
    }
    for k in range(len(CABLES)):
        gt["images"].append({"id": k + 1, "file_name": f"bench-{k}.png", "width": W, "height": H})
        gt["annotations"].append(
            {"id": k + 1, "image_id": k + 1, "category_id": 1, "segmentation": _rle(_cable_mask(k))}
        )
    gt_file = tmp_path / "ground_truth.json"
    gt_file.write_text(json.dumps(gt))
    page.click("#project-evaluation")
    page.wait_for_selector("#view > [data-page='evaluation'] #gt-form")
    page.set_input_files("#gt-file", str(gt_file))
    page.click("#gt-upload")
    page.wait_for_function("document.querySelector('#gt-status').textContent.startsWith('Saved')")
    page.click("#eval-run")
    page.wait_for_selector("#eval-box[data-status='succeeded']", timeout=60000)
    page.wait_for_selector("#eval-results:not([hidden]) #eval-hist-instances")
    mean = float(page.inner_text("#eval-mean"))
    assert 0.5 < mean <= 1.0  # masks drawn from the clicks at the cable's own width
    assert page.locator("#eval-sources tr[data-source='annotation']").count() == 1
    _shot(page, "09-evaluation", full_page=True)

    # 9. download the dataset as COCO
    page.click("#eval-back")
    page.wait_for_selector("#view > [data-page='project'] #export-coco")
    with page.expect_download() as dl:
        page.click("#export-coco")
    coco_path = tmp_path / "coco.json"
    dl.value.save_as(str(coco_path))
    from pycocotools.coco import COCO

    coco = COCO(str(coco_path))
    assert len(coco.getImgIds()) == 3 and len(coco.getAnnIds()) == 3
    for ann in coco.loadAnns(coco.getAnnIds()):
        assert coco.annToMask(ann).sum() > 0

    # 10. beyond labelling: planning a manipulation from the masks (the top bar's Planning)
    page.click("#planning-link")
    page.wait_for_selector("[data-page='planning'] #pl-sessions[data-count]")
    _shot(page, "10-planning")

    assert not page.errors, page.errors
    assert not console, console
