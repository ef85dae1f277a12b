"""Signing in to the web app by user name and password, signing out (the sign-in's token is
revoked), and the admins' users panel, in system Chromium against a live API."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import httpx
import pytest

pytestmark = [pytest.mark.browser]

SHOTS = Path("/tmp")
API = "/api/v1"


def _api(server: Any, method: str, path: str, *, token: str | None = None, **kw: Any) -> Any:
    headers = {"Authorization": f"Bearer {token}"} if token else server.admin
    r = httpx.request(method, server.url + API + path, headers=headers, timeout=30, **kw)
    assert r.status_code < 400, r.text
    return r.json() if r.content else None


def _user(server: Any, prefix: str, password: str | None, role: str = "annotator") -> dict:
    body = {"name": f"{prefix}-{uuid.uuid4().hex[:6]}", "role": role}
    if password is not None:
        body["password"] = password
    return _api(server, "POST", "/users", json=body)


def _console_errors(page: Any, *expected: str) -> list[str]:
    """Console errors of the page, collected from now on, but for the browser's note of the
    expected 401 of a wrong sign-in and those that contain one of `expected` (the answer to a
    request the test makes fail on purpose, and the app's own report of it)."""
    errors: list[str] = []

    def note(msg: Any) -> None:
        if msg.type != "error":
            return
        text = f"{msg.text} ({msg.location.get('url')})"
        login_401 = (
            msg.text.startswith(
                "Failed to load resource: the server responded with a status of 401"
            )
            and f"{API}/auth/login" in text
        )
        if not login_401 and not any(e in text for e in expected):
            errors.append(text)

    page.on("console", note)
    return errors


def _sign_in(page: Any, url: str, name: str, password: str) -> None:
    page.goto(url + "/")
    page.fill("#login-name", name)
    page.fill("#login-password", password)
    page.click("#password-login-btn")


def test_a_wrong_password_shows_the_apis_words(page: Any, server: Any) -> None:
    """A wrong password and an unknown name show the same message; nothing is stored."""
    errors = _console_errors(page)
    user = _user(server, "web-wrong", "correct horse")
    _sign_in(page, server.url, user["name"], "not the password")
    error = page.locator("#login-error")
    error.wait_for(state="visible")
    assert error.inner_text() == "wrong user name or password"
    assert page.locator("#login-name").is_visible()
    assert page.evaluate("localStorage.getItem('dlolab.token')") is None
    page.screenshot(path=str(SHOTS / "dlolab_signin_wrong.png"))
    page.fill("#login-name", "nobody-" + uuid.uuid4().hex[:6])
    page.fill("#login-password", "whatever123")
    page.click("#password-login-btn")
    page.wait_for_function(
        "document.querySelector('#password-login-btn') && "
        "!document.querySelector('#password-login-btn').disabled"
    )
    assert error.inner_text() == "wrong user name or password"
    assert not page.errors and not errors, (page.errors, errors)


def test_sign_in_by_password_shows_projects_and_sign_out_revokes(page: Any, server: Any) -> None:
    """Name + password -> the user's projects; signing out revokes that sign-in's token."""
    errors = _console_errors(page)
    user = _user(server, "web-alice", "correct horse")
    project = _api(
        server, "POST", "/projects", token=user["token"], json={"name": f"{user['name']} cables"}
    )
    _sign_in(page, server.url, user["name"], "correct horse")
    page.wait_for_selector(f"#project-list .project-item[data-id='{project['id']}']")
    assert page.locator("#whoami").inner_text() == f"{user['name']} · annotator"
    assert page.locator("#users-link").is_hidden()  # not an admin
    token = page.evaluate("localStorage.getItem('dlolab.token')")
    assert token and token != user["token"]
    me = _api(server, "GET", "/users/me", token=token)
    assert me["id"] == user["id"]
    page.screenshot(path=str(SHOTS / "dlolab_signin_projects.png"))

    page.click("#logout")
    page.wait_for_selector("#password-form")
    assert page.evaluate("localStorage.getItem('dlolab.token')") is None
    assert page.evaluate("localStorage.getItem('dlolab.signin-token-id')") is None
    r = httpx.get(server.url + API + "/users/me", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 401 and r.json()["detail"] == "token revoked"
    # the user's first token (a script's) still works
    assert _api(server, "GET", "/users/me", token=user["token"])["id"] == user["id"]
    assert not page.errors and not errors, (page.errors, errors)


def test_admin_creates_a_user_who_then_signs_in(page: Any, server: Any) -> None:
    """The users panel lists users, creates one with a password (its token shown once), sets
    another's password; both then sign in by name."""
    # the password against the policy below: its 422 and the app's report of it
    errors = _console_errors(page, "status of 422", "422: password")
    admin = _user(server, "web-admin", "admin password", role="admin")
    plain = _user(server, "web-plain", None, role="viewer")
    _sign_in(page, server.url, admin["name"], "admin password")
    page.wait_for_selector("#project-form")
    page.click("#users-link")
    page.wait_for_selector(f"#user-rows tr[data-id='{plain['id']}']")
    row = page.locator(f"#user-rows tr[data-id='{plain['id']}']")
    assert row.locator(".user-password").inner_text() == "no"
    assert page.locator(f"#user-rows tr[data-id='{admin['id']}'] .user-password").inner_text() == (
        "yes"
    )

    # a password against the policy: the API's words in the banner
    name = f"web-bob-{uuid.uuid4().hex[:6]}"
    page.fill("#user-name", name)
    page.select_option("#user-role", "annotator")
    page.fill("#user-password", "short")
    page.click("#user-create")
    page.wait_for_function("!document.querySelector('#banner').hidden")
    assert "password: String should have at least 8 characters" in page.inner_text("#banner-text")
    page.click("#banner-close")

    page.fill("#user-password", "bob's password")
    page.click("#user-create")
    page.wait_for_selector("#new-user:not([hidden])")
    shown = page.input_value("#new-user-token")
    assert shown.startswith("dlo_")
    bob_row = page.locator("#user-rows tr", has_text=name)
    bob_row.wait_for()
    assert bob_row.locator(".user-password").inner_text() == "yes"
    bob = _api(server, "GET", "/users/me", token=shown)
    assert bob["name"] == name and bob["role"] == "annotator"

    # the other user gets a password from the row's button
    row.get_by_role("button", name="Set password").click()
    assert page.input_value("#setpw-user") == str(plain["id"])
    page.fill("#setpw-password", "plain password")
    page.click("#setpw-btn")
    page.wait_for_function(
        f"document.querySelector(\"#user-rows tr[data-id='{plain['id']}'] .user-password\")"
        ".textContent === 'yes'"
    )
    page.screenshot(path=str(SHOTS / "dlolab_users.png"), full_page=True)

    page.click("#logout")
    page.wait_for_selector("#password-form")
    _sign_in(page, server.url, name, "bob's password")
    page.wait_for_selector("#project-form")
    assert page.locator("#whoami").inner_text() == f"{name} · annotator"
    page.click("#logout")
    page.wait_for_selector("#password-form")
    _sign_in(page, server.url, plain["name"], "plain password")
    page.wait_for_function(
        "document.querySelector('#whoami') && !document.querySelector('#whoami').hidden"
    )
    assert page.locator("#whoami").inner_text() == f"{plain['name']} · viewer"
    assert not page.errors and not errors, (page.errors, errors)


def test_the_users_panel_is_for_admins(page: Any, server: Any) -> None:
    """A non-admin who opens #/users is told so (and the API would answer 403)."""
    user = _user(server, "web-nonadmin", "correct horse")
    _sign_in(page, server.url, user["name"], "correct horse")
    page.wait_for_selector("#project-form")
    page.goto(server.url + "/#/users")
    page.wait_for_selector("text=Only admins manage users.")
    assert not page.errors
