"""A lost connection in the web app (issue 33, Errors): a banner says the server cannot be
reached and that the app retries, a write that is not repeated by itself says it may not have
been saved, an idempotent one (the ground-truth PUT) waits and goes through when the server is
back, and the banner clears by itself. The API is cut off with Playwright's route.abort."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import httpx
import pytest

pytestmark = [pytest.mark.browser]

SCREENSHOTS = Path(__file__).resolve().parents[2] / "var" / "screenshots"
CUT = "**/api/v1/**"


def _api(server: Any, method: str, path: str, **kw: Any) -> Any:
    r = httpx.request(method, server.url + "/api/v1" + path, headers=server.admin, timeout=30, **kw)
    assert r.status_code < 400, r.text
    return r.json() if r.content else None


def _shot(page: Any, tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    page.screenshot(path=str(path), full_page=True)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, SCREENSHOTS / name)


def _console(page: Any, expected: tuple[str, ...]) -> list[str]:
    """Console errors from now on, but for those that contain one of `expected` (the browser's
    note of a request the test cuts off, and the app's own report of it)."""
    errors: list[str] = []
    page.on(
        "console",
        lambda m: (
            m.type == "error" and not any(e in m.text for e in expected) and errors.append(m.text)
        ),
    )
    return errors


def _open_evaluation(page: Any, server: Any, name: str) -> int:
    pid = _api(server, "POST", "/projects", json={"name": name, "categories": ["cable"]})["id"]
    page.goto(server.url + "/")
    page.evaluate(f"localStorage.setItem('dlolab.token', '{server.token}')")
    page.goto(f"{server.url}/#/p/{pid}/evaluation")
    page.wait_for_function(
        "document.querySelector('#gt-status')?.textContent.includes('Upload the ground truth')"
    )
    return pid


def test_lost_connection_is_said_retried_and_cleared(
    page: Any, server: Any, tmp_path: Path
) -> None:
    pid = _open_evaluation(page, server, "conn-lost")
    console = _console(page, ("net::ERR_INTERNET_DISCONNECTED", "Network error:"))
    attempts: list[str] = []

    def cut(route: Any) -> None:
        attempts.append(f"{route.request.method} {route.request.url}")
        route.abort("internetdisconnected")

    page.route(CUT, cut)
    assert page.locator("#connection").is_hidden()

    # a POST is not repeated by itself: the app says the job may not have started
    page.click("#eval-run")
    page.wait_for_selector("#connection:not([hidden])")
    page.wait_for_selector("#banner:not([hidden])")
    words = page.inner_text("#banner-text")
    assert "could not reach the server" in words and "may not have been saved" in words
    assert "not repeated by itself" in words
    assert "Connection lost" in page.inner_text("#connection-text")
    assert "the server cannot be reached. Retrying" in page.inner_text("#connection-text")
    assert page.get_attribute("#connection", "data-writes") == "0"  # the POST was not held
    assert not page.locator("#eval-run").is_disabled()

    # a PUT (the ground truth) is retried until the server answers
    gt = {
        "images": [],
        "categories": [{"id": 1, "name": "cable"}],
        "annotations": [],
    }
    gt_file = tmp_path / "gt.json"
    gt_file.write_text(json.dumps(gt))
    page.set_input_files("#gt-file", str(gt_file))
    page.click("#gt-upload")

    def puts() -> list[str]:
        return [a for a in attempts if a.startswith("PUT ") and "/ground-truth" in a]

    for _ in range(100):  # (up to 10 s: the backoff waits 0.5 s, then 1 s)
        if len(puts()) >= 2:
            break
        page.wait_for_timeout(100)
    assert len(puts()) >= 2, attempts  # tried again, not given up
    assert page.inner_text("#gt-status").startswith("Uploading gt.json")
    assert page.locator("#gt-upload").is_disabled()  # still at work, not failed
    page.wait_for_selector("#connection[data-writes='1']")
    assert "1 change waits to be sent: it is saved once the server answers" in page.inner_text(
        "#connection-text"
    )
    _shot(page, tmp_path, "connection_lost.png")

    # the server is back: the upload goes through, the banner clears by itself
    page.unroute(CUT)
    page.wait_for_function(
        "document.querySelector('#gt-status').textContent.startsWith('Saved')", timeout=20000
    )
    page.wait_for_selector("#connection", state="hidden", timeout=20000)
    assert "0 DLOs in 0 images" in page.inner_text("#gt-status")
    assert page.get_attribute("#connection", "data-writes") == "0"
    # the POST made while the server was cut off never reached it
    assert _api(server, "GET", f"/projects/{pid}/jobs?kind=evaluate")["total"] == 0
    assert not page.errors, page.errors
    assert not console, console


def test_unavailable_server_is_retried_after_retry_after(page: Any, server: Any) -> None:
    """Two 503 answers with Retry-After: 1 to a page's read: the banner names the 503, the read
    is tried again and the page shows when the server answers."""
    pid = _api(server, "POST", "/projects", json={"name": "conn-503", "categories": ["cable"]})[
        "id"
    ]
    page.goto(server.url + "/")
    page.evaluate(f"localStorage.setItem('dlolab.token', '{server.token}')")
    page.goto(f"{server.url}/#/")
    page.wait_for_selector("#view > [data-page='projects']")
    console = _console(page, ("status of 503",))
    answered: list[int] = []

    def busy(route: Any) -> None:
        if len(answered) < 2:
            answered.append(503)
            route.fulfill(status=503, headers={"Retry-After": "1"}, body='{"detail":"busy"}')
        else:
            route.continue_()

    page.route(f"**/api/v1/projects/{pid}", busy)
    page.goto(f"{server.url}/#/p/{pid}")
    page.wait_for_selector("#connection:not([hidden])")
    assert "the server answers 503" in page.inner_text("#connection-text")
    page.wait_for_function(
        "document.querySelector('#project-title').textContent === 'conn-503'", timeout=20000
    )
    page.wait_for_selector("#connection", state="hidden")
    assert answered == [503, 503]
    assert page.locator("#banner").is_hidden()
    assert not page.errors, page.errors
    assert not console, console


def test_leaving_with_a_change_waiting_asks_first(page: Any, server: Any, tmp_path: Path) -> None:
    """A change held back by a lost connection: closing the page asks first (beforeunload)."""
    _open_evaluation(page, server, "conn-leave")
    console = _console(page, ("net::ERR_INTERNET_DISCONNECTED",))
    page.route(CUT, lambda route: route.abort("internetdisconnected"))
    gt_file = tmp_path / "gt.json"
    gt_file.write_text(json.dumps({"images": [], "categories": [], "annotations": []}))
    page.set_input_files("#gt-file", str(gt_file))
    page.click("#gt-upload")
    page.wait_for_selector("#connection[data-writes='1']")
    with page.expect_event("dialog") as info:
        page.close(run_before_unload=True)
    assert info.value.type == "beforeunload"
    info.value.dismiss()  # stay: the page and its waiting change are still there
    assert not page.is_closed()
    assert page.get_attribute("#connection", "data-writes") == "1"
    assert not page.errors, page.errors
    assert not console, console
