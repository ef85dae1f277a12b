"""Signing in by user name and password: the scrypt hashes, POST /auth/login (same answer and
same work for a wrong password and an unknown name, the failed-attempt limit), setting and
changing passwords, the CLI's create-user --password-stdin and set-password; on SQLite and
PostgreSQL."""

from __future__ import annotations

import logging
import subprocess
import sys
import uuid
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import select, update

from backend import passwords
from backend.orm import User
from backend.ratelimit import LoginThrottle
from tests.conftest import REPO, make_user

API = "/api/v1"
WRONG = {"detail": "wrong user name or password"}


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def unique(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


def new_user(stack, prefix: str, password: str | None, role: str = "annotator") -> dict:
    """A user made by the admin, with this password (or none); the POST /users answer."""
    body = {"name": unique(prefix), "role": role}
    if password is not None:
        body["password"] = password
    r = stack.client.post(f"{API}/users", json=body, headers=stack.admin)
    assert r.status_code == 201, r.text
    return {**r.json(), "name": body["name"]}


def login(stack, name: str, password: str, **extra):
    return stack.client.post(
        f"{API}/auth/login", json={"name": name, "password": password, **extra}
    )


def stored_hash(stack, user_id: int) -> str | None:
    with stack.runtime.session_factory() as s:
        return s.execute(select(User.password_hash).where(User.id == user_id)).scalar_one()


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture()
def throttle(stack, monkeypatch):
    """Install a login throttle with a fake clock on the stack's app; returns a function that
    makes one with the given limits (the app's own, made on first use, is put back after)."""
    clock = FakeClock()

    def install(per_name: int, per_address: int) -> FakeClock:
        limiter = LoginThrottle(per_name=per_name, per_address=per_address, clock=clock)
        monkeypatch.setattr(stack.client.app.state, "login_throttle", limiter, raising=False)
        return clock

    return install


# --- hashes ---------------------------------------------------------------------------------
def test_a_hash_names_its_parameters_and_a_fresh_salt():
    h1, h2 = passwords.hash_password("correct horse"), passwords.hash_password("correct horse")
    scheme, n, r, p, salt, key = h1.split("$")
    assert (scheme, n, r, p) == ("scrypt", "16384", "8", "1")
    assert len(bytes.fromhex(salt)) == 16 and len(bytes.fromhex(key)) == 32
    assert h1 != h2  # a random salt each time
    assert passwords.verify_password("correct horse", h1)
    assert passwords.verify_password("correct horse", h2)
    assert not passwords.verify_password("correct horsE", h1)
    assert not passwords.verify_password("", h1)
    assert not passwords.needs_rehash(h1)


def test_other_parameters_still_verify_and_ask_for_a_rehash():
    salt = bytes(range(16))
    key = passwords._scrypt("old password", salt, n=2**12, r=8, p=1, dklen=32)
    old = f"scrypt$4096$8$1${salt.hex()}${key.hex()}"
    assert passwords.verify_password("old password", old)
    assert not passwords.verify_password("old passwore", old)
    assert passwords.needs_rehash(old)


@pytest.mark.parametrize(
    "stored",
    [
        "",
        "plain text",
        "bcrypt$16384$8$1$00$00",
        "scrypt$16384$8$1$zz$" + "00" * 32,
        "scrypt$1000$8$1$" + "00" * 16 + "$" + "00" * 32,  # n not a power of 2
        "scrypt$1048576$64$1$" + "00" * 16 + "$" + "00" * 32,  # 8 GiB: refused, not computed
        "scrypt$16384$8$1$" + "00" * 16 + "$" + "00" * 4,  # key too short
    ],
)
def test_a_malformed_stored_hash_matches_nothing(stored):
    assert not passwords.verify_password("anything", stored)
    assert passwords.needs_rehash(stored)


def test_the_dummy_hash_costs_the_same_and_matches_no_password():
    assert not passwords.needs_rehash(passwords.DUMMY_HASH)  # today's parameters: same cost
    for guess in ("", "password", "12345678", "dummy", "\x00"):
        assert not passwords.verify_password(guess, passwords.DUMMY_HASH)


def test_the_policy_is_8_to_1024_characters():
    assert passwords.password_problem("1234567") == "at least 8 characters"
    assert passwords.password_problem("12345678") is None
    assert passwords.password_problem("x" * 1024) is None
    assert passwords.password_problem("x" * 1025) == "at most 1024 characters"


# --- signing in -----------------------------------------------------------------------------
def test_a_sign_in_gets_a_working_token_that_expires(stack):
    c = stack.client
    user = new_user(stack, "pw-login", "correct horse")
    r = login(stack, user["name"], "correct horse")
    assert r.status_code == 200, r.text
    body = r.json()
    assert set(body) == {"token", "token_id", "expires_at", "user"}
    assert body["user"] == {"id": user["id"], "name": user["name"], "role": "annotator"}
    expires = datetime.fromisoformat(body["expires_at"])
    assert timedelta(hours=11, minutes=59) < expires - datetime.now(UTC) <= timedelta(hours=12)
    me = c.get(f"{API}/users/me", headers=bearer(body["token"])).json()
    assert me == {"id": user["id"], "name": user["name"], "role": "annotator"}
    assert c.get(f"{API}/projects", headers=bearer(body["token"])).status_code == 200
    # an ordinary token: listed (without its secret), and signing out revokes it
    tokens = c.get(f"{API}/users/me/tokens", headers=bearer(body["token"])).json()["items"]
    mine = [t for t in tokens if t["id"] == body["token_id"]]
    assert len(mine) == 1 and mine[0]["name"] == "sign-in" and mine[0]["role"] is None
    assert body["token"] not in str(tokens)
    out = c.delete(f"{API}/users/me/tokens/{body['token_id']}", headers=bearer(body["token"]))
    assert out.status_code == 204
    gone = c.get(f"{API}/users/me", headers=bearer(body["token"]))
    assert gone.status_code == 401 and gone.json()["detail"] == "token revoked"
    # the token's name and life can be asked for, within 60 s .. 30 days
    short = login(stack, user["name"], "correct horse", token_name="notebook", expires_in_s=600)
    expires = datetime.fromisoformat(short.json()["expires_at"])
    assert timedelta(minutes=9) < expires - datetime.now(UTC) <= timedelta(minutes=10)
    for bad in ({"expires_in_s": 59}, {"expires_in_s": 31 * 24 * 3600}, {"extra": 1}):
        assert login(stack, user["name"], "correct horse", **bad).status_code == 422
    # the user's first token (a script's) still works
    assert c.get(f"{API}/users/me", headers=bearer(user["token"])).status_code == 200


def test_a_wrong_password_and_an_unknown_name_get_the_same_answer_and_work(stack, monkeypatch):
    user = new_user(stack, "pw-same", "correct horse")
    no_password = new_user(stack, "pw-none", None)
    checked: list[str] = []
    real = passwords.verify_password

    def counting(password: str, stored: str) -> bool:
        checked.append(stored)
        return real(password, stored)

    monkeypatch.setattr(passwords, "verify_password", counting)
    answers = {}
    for case, name in (
        ("wrong password", user["name"]),
        ("unknown name", unique("nobody")),
        ("no password", no_password["name"]),
    ):
        checked.clear()
        r = login(stack, name, "not the password")
        answers[case] = (r.status_code, r.json(), r.headers.get("www-authenticate"))
        # one scrypt verification in every case (the dummy's when there is nothing to check)
        assert len(checked) == 1, (case, checked)
        if case != "wrong password":
            assert checked == [passwords.DUMMY_HASH], case
    assert len({str(a) for a in answers.values()}) == 1, answers
    assert answers["unknown name"] == (401, WRONG, "Bearer")
    # a name with a NUL is nobody's, on every database: refused as text before any check
    checked.clear()
    r = login(stack, "a\x00b", "not the password")
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "name"], r.text
    assert checked == []
    checked.clear()
    assert login(stack, user["name"], "correct horse").status_code == 200
    assert len(checked) == 1


def test_failed_sign_ins_are_limited_and_a_success_does_not_count(stack, throttle):
    clock = throttle(per_name=3, per_address=1000)
    user = new_user(stack, "pw-limit", "correct horse")
    for _ in range(2):
        assert login(stack, user["name"], "wrong guess").status_code == 401
    for _ in range(5):  # successes give their attempt back
        assert login(stack, user["name"], "correct horse").status_code == 200
    assert login(stack, user["name"], "wrong guess").status_code == 401  # the third failure
    r = login(stack, user["name"], "wrong guess")
    assert r.status_code == 429
    assert r.headers["retry-after"] == "20"  # 3 a minute: one every 20 s
    assert "too many failed sign-ins" in r.json()["detail"]
    # refused before the password is checked: the right one waits too
    assert login(stack, user["name"], "correct horse").status_code == 429
    # another name is not held up by this one's failures
    other = new_user(stack, "pw-limit-other", "correct horse")
    assert login(stack, other["name"], "correct horse").status_code == 200
    clock.now += 20.0
    assert login(stack, user["name"], "correct horse").status_code == 200


def test_failed_sign_ins_are_limited_per_address_too(stack, throttle):
    throttle(per_name=1000, per_address=2)
    for _ in range(2):
        assert login(stack, unique("pw-spray"), "wrong guess").status_code == 401
    r = login(stack, unique("pw-spray"), "wrong guess")
    assert r.status_code == 429 and int(r.headers["retry-after"]) == 30


def test_a_wrong_current_password_counts_as_a_failed_sign_in(stack, throttle):
    throttle(per_name=2, per_address=1000)
    user = new_user(stack, "pw-change-limit", "correct horse")
    url, headers = f"{API}/users/me/password", bearer(user["token"])
    # refusals that are no guess do not count
    for _ in range(3):
        assert (
            stack.client.put(url, json={"password": "new secret"}, headers=headers).status_code
            == 422
        )
    for _ in range(2):
        body = {"current_password": "wrong guess", "password": "new secret"}
        assert stack.client.put(url, json=body, headers=headers).status_code == 403
    body = {"current_password": "correct horse", "password": "new secret"}
    assert stack.client.put(url, json=body, headers=headers).status_code == 429
    assert login(stack, user["name"], "correct horse").status_code == 429


def test_no_password_or_hash_in_any_answer_or_log(stack, caplog):
    c = stack.client
    secret, second, third = "s3cret-" + uuid.uuid4().hex, "n3w-" + uuid.uuid4().hex, "th1rd-pw"
    caplog.set_level(logging.DEBUG)
    answers = []
    user = new_user(stack, "pw-leak", secret)
    answers.append(c.get(f"{API}/users?limit=1000", headers=stack.admin))
    answers.append(login(stack, user["name"], secret))
    answers.append(login(stack, user["name"], secret + "x"))
    answers.append(login(stack, unique("nobody"), secret))
    headers = bearer(user["token"])
    change = {"current_password": secret, "password": second}
    answers.append(c.put(f"{API}/users/me/password", json=change, headers=headers))
    answers.append(
        c.put(f"{API}/users/{user['id']}/password", json={"password": third}, headers=stack.admin)
    )
    # refused passwords are not echoed either
    answers.append(
        c.put(
            f"{API}/users/{user['id']}/password", json={"password": "sh0rt-7"}, headers=stack.admin
        )
    )
    answers.append(
        c.post(
            f"{API}/users",
            json={"name": unique("pw-leak"), "role": "viewer", "password": "t1ny"},
            headers=stack.admin,
        )
    )
    answers.append(
        c.post(f"{API}/auth/login", json={"name": user["name"], "password": secret, "x": 1})
    )
    assert [a.status_code for a in answers] == [200, 200, 401, 401, 204, 204, 422, 422, 422]
    stored = stored_hash(stack, user["id"])
    assert stored is not None and stored.startswith("scrypt$")
    key = stored.split("$")[-1]
    for a in answers:
        for text in (a.text, str(a.headers)):
            for leak in (secret, second, third, "sh0rt-7", "t1ny", key):
                assert leak not in text, (a.request.url, leak)
    for leak in (secret, second, third, key):
        assert leak not in caplog.text
    assert "auth.login user_id=" in caplog.text  # the events are logged, without secrets
    listed = {u["name"]: u for u in answers[0].json()["items"]}
    assert listed[user["name"]]["has_password"] is True
    assert set(listed[user["name"]]) == {"id", "name", "role", "created_at", "has_password"}


def test_users_list_whether_they_have_a_password(stack):
    with_pw = new_user(stack, "pw-has", "correct horse")
    without = new_user(stack, "pw-hasnt", None)
    items = stack.client.get(f"{API}/users?limit=1000", headers=stack.admin).json()["items"]
    has = {u["id"]: u["has_password"] for u in items}
    assert has[with_pw["id"]] is True and has[without["id"]] is False


def test_an_admin_sets_a_password(stack):
    c = stack.client
    user = new_user(stack, "pw-admin", None)
    assert login(stack, user["name"], "first password").status_code == 401
    url = f"{API}/users/{user['id']}/password"
    assert c.put(url, json={"password": "first password"}, headers=stack.admin).status_code == 204
    assert login(stack, user["name"], "first password").status_code == 200
    # an admin user (not only the configured token) replaces it; the old one stops working
    admin_headers, _ = make_user(stack, "pw-admin-user", role="admin")
    assert (
        c.put(url, json={"password": "second password"}, headers=admin_headers).status_code == 204
    )
    assert login(stack, user["name"], "first password").status_code == 401
    assert login(stack, user["name"], "second password").status_code == 200
    # the user's tokens stay valid
    assert c.get(f"{API}/users/me", headers=bearer(user["token"])).status_code == 200
    # others may not; bad bodies and ids are 4xx
    other, _ = make_user(stack, "pw-admin-other")
    assert c.put(url, json={"password": "third password"}, headers=other).status_code == 403
    own = c.put(url, json={"password": "third password"}, headers=bearer(user["token"]))
    assert own.status_code == 403
    r = c.put(url, json={"password": "short"}, headers=stack.admin)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "password"]
    r = c.put(url, json={"password": "x" * 1025}, headers=stack.admin)
    assert r.status_code == 422
    missing = c.put(
        f"{API}/users/999999999/password", json={"password": "x" * 8}, headers=stack.admin
    )
    assert missing.status_code == 404
    assert (
        c.put(
            f"{API}/users/0/password", json={"password": "x" * 8}, headers=stack.admin
        ).status_code
        == 422
    )
    r = c.post(
        f"{API}/users",
        json={"name": unique("pw-bad"), "role": "viewer", "password": "short"},
        headers=stack.admin,
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "password"]


def test_a_user_changes_their_password_with_the_current_one(stack):
    c = stack.client
    user = new_user(stack, "pw-self", "correct horse")
    url, headers = f"{API}/users/me/password", bearer(user["token"])
    r = c.put(url, json={"password": "new secret"}, headers=headers)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "current_password"]
    r = c.put(
        url, json={"current_password": "wrong guess", "password": "new secret"}, headers=headers
    )
    assert r.status_code == 403 and r.json()["detail"] == "the current password is wrong"
    assert login(stack, user["name"], "correct horse").status_code == 200
    body = {"current_password": "correct horse", "password": "new secret"}
    assert c.put(url, json=body, headers=headers).status_code == 204
    assert login(stack, user["name"], "correct horse").status_code == 401
    signed_in = login(stack, user["name"], "new secret")
    assert signed_in.status_code == 200
    # a sign-in's token changes it too, given the current password
    body = {"current_password": "new secret", "password": "newer secret"}
    r = c.put(url, json=body, headers=bearer(signed_in.json()["token"]))
    assert r.status_code == 204
    assert login(stack, user["name"], "newer secret").status_code == 200
    r = c.put(url, json={"current_password": "newer secret", "password": "short"}, headers=headers)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "password"]
    # the configured admin token is no user
    admin = c.put(url, json={"password": "new secret"}, headers=stack.admin)
    assert admin.status_code == 400


def test_a_capped_or_expiring_token_cannot_set_a_first_password(stack):
    c = stack.client
    user = new_user(stack, "pw-first", None)
    full = bearer(user["token"])
    url = f"{API}/users/me/password"
    capped = c.post(f"{API}/users/me/tokens", json={"role": "viewer"}, headers=full).json()
    expiring = c.post(f"{API}/users/me/tokens", json={"expires_in_s": 3600}, headers=full).json()
    for token in (capped["token"], expiring["token"]):
        r = c.put(url, json={"password": "first password"}, headers=bearer(token))
        assert r.status_code == 403 and "first password" in r.json()["detail"]
    assert stored_hash(stack, user["id"]) is None
    assert c.put(url, json={"password": "first password"}, headers=full).status_code == 204
    assert login(stack, user["name"], "first password").status_code == 200
    # once there is one, a capped token that knows it may change it
    body = {"current_password": "first password", "password": "second password"}
    assert c.put(url, json=body, headers=bearer(capped["token"])).status_code == 204


def test_an_old_hash_is_replaced_at_the_next_sign_in(stack):
    user = new_user(stack, "pw-rehash", None)
    salt = bytes(16)
    key = passwords._scrypt("old password", salt, n=2**12, r=8, p=1, dklen=32)
    old = f"scrypt$4096$8$1${salt.hex()}${key.hex()}"
    with stack.runtime.session_factory() as s:
        s.execute(update(User).where(User.id == user["id"]).values(password_hash=old))
        s.commit()
    assert login(stack, user["name"], "wrong guess").status_code == 401
    assert stored_hash(stack, user["id"]) == old  # a failure changes nothing
    assert login(stack, user["name"], "old password").status_code == 200
    new = stored_hash(stack, user["id"])
    assert new != old and not passwords.needs_rehash(new)
    assert login(stack, user["name"], "old password").status_code == 200


# --- the CLI --------------------------------------------------------------------------------
def _cli(stack, *args: str, stdin: str = "") -> subprocess.CompletedProcess:
    env = dict(stack.env, PYTHONPATH=str(REPO))
    env.pop("DLOLAB_ADMIN_TOKEN", None)
    return subprocess.run(
        [sys.executable, "-m", "backend.cli", "--log-level", "debug", *args],
        cwd=REPO,
        env=env,
        input=stdin,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_creates_a_user_with_a_password_and_sets_one(stack):
    name, secret = unique("pw-cli"), "cli-" + uuid.uuid4().hex
    made = _cli(
        stack, "create-user", name, "--role", "viewer", "--password-stdin", stdin=secret + "\n"
    )
    assert made.returncode == 0, made.stderr
    assert "password=set" in made.stdout and "token: " in made.stdout
    signed_in = login(stack, name, secret)
    assert signed_in.status_code == 200 and signed_in.json()["user"]["role"] == "viewer"
    newer = "cli2-" + uuid.uuid4().hex
    changed = _cli(stack, "set-password", "--name", name, stdin=newer + "\r\n")
    assert changed.returncode == 0, changed.stderr
    assert login(stack, name, secret).status_code == 401
    assert login(stack, name, newer).status_code == 200
    for out in (made, changed):  # never echoed, not even in the debug log
        assert secret not in out.stdout + out.stderr and newer not in out.stdout + out.stderr
    # refusals name the reason and exit 2 (no password, a short one, an unknown name)
    short = _cli(stack, "set-password", "--name", name, stdin="short\n")
    assert short.returncode == 2 and "at least 8 characters" in short.stderr
    unknown = _cli(stack, "set-password", "--name", unique("nobody"), stdin="long enough\n")
    assert unknown.returncode == 2 and "no user named" in unknown.stderr
    empty = _cli(stack, "set-password", "--name", name, stdin="")
    assert empty.returncode != 0 and "no password" in empty.stderr
    assert login(stack, name, newer).status_code == 200
    plain = _cli(stack, "create-user", unique("pw-cli-plain"))
    assert plain.returncode == 0 and "password=set" not in plain.stdout
