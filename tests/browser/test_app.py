"""The annotators' browser app, driven in system Chromium against a live API and worker."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from pycocotools import mask as mask_utils

# The worker starts with the first test so its imports overlap the other tests.
pytestmark = [pytest.mark.browser, pytest.mark.usefixtures("worker")]

W, H = 320, 240
LINE = ((40, 60), (280, 180))  # the dark line's end points, px
SHOTS = Path("/tmp")


def _line_points(n: int) -> list[tuple[float, float]]:
    (u0, v0), (u1, v1) = LINE
    return [(u0 + (u1 - u0) * t, v0 + (v1 - v0) * t) for t in np.linspace(0.0, 1.0, n)]


def _png(path: Path) -> Path:
    img = np.full((H, W, 3), 225, np.uint8)
    cv2.line(img, LINE[0], LINE[1], (35, 30, 30), 5, cv2.LINE_AA)
    assert cv2.imwrite(str(path), img)
    return path


def _login(page: Any, url: str, token: str) -> None:
    page.goto(url + "/")
    page.fill("#token-input", token)
    page.click("#login-btn")


def _click_image(page: Any, u: float, v: float) -> None:
    """Click the canvas at image pixel (u, v) (centre of the top-left pixel = (0, 0))."""
    box = page.locator("#canvas").bounding_box()
    page.mouse.click(
        box["x"] + (u + 0.5) * box["width"] / W, box["y"] + (v + 0.5) * box["height"] / H
    )


def _new_project(page: Any, name: str, categories: str = "cable, rope") -> int:
    page.goto(page.url.split("#")[0] + "#/")
    page.fill("#project-name", name)
    page.fill("#project-categories", categories)
    page.click("#project-create")
    page.wait_for_url("**#/p/*")
    return int(page.url.rsplit("/", 1)[1])


def _upload(page: Any, tmp_path: Path) -> int:
    page.set_input_files("#upload-files", str(_png(tmp_path / "line.png")))
    page.click("#upload-btn")
    page.wait_for_selector("#image-grid .thumb img[src^='blob:']")
    return int(page.locator("#image-grid .thumb").first.get_attribute("data-id"))


def _api(server: Any, method: str, path: str, **kw: Any) -> Any:
    r = httpx.request(method, server.url + "/api/v1" + path, headers=server.admin, timeout=30, **kw)
    assert r.status_code < 400, r.text
    return r.json() if r.content else None


def test_login_errors_and_validation_banner(page: Any, server: Any) -> None:
    """A wrong token shows the 401 detail; a 422 list detail is shown as loc: msg."""
    _login(page, server.url, "not-a-token")
    banner = page.locator("#banner")
    banner.wait_for(state="visible")
    assert "401" in banner.inner_text() and "invalid token" in banner.inner_text()
    assert page.locator("#token-input").is_visible()

    page.fill("#token-input", server.token)
    page.click("#login-btn")
    page.wait_for_selector("#project-form")
    assert page.locator("#whoami").is_visible()
    assert page.evaluate("localStorage.getItem('dlolab.token')") == server.token

    page.fill("#project-name", "dupes")
    page.fill("#project-categories", "cable, cable")
    page.click("#project-create")
    page.wait_for_function(
        "!document.querySelector('#banner').hidden && "
        "document.querySelector('#banner-text').textContent.includes('unique')"
    )
    text = page.locator("#banner-text").inner_text()
    assert "422" in text and "categories" in text
    assert not page.errors


def test_rle_decoder_matches_pycocotools(page: Any, server: Any) -> None:
    """The page's compressed-RLE decoder gives pycocotools' masks, its encoder the same strings."""
    page.goto(server.url + "/")
    rng = np.random.default_rng(3)
    cases = []
    for h, w, p in [(7, 5, 0.5), (40, 31, 0.1), (64, 80, 0.9), (120, 200, 0.003), (1, 1, 1.0)]:
        m = (rng.random((h, w)) < p).astype(np.uint8)
        cases.append(m)
    big = np.zeros((300, 400), np.uint8)
    cv2.line(big, (10, 290), (390, 5), 1, 9)  # long runs: multi-chunk counts and negative deltas
    big[:, 350:] = 1
    cases += [big, np.zeros((50, 60), np.uint8), np.ones((50, 60), np.uint8)]
    rles = []
    for m in cases:
        rle = mask_utils.encode(np.asfortranarray(m))
        rles.append(
            {"size": [int(x) for x in rle["size"]], "counts": rle["counts"].decode("ascii")}
        )
    out = page.evaluate(
        """async (rles) => {
        const rle = await import('/rle.js');
        return rles.map((r) => ({
            mask: Array.from(rle.decodeRleRowMajor(r)),
            colmajor: Array.from(rle.decodeRle(r)),
            again: rle.countsToString(rle.countsFromString(r.counts)),
        }));
    }""",
        rles,
    )
    for m, rle, got in zip(cases, rles, out, strict=True):
        expected = mask_utils.decode({"size": rle["size"], "counts": rle["counts"].encode()})
        np.testing.assert_array_equal(np.array(got["mask"], np.uint8).reshape(m.shape), expected)
        np.testing.assert_array_equal(
            np.array(got["colmajor"], np.uint8), expected.ravel(order="F")
        )
        assert got["again"] == rle["counts"]


def test_display_to_image_mapping(page: Any, server: Any) -> None:
    """Display positions map to stored-image pixels with the top-left pixel centre at (0, 0)."""
    page.goto(server.url + "/")
    got = page.evaluate("""async () => {
        const g = await import('/geometry.js');
        // a 100x50 image shown at 400x200 CSS px (4x) and at 25x12.5 (1/4x)
        const f = g.displayToImage;
        return [f(2, 2, 400, 200, 100, 50), f(0, 0, 400, 200, 100, 50),
                f(398, 198, 400, 200, 100, 50), f(12.5, 6.25, 25, 12.5, 100, 50),
                g.imageToCanvas(0, 0)];
    }""")
    np.testing.assert_allclose(got, [[0, 0], [-0.5, -0.5], [99, 49], [49.5, 24.5], [0.5, 0.5]])


# one user journey, step by step: splitting it would hide the order the UI must allow
def test_annotate_label_and_overlay(  # noqa: PLR0915
    page: Any, server: Any, worker: Any, tmp_path: Path
) -> None:
    """Log in, create a project, upload, click a DLO, save it, label it, and see the mask drawn."""
    _login(page, server.url, server.token)
    page.wait_for_selector("#project-form")
    pid = _new_project(page, "browser-flow")
    page.wait_for_selector("#project-stats .stat")
    iid = _upload(page, tmp_path)
    assert page.locator("#stat-images b").inner_text() == "1"

    page.click(f"#image-grid .thumb[data-id='{iid}']")
    page.wait_for_selector("#canvas[data-ready='1']")
    assert page.locator("#category option").all_inner_texts() == ["cable", "rope"]
    page.select_option("#category", "rope")
    page.locator("#width").fill("9")
    clicks = _line_points(6)
    for u, v in clicks:
        _click_image(page, u, v)
    _click_image(page, 10, 10)  # a stray click, taken back with Backspace
    page.locator("#canvas").focus()
    assert page.locator("#point-count").inner_text() == "7"
    page.keyboard.press("Backspace")
    assert page.locator("#point-count").inner_text() == "6"
    page.screenshot(path=str(SHOTS / "dlolab_clicking.png"))
    page.keyboard.press("Enter")
    page.wait_for_selector("#annotation-list li.annotation-item")
    assert page.locator("#point-count").inner_text() == "0"

    anns = _api(server, "GET", f"/projects/{pid}/images/{iid}/annotations")["items"]
    assert len(anns) == 1
    ann = anns[0]
    assert ann["category"] == "rope" and ann["width_px"] == 9
    # Clicks land on the stored image's pixel coordinates under the display scaling.
    np.testing.assert_allclose(np.array(ann["points"]), np.array(clicks), atol=0.5)

    # Esc clears unsaved points.
    _click_image(page, 100, 100)
    page.keyboard.press("Escape")
    assert page.locator("#point-count").inner_text() == "0"

    # Label job with no correction: progress bar to done.
    page.click(f".crumbs a[href='#/p/{pid}']")
    page.wait_for_selector("#job-form")
    page.select_option("#job-correction", "none")
    page.click("#job-run")
    try:
        page.wait_for_selector(
            "#job-box[data-status='succeeded'], #job-box[data-status='failed']", timeout=150000
        )
    except Exception as exc:  # noqa: BLE001 - say what the job and the worker were doing
        job_id = page.locator("#job-box").get_attribute("data-job-id")
        job = _api(server, "GET", f"/jobs/{job_id}")
        alive = "running" if worker.poll() is None else f"exited {worker.returncode}"
        log = server.worker_log.read_text(errors="replace")[-3000:]
        raise AssertionError(
            f"label job not done in the page: {job}; worker {alive}:\n{log}"
        ) from exc
    assert page.locator("#job-box").get_attribute("data-status") == "succeeded", page.locator(
        "#job-error"
    ).inner_text()
    assert page.locator("#job-bar").evaluate("e => e.style.width") == "100%"
    page.wait_for_selector("#image-grid .thumb img[src^='blob:']")
    assert page.locator("#stat-annotations b").inner_text() == "1"
    page.screenshot(path=str(SHOTS / "dlolab_project.png"), full_page=True)

    with page.expect_download() as dl:
        page.click("#export-coco")
    coco = json.loads(Path(dl.value.path()).read_text())
    assert len(coco["annotations"]) == 1 and coco["annotations"][0]["image_id"] == iid
    with page.expect_download() as dl:  # the zip, streamed from its temporary file
        page.click("#export-zip")
    with zipfile.ZipFile(dl.value.path()) as zf:
        assert json.loads(zf.read("annotations.json"))["annotations"] == coco["annotations"]
        assert sum(n.startswith("images/") for n in zf.namelist()) == len(coco["images"])

    # The mask is drawn over the image.
    page.click(f"#image-grid .thumb[data-id='{iid}']")
    page.wait_for_selector("#canvas[data-ready='1'][data-masks='1']")
    masks = _api(server, "GET", f"/projects/{pid}/images/{iid}/masks")
    assert len(masks) == 1
    expected = mask_utils.decode(
        {"size": masks[0]["rle"]["size"], "counts": masks[0]["rle"]["counts"].encode()}
    ).astype(bool)
    assert expected.sum() > 500

    def canvas_rgb() -> np.ndarray:
        data = page.evaluate("""() => {
            const c = document.querySelector('#canvas');
            return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data);
        }""")
        return np.array(data, np.int16).reshape(H, W, 4)[..., :3]

    page.uncheck("#show-annotations")
    page.fill("#opacity", "60")
    with_masks = canvas_rgb()
    page.uncheck("#show-masks")
    without = canvas_rgb()
    changed = np.abs(with_masks - without).max(axis=2) > 20
    assert changed[expected].mean() > 0.95  # drawn where the mask is...
    assert changed[~expected].mean() < 0.001  # ...and nowhere else
    page.check("#show-masks")
    page.check("#show-annotations")
    page.screenshot(path=str(SHOTS / "dlolab_image_view.png"), full_page=True)

    # Deleting the annotation removes it (and its mask) in the page and in the API.
    page.click("#annotation-list .delete-annotation")
    page.wait_for_selector("#annotation-empty", state="visible")
    assert _api(server, "GET", f"/projects/{pid}/images/{iid}/annotations")["total"] == 0
    assert not page.errors, page.errors


def test_correct_draws_mask_and_centreline(page: Any, server: Any, tmp_path: Path) -> None:
    """Correct sends the clicks and draws the returned mask and corrected centreline."""
    _login(page, server.url, server.token)
    page.wait_for_selector("#project-form")
    pid = _new_project(page, "browser-correct", "cable")
    iid = _upload(page, tmp_path)
    page.goto(f"{server.url}/#/p/{pid}/i/{iid}")
    page.wait_for_selector("#canvas[data-ready='1']")
    for u, v in _line_points(5):
        _click_image(page, u, v + 3)  # a little off the line: the corrector may pull it back
    assert page.locator("#correct-method").input_value() == "cnn"  # the default
    page.click("#correct")
    page.wait_for_function(
        "document.querySelector('#canvas').dataset.correction !== undefined"
        " || !document.querySelector('#banner').hidden",
        timeout=60000,
    )
    assert page.locator("#banner").is_hidden(), page.locator("#banner-text").inner_text()
    assert int(page.locator("#canvas").get_attribute("data-correction")) >= 1
    res = page.evaluate("() => window.dlolab.state.imageView.correction")
    assert res["masks"][0]["rle"]["size"] == [H, W]
    assert len(res["masks"][0]["points"]) >= 2
    info = page.locator("#correct-info").inner_text()
    assert "1 mask(s)" in info and f"model {res['model'] or 'none'}" in info
    page.screenshot(path=str(SHOTS / "dlolab_correct.png"), full_page=True)
    page.set_viewport_size({"width": 420, "height": 860})  # a phone: one column, canvas fits
    page.wait_for_timeout(100)
    box = page.locator("#canvas").bounding_box()
    assert box["width"] <= 420 and abs(box["width"] / box["height"] - W / H) < 0.02
    assert page.evaluate("document.documentElement.scrollWidth") <= 420  # no sideways scrolling
    page.screenshot(path=str(SHOTS / "dlolab_narrow.png"), full_page=True)
    assert not page.errors, page.errors


def test_exif_tagged_photo_is_shown_as_stored(
    page: Any, server: Any, tmp_path: Path, exif_jpeg: Any
) -> None:
    """A phone photo tagged 'turn 90 degrees' (6) is drawn as stored: the canvas shows the
    image's own pixel grid, where its clicks and masks are (the contract's coordinates)."""
    img = np.zeros((H, W, 3), np.uint8)
    img[:, : W // 2] = 255  # white left half, black right half
    img[:40] = 128  # a grey top band
    path = tmp_path / "phone.jpg"
    path.write_bytes(exif_jpeg(img, 6))
    _login(page, server.url, server.token)
    page.wait_for_selector("#project-form")
    pid = _new_project(page, "browser-exif", "cable")
    page.set_input_files("#upload-files", str(path))
    page.click("#upload-btn")
    page.wait_for_selector("#image-grid .thumb img[src^='blob:']")
    iid = int(page.locator("#image-grid .thumb").first.get_attribute("data-id"))
    page.goto(f"{server.url}/#/p/{pid}/i/{iid}")
    page.wait_for_selector("#canvas[data-ready='1']")
    w, h, data = page.evaluate("""() => {
        const c = document.querySelector('#canvas');
        return [c.width, c.height,
                Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data)];
    }""")
    assert (w, h) == (W, H)
    rgb = np.array(data, np.int16).reshape(H, W, 4)[..., :3]
    assert np.abs(rgb - img[..., ::-1]).mean() < 6  # as stored, not turned
    assert not page.errors, page.errors
