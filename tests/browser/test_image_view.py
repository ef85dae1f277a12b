"""The image view: zoom and pan with the contract's pixel coordinates at every zoom, point
editing with undo and redo, and the keyboard sheet, in system Chromium against a live API."""

from __future__ import annotations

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
# The image pixel coordinates under a page position, from the view's own state.
UNDER = """([x, y]) => {
    const w = document.querySelector('#viewport').getBoundingClientRect();
    const s = window.dlolab.state.imageView.view;
    return [(x - w.left - s.tx) / s.k - 0.5, (y - w.top - s.ty) / s.k - 0.5]; }"""


def _api(server: Any, method: str, path: str, **kw: Any) -> Any:
    r = httpx.request(method, server.url + "/api/v1" + path, headers=server.admin, timeout=30, **kw)
    assert r.status_code < 400, r.text
    return r.json() if r.content else None


def _image(tmp_path: Path, name: str) -> Path:
    """A 320 x 240 grey image with a dark diagonal line and a checker in the top-left corner."""
    img = np.full((H, W, 3), 225, np.uint8)
    cv2.line(img, (40, 60), (280, 180), (35, 30, 30), 5, cv2.LINE_AA)
    img[:8, :8] = np.indices((8, 8)).sum(axis=0)[..., None] % 2 * 255
    path = tmp_path / name
    assert cv2.imwrite(str(path), img)
    return path


def _project(server: Any, tmp_path: Path, name: str, n_images: int = 1) -> tuple[int, list[int]]:
    pid = _api(server, "POST", "/projects", json={"name": name, "categories": ["cable"]})["id"]
    iids = []
    for i in range(n_images):
        with _image(tmp_path, f"{name}-{i}.png").open("rb") as f:
            iids.append(
                _api(server, "POST", f"/projects/{pid}/images", files={"file": (f"{i}.png", f)})[
                    "id"
                ]
            )
    return pid, iids


def _open(page: Any, server: Any, pid: int, iid: int) -> None:
    """Sign in with the admin token and open the image view; console errors are collected."""
    page.console_errors = []
    page.on("console", lambda m: m.type == "error" and page.console_errors.append(m.text))
    page.goto(server.url + "/")
    page.evaluate(f"localStorage.setItem('dlolab.token', '{server.token}')")
    page.goto(f"{server.url}/#/p/{pid}/i/{iid}")
    page.wait_for_selector("[data-page='image'] #canvas[data-ready='1']")


def _screen(page: Any, u: float, v: float) -> tuple[float, float]:
    """Page position of image pixel coordinates (u, v) on the (transformed) image canvas."""
    box = page.locator("#canvas").bounding_box()
    return box["x"] + (u + 0.5) * box["width"] / W, box["y"] + (v + 0.5) * box["height"] / H


def _click(page: Any, u: float, v: float, **kw: Any) -> None:
    page.mouse.click(*_screen(page, u, v), **kw)


def _points(page: Any) -> list[list[float]]:
    return page.evaluate("() => window.dlolab.state.imageView.points")


def _shot(page: Any, tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    page.screenshot(path=str(path), full_page=True)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, SCREENSHOTS / name)


def test_viewport_math(page: Any, server: Any) -> None:
    """viewport.js: the pixel centre convention, round trips, zoom about a fixed point, fit."""
    page.goto(server.url + "/")
    got = page.evaluate("""async () => {
        const vp = await import('/viewport.js');
        const v4 = {k: 4, tx: 0, ty: 0};
        const v = {k: 2.5, tx: 13.25, ty: -7.5};
        const z = vp.zoomTo(v, 8, 100.5, 60.25);
        const rt = [];
        for (const [u, w] of [[0, 0], [-0.5, -0.5], [319.5, 239.5], [17.3, 101.9]]) {
            rt.push(vp.screenToImage(z, ...vp.imageToScreen(z, u, w)));
        }
        return {
            corner: vp.imageToScreen(v4, -0.5, -0.5), centre: vp.screenToImage(v4, 2, 2),
            last: vp.screenToImage(v4, 398, 198),
            fixedBefore: vp.screenToImage(v, 100.5, 60.25),
            fixedAfter: vp.screenToImage(z, 100.5, 60.25), k: z.k, rt,
            fit: vp.fitView(100, 50, 400, 400), fitWide: vp.fitView(100, 50, 1000, 100),
            pan: vp.panBy(v, 3, -4), clamp: [vp.clampZoom(1e-9), vp.clampZoom(1e9)],
            centred: vp.screenToImage(vp.centreOn(8, 160, 120, 500, 300), 500, 300),
            hit: vp.hitPoint(v4, [[0, 0], [10, 10]], 43, 41, 8),
            miss: vp.hitPoint(v4, [[0, 0], [10, 10]], 200, 200, 8),
            seg: vp.nearestSegment([[0, 0], [10, 0], [10, 10]], 11, 6),
        };
    }""")
    np.testing.assert_allclose(got["corner"], [0, 0])
    np.testing.assert_allclose(got["centre"], [0, 0])
    np.testing.assert_allclose(got["last"], [99, 49])
    np.testing.assert_allclose(got["fixedAfter"], got["fixedBefore"], atol=1e-9)
    assert got["k"] == 8
    np.testing.assert_allclose(
        got["rt"], [[0, 0], [-0.5, -0.5], [319.5, 239.5], [17.3, 101.9]], atol=1e-9
    )
    assert got["fit"] == {"k": 4, "tx": 0, "ty": 100}
    assert got["fitWide"] == {"k": 2, "tx": 400, "ty": 0}
    assert got["pan"] == {"k": 2.5, "tx": 16.25, "ty": -11.5}
    assert got["clamp"][0] > 0 and got["clamp"][1] < 1e9
    np.testing.assert_allclose(got["centred"], [160, 120], atol=1e-9)
    assert got["hit"] == 1 and got["miss"] == -1
    assert got["seg"] == {"index": 1, "distance": 1}


def test_clicks_store_exact_pixels_at_every_zoom(page: Any, server: Any, tmp_path: Path) -> None:
    """At zooms 1, 2.5 and 8 and after a pan, clicks at known pixels are stored as those pixel
    coordinates (no half-pixel drift), and the canvas is the image at its own resolution."""
    pid, (iid,) = _project(server, tmp_path, "view-zoom")
    _open(page, server, pid, iid)
    assert page.locator("#canvas").evaluate("c => [c.width, c.height]") == [W, H]
    cases = {
        1: [(0, 0), (10, 20), (100, 50), (200, 130), (319, 239)],
        2.5: [(120, 100), (130, 105), (140.5, 110.25), (160, 120), (199, 139)],
        8: [(150, 110), (155, 112), (160, 120), (165.25, 118.75), (170, 125)],
    }
    expected = []
    for k, targets in cases.items():
        page.evaluate(f"() => window.dlolab.state.imageView.centreOn({k}, 160, 120)")
        assert float(page.locator("#viewport").get_attribute("data-zoom")) == k
        for u, v in targets:
            _click(page, u, v)
        np.testing.assert_allclose(_points(page), targets, atol=1e-6)
        if k == 8:
            _shot(page, tmp_path, "image_view_zoom8.png")
        page.keyboard.press("Enter")
        saved = len(expected) + 1
        page.wait_for_function(
            f"document.querySelector('#canvas').dataset.annotations === '{saved}'"
        )
        expected.append(targets)

    # Pan with the middle button (and with Alt + drag), then click again.
    view0 = page.evaluate("() => window.dlolab.state.imageView.view")
    x, y = _screen(page, 160, 120)
    page.mouse.move(x, y)
    page.mouse.down(button="middle")
    page.mouse.move(x + 20, y - 10, steps=3)
    page.mouse.move(x + 37, y - 23, steps=3)
    page.mouse.up(button="middle")
    page.keyboard.down("Alt")
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x - 10, y + 6, steps=4)
    page.mouse.up()
    page.keyboard.up("Alt")
    view1 = page.evaluate("() => window.dlolab.state.imageView.view")
    assert view1["k"] == view0["k"]
    np.testing.assert_allclose(
        [view1["tx"] - view0["tx"], view1["ty"] - view0["ty"]], [27, -17], atol=1e-9
    )
    assert _points(page) == []  # panning adds no point
    targets = [(160, 120), (163, 121), (158.5, 117)]
    for u, v in targets:
        _click(page, u, v)
    np.testing.assert_allclose(_points(page), targets, atol=1e-6)
    page.keyboard.press("Enter")
    page.wait_for_function("document.querySelector('#canvas').dataset.annotations === '4'")
    expected.append(targets)

    anns = sorted(
        _api(server, "GET", f"/projects/{pid}/images/{iid}/annotations")["items"],
        key=lambda a: a["id"],
    )
    assert len(anns) == len(expected)
    for ann, targets in zip(anns, expected, strict=True):
        np.testing.assert_allclose(ann["points"], targets, atol=1e-6)

    # Wheel zoom keeps the image point under the cursor (a wheel event's position is whole
    # CSS px, so the cursor is put on one).
    x, y = (round(c) for c in _screen(page, 100, 80))
    page.mouse.move(x, y)
    before = page.evaluate(UNDER, [x, y])
    page.mouse.wheel(0, -300)
    page.wait_for_function(
        f"Number(document.querySelector('#viewport').dataset.zoom) > {view1['k']}"
    )
    np.testing.assert_allclose(page.evaluate(UNDER, [x, y]), before, atol=1e-6)
    np.testing.assert_allclose(before, [100, 80], atol=0.5 / view1["k"])
    # A trackpad pinch comes as a wheel with ctrlKey: it zooms in larger steps.
    k0 = float(page.locator("#viewport").get_attribute("data-zoom"))
    page.keyboard.down("Control")
    page.mouse.wheel(0, -50)
    page.keyboard.up("Control")
    page.wait_for_function(f"Number(document.querySelector('#viewport').dataset.zoom) > {k0}")
    k1 = float(page.locator("#viewport").get_attribute("data-zoom"))
    np.testing.assert_allclose(k1 / k0, np.exp(0.5), rtol=1e-6)

    page.click("#zoom-1")
    assert float(page.locator("#viewport").get_attribute("data-zoom")) == 1
    page.click("#zoom-fit")
    box = page.locator("#canvas").bounding_box()
    vbox = page.locator("#viewport").bounding_box()
    assert abs(box["width"] - vbox["width"]) < 1 or abs(box["height"] - vbox["height"]) < 1
    assert box["x"] >= vbox["x"] - 0.01 and box["y"] >= vbox["y"] - 0.01
    _shot(page, tmp_path, "image_view_fit.png")
    assert not page.errors, page.errors
    assert not page.console_errors, page.console_errors


def test_drag_insert_delete_undo_redo(page: Any, server: Any, tmp_path: Path) -> None:
    """Points: add, drag, insert on a segment, delete; undo and redo each."""
    pid, (iid,) = _project(server, tmp_path, "view-edit")
    _open(page, server, pid, iid)
    page.evaluate("() => window.dlolab.state.imageView.centreOn(2, 160, 120)")
    start = [(60, 70), (160, 120), (260, 170)]
    for u, v in start:
        _click(page, u, v)
    assert _points(page) == [list(p) for p in start]

    # Drag the middle point to (170, 100).
    page.mouse.move(*_screen(page, 160, 120))
    page.mouse.down()
    page.mouse.move(*_screen(page, 165, 110), steps=4)
    page.mouse.move(*_screen(page, 170, 100), steps=4)
    page.mouse.up()
    dragged = [[60, 70], [170, 100], [260, 170]]
    np.testing.assert_allclose(_points(page), dragged, atol=1e-6)
    # The overlay draws the point where it now is.
    x, y = _screen(page, 170, 100)
    rgba = page.evaluate(
        """([x, y]) => { const o = document.querySelector('#overlay');
        const r = o.getBoundingClientRect(); const d = o.width / r.width;
        return Array.from(o.getContext('2d').getImageData(
            Math.round((x - r.left) * d), Math.round((y - r.top) * d), 1, 1).data); }""",
        [x, y],
    )
    assert rgba[3] > 200, rgba
    _shot(page, tmp_path, "image_view_dragged.png")

    page.keyboard.press("Control+z")
    np.testing.assert_allclose(_points(page), start, atol=1e-6)
    page.keyboard.press("Control+Shift+z")
    np.testing.assert_allclose(_points(page), dragged, atol=1e-6)
    page.click("#undo")
    np.testing.assert_allclose(_points(page), start, atol=1e-6)
    page.keyboard.press("Control+y")
    np.testing.assert_allclose(_points(page), dragged, atol=1e-6)

    # Insert on the first segment with Shift + click.
    page.keyboard.down("Shift")
    _click(page, 115, 86)
    page.keyboard.up("Shift")
    inserted = [[60, 70], [115, 86], [170, 100], [260, 170]]
    np.testing.assert_allclose(_points(page), inserted, atol=1e-6)

    # Delete by right-click, and the selected point by Delete.
    _click(page, 170, 100, button="right")
    np.testing.assert_allclose(_points(page), [[60, 70], [115, 86], [260, 170]], atol=1e-6)
    _click(page, 60, 70)  # selects it (no new point)
    page.keyboard.press("Delete")
    np.testing.assert_allclose(_points(page), [[115, 86], [260, 170]], atol=1e-6)
    page.keyboard.press("Control+z")
    page.keyboard.press("Control+z")
    np.testing.assert_allclose(_points(page), inserted, atol=1e-6)
    page.click("#redo")
    np.testing.assert_allclose(_points(page), [[60, 70], [115, 86], [260, 170]], atol=1e-6)

    # A drag that grabs a point off its centre moves it by the pointer's motion (no jump).
    x, y = _screen(page, 260, 170)
    page.mouse.move(x + 3, y + 2)
    page.mouse.down()
    page.mouse.move(x + 13, y + 2, steps=3)
    page.mouse.move(x + 23, y - 8, steps=3)
    page.mouse.up()
    np.testing.assert_allclose(_points(page)[2], [270, 165], atol=1e-6)  # 20, -10 CSS px at 2x
    page.keyboard.press("Control+z")
    np.testing.assert_allclose(_points(page)[2], [260, 170], atol=1e-6)

    # A double-click inserts too (one edit).
    page.mouse.dblclick(*_screen(page, 190, 128))
    np.testing.assert_allclose(
        _points(page), [[60, 70], [115, 86], [190, 128], [260, 170]], atol=1e-6
    )
    page.keyboard.press("Control+z")
    np.testing.assert_allclose(_points(page), [[60, 70], [115, 86], [260, 170]], atol=1e-6)

    page.locator("#canvas").focus()
    page.keyboard.press("Enter")
    page.wait_for_function("document.querySelector('#canvas').dataset.annotations === '1'")
    (ann,) = _api(server, "GET", f"/projects/{pid}/images/{iid}/annotations")["items"]
    np.testing.assert_allclose(ann["points"], [[60, 70], [115, 86], [260, 170]], atol=1e-6)
    assert not page.errors, page.errors
    assert not page.console_errors, page.console_errors


def test_width_by_keys_and_slider_undo(page: Any, server: Any, tmp_path: Path) -> None:
    """[ and ] change the width by 1 px; keys and the slider are undoable edits, and saved."""
    pid, (iid,) = _project(server, tmp_path, "view-width")
    _open(page, server, pid, iid)
    _click(page, 60, 70)
    _click(page, 260, 170)
    assert page.locator("#width").input_value() == "8"
    page.keyboard.press("]")
    page.keyboard.press("]")
    page.keyboard.press("[")
    assert page.locator("#width").input_value() == "9"
    assert page.locator("#width-value").inner_text() == "9"
    page.keyboard.press("Control+z")
    assert page.locator("#width").input_value() == "10"
    page.keyboard.press("Control+y")
    assert page.locator("#width").input_value() == "9"
    page.locator("#width").fill("20")  # the slider: one edit
    page.keyboard.press("Control+z")
    assert page.locator("#width").input_value() == "9"
    assert page.locator("#width-value").inner_text() == "9"
    page.locator("#canvas").focus()

    page.keyboard.press("Enter")
    page.wait_for_function("document.querySelector('#canvas').dataset.annotations === '1'")
    (ann,) = _api(server, "GET", f"/projects/{pid}/images/{iid}/annotations")["items"]
    assert ann["width_px"] == 9
    np.testing.assert_allclose(ann["points"], [[60, 70], [260, 170]], atol=1e-6)
    assert not page.errors, page.errors
    assert not page.console_errors, page.console_errors


def test_keyboard_sheet_and_navigation(page: Any, server: Any, tmp_path: Path) -> None:
    """`?` opens the sheet of every shortcut; M toggles masks; N and P change images; F, 1."""
    pid, iids = _project(server, tmp_path, "view-keys", n_images=2)
    _open(page, server, pid, iids[0])
    page.keyboard.press("?")
    page.wait_for_selector("#help-sheet", state="visible")
    keys = page.locator("#shortcut-list dt").all_inner_texts()
    listed = ["Ctrl + Z", "[ and ]", "C", "M", "N or Page Down", "P or Page Up", "F", "1", "?"]
    for key in listed:
        assert key in keys, keys
    _shot(page, tmp_path, "image_view_shortcuts.png")
    page.keyboard.press("Escape")
    page.wait_for_selector("#help-sheet", state="hidden")

    assert page.locator("#show-masks").is_checked()
    page.keyboard.press("m")
    assert not page.locator("#show-masks").is_checked()
    page.keyboard.press("m")
    assert page.locator("#show-masks").is_checked()

    page.keyboard.press("1")
    assert float(page.locator("#viewport").get_attribute("data-zoom")) == 1
    page.keyboard.press("f")
    assert float(page.locator("#viewport").get_attribute("data-zoom")) > 1

    # Unsaved points are left behind only when the user says so.
    _click(page, 100, 100)
    page.once("dialog", lambda d: d.dismiss())
    page.keyboard.press("n")
    page.wait_for_timeout(200)
    assert page.url.endswith(f"#/p/{pid}/i/{iids[0]}") and len(_points(page)) == 1
    page.once("dialog", lambda d: d.accept())
    page.keyboard.press("n")
    page.wait_for_url(f"**#/p/{pid}/i/{iids[1]}")
    page.wait_for_selector("[data-page='image'] #canvas[data-ready='1']")
    page.keyboard.press("p")
    page.wait_for_url(f"**#/p/{pid}/i/{iids[0]}")
    page.wait_for_selector("[data-page='image'] #canvas[data-ready='1']")
    assert not page.errors, page.errors
    assert not page.console_errors, page.console_errors


def test_touch_pinch_zooms_about_the_fingers(browser: Any, server: Any, tmp_path: Path) -> None:
    """Two fingers spread to twice their distance zoom 2x about their midpoint; no point added."""
    pid, (iid,) = _project(server, tmp_path, "view-pinch")
    context = browser.new_context(viewport={"width": 1400, "height": 950}, has_touch=True)
    try:
        page = context.new_page()
        page.errors = []
        page.on("pageerror", lambda exc: page.errors.append(str(exc)))
        _open(page, server, pid, iid)
        k0 = float(page.locator("#viewport").get_attribute("data-zoom"))
        x, y = (round(c) for c in _screen(page, 160, 120))
        before = page.evaluate(UNDER, [x, y])
        cdp = context.new_cdp_session(page)

        def touch(kind: str, d: float) -> None:
            points = (
                []
                if kind == "touchEnd"
                else [{"x": x - d, "y": y, "id": 0}, {"x": x + d, "y": y, "id": 1}]
            )
            cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": points})

        touch("touchStart", 40)
        for d in (50, 60, 70, 80):
            touch("touchMove", d)
        touch("touchEnd", 0)
        k1 = float(page.locator("#viewport").get_attribute("data-zoom"))
        np.testing.assert_allclose(k1 / k0, 2, rtol=1e-6)
        np.testing.assert_allclose(page.evaluate(UNDER, [x, y]), before, atol=1e-6)
        assert _points(page) == []
        assert not page.errors, page.errors
        assert not page.console_errors, page.console_errors
    finally:
        context.close()
