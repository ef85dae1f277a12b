"""API tokens: expiry, revocation, role caps, listing without secrets, minting rules, the
throttled last_used_at, and the CLI's token commands; on SQLite and PostgreSQL."""

from __future__ import annotations

import subprocess
import sys
import threading
from datetime import UTC, datetime, timedelta

from sqlalchemy import select, text, update

from backend.auth import LAST_USED_RESOLUTION_S, as_utc, hash_token
from backend.orm import ApiToken
from tests.conftest import REPO, make_user

API = "/api/v1"


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def token_of(headers: dict[str, str]) -> str:
    return headers["Authorization"].split()[1]


def row_of(stack, token: str) -> ApiToken:
    with stack.runtime.session_factory() as s:
        row = s.execute(select(ApiToken).where(ApiToken.token_hash == hash_token(token)))
        return row.scalar_one()


def set_token(stack, token_id: int, **values) -> None:
    with stack.runtime.session_factory() as s:
        s.execute(update(ApiToken).where(ApiToken.id == token_id).values(**values))
        s.commit()


def mint(stack, headers, body=None, *, path="/users/me/tokens", status=201) -> dict:
    kwargs = {} if body is None else {"json": body}
    r = stack.client.post(f"{API}{path}", headers=headers, **kwargs)
    assert r.status_code == status, r.text
    return r.json()


def test_a_new_token_is_shown_once_and_listed_without_secrets(stack):
    c = stack.client
    alice, alice_id = make_user(stack, "tok-list")
    made = mint(stack, alice, {"name": "laptop", "expires_in_s": 3600})
    assert made["user_id"] == alice_id and made["name"] == "laptop" and made["role"] is None
    expires = datetime.fromisoformat(made["expires_at"])
    assert timedelta(minutes=59) < expires - datetime.now(UTC) <= timedelta(hours=1)
    assert c.get(f"{API}/users/me", headers=bearer(made["token"])).json()["id"] == alice_id
    listed = c.get(f"{API}/users/me/tokens", headers=alice)
    assert listed.status_code == 200 and listed.json()["total"] == 2
    items = listed.json()["items"]
    assert [t["name"] for t in items] == ["default", "laptop"]
    assert set(items[1]) == {
        "id", "user_id", "name", "role", "created_at", "last_used_at", "expires_at", "revoked",
        "revoked_at",
    }  # fmt: skip
    assert made["token"] not in listed.text and token_of(alice) not in listed.text
    assert hash_token(made["token"]) not in listed.text
    # the same through the user's id, and for an admin; another user gets 403
    assert c.get(f"{API}/users/{alice_id}/tokens", headers=alice).json()["items"] == items
    assert c.get(f"{API}/users/{alice_id}/tokens", headers=stack.admin).json()["total"] == 2
    bob, _ = make_user(stack, "tok-other")
    assert c.get(f"{API}/users/{alice_id}/tokens", headers=bob).status_code == 403
    assert c.get(f"{API}/users/999999/tokens", headers=stack.admin).status_code == 404


def test_an_expired_token_is_401_saying_so(stack):
    alice, _ = make_user(stack, "tok-expired")
    made = mint(stack, alice, {"name": "short", "expires_in_s": 60})
    assert stack.client.get(f"{API}/projects", headers=bearer(made["token"])).status_code == 200
    set_token(stack, made["id"], expires_at=datetime.now(UTC) - timedelta(seconds=1))
    r = stack.client.get(f"{API}/projects", headers=bearer(made["token"]))
    assert r.status_code == 401 and r.json()["detail"] == "token expired"
    assert r.headers["www-authenticate"] == "Bearer"
    assert stack.client.get(f"{API}/projects", headers=alice).status_code == 200  # the others


def test_a_revoked_token_is_401_saying_so(stack):
    c = stack.client
    alice, alice_id = make_user(stack, "tok-revoke")
    made = mint(stack, alice, {"name": "stolen"})
    assert c.delete(f"{API}/users/me/tokens/{made['id']}", headers=alice).status_code == 204
    r = c.get(f"{API}/projects", headers=bearer(made["token"]))
    assert r.status_code == 401 and r.json()["detail"] == "token revoked"
    assert c.delete(f"{API}/users/me/tokens/{made['id']}", headers=alice).status_code == 204
    listed = {t["id"]: t for t in c.get(f"{API}/users/me/tokens", headers=alice).json()["items"]}
    assert listed[made["id"]]["revoked"] and listed[made["id"]]["revoked_at"]
    # an admin revokes any user's token; another user cannot, and cannot see it (404 by me/)
    second = mint(stack, alice, {"name": "second"})
    bob, _ = make_user(stack, "tok-bob")
    url = f"{API}/users/{alice_id}/tokens/{second['id']}"
    assert c.delete(url, headers=bob).status_code == 403
    assert c.delete(f"{API}/users/me/tokens/{second['id']}", headers=bob).status_code == 404
    assert c.get(f"{API}/users/me", headers=bearer(second["token"])).status_code == 200
    assert c.delete(url, headers=stack.admin).status_code == 204
    assert c.get(f"{API}/users/me", headers=bearer(second["token"])).status_code == 401
    assert c.delete(f"{API}/users/{alice_id}/tokens/999999", headers=alice).status_code == 404
    # a token can revoke itself (sign out)
    own = row_of(stack, token_of(alice)).id
    assert c.delete(f"{API}/users/me/tokens/{own}", headers=alice).status_code == 204
    assert c.get(f"{API}/users/me", headers=alice).json()["detail"] == "token revoked"


def test_a_capped_token_cannot_mint_more_rights_than_it_has(stack):
    c = stack.client
    annotator, uid = make_user(stack, "tok-cap")
    capped = mint(stack, annotator, {"name": "read-only", "role": "viewer"})
    assert capped["role"] == "viewer"
    h = bearer(capped["token"])
    assert c.get(f"{API}/users/me", headers=h).json()["role"] == "viewer"
    # it acts as a viewer: no projects created, no CPU-heavy work
    assert c.post(f"{API}/projects", json={"name": "x"}, headers=h).status_code == 403
    # an annotator token from a viewer-capped one: 403; nor an admin one
    for role in ("annotator", "admin"):
        r = c.post(f"{API}/users/me/tokens", json={"role": role}, headers=h)
        assert r.status_code == 403 and "cannot mint" in r.json()["detail"], r.text
    r = c.post(f"{API}/users/{uid}/tokens", json={"role": "annotator"}, headers=h)
    assert r.status_code == 403
    # without a role it inherits the cap
    child = mint(stack, h, {"name": "child"})
    assert child["role"] == "viewer"
    assert c.get(f"{API}/users/me", headers=bearer(child["token"])).json()["role"] == "viewer"
    # the uncapped token still mints an annotator-capped one, never an admin one
    assert mint(stack, annotator, {"role": "annotator"})["role"] == "annotator"
    assert (
        c.post(f"{API}/users/me/tokens", json={"role": "admin"}, headers=annotator).status_code
        == 403
    )
    # an admin mints for a viewer no more than the viewer's role (422 naming role)
    _, viewer_id = make_user(stack, "tok-viewer", role="viewer")
    r = c.post(f"{API}/users/{viewer_id}/tokens", json={"role": "annotator"}, headers=stack.admin)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "role"]


def test_an_expiring_token_cannot_mint_one_that_outlives_it(stack):
    c = stack.client
    alice, _ = make_user(stack, "tok-life")
    short = mint(stack, alice, {"expires_in_s": 600})
    h = bearer(short["token"])
    r = c.post(f"{API}/users/me/tokens", json={"expires_in_s": 7200}, headers=h)
    assert r.status_code == 403 and "outlives" in r.json()["detail"]
    inherited = mint(stack, h, {"name": "inherits"})
    assert inherited["expires_at"] == short["expires_at"]
    assert mint(stack, h, {"expires_in_s": 60})["expires_at"] < short["expires_at"]


def test_token_bodies_are_checked(stack):
    c = stack.client
    alice, _ = make_user(stack, "tok-bodies")
    past = (datetime.now(UTC) - timedelta(hours=1)).isoformat()
    soon = (datetime.now(UTC) + timedelta(hours=1)).isoformat()
    cases = [
        ({"expires_at": past}, "expires_at"),
        ({"expires_in_s": 0}, "expires_in_s"),
        ({"expires_in_s": 10**12}, "expires_in_s"),
        ({"role": "god"}, "role"),
        ({"name": ""}, "name"),
        ({"name": "x" * 201}, "name"),
        ({"surprise": 1}, "surprise"),
    ]
    for body, field in cases:
        r = c.post(f"{API}/users/me/tokens", json=body, headers=alice)
        assert r.status_code == 422, (body, r.text)
        assert field in [str(x) for x in r.json()["detail"][0]["loc"]], (body, r.json())
    r = c.post(
        f"{API}/users/me/tokens", json={"expires_in_s": 60, "expires_at": soon}, headers=alice
    )
    assert r.status_code == 422 and "not both" in r.text
    # a zone-less time is UTC
    naive = (datetime.now(UTC) + timedelta(hours=2)).replace(tzinfo=None, microsecond=0)
    made = mint(stack, alice, {"expires_at": naive.isoformat()})
    assert datetime.fromisoformat(made["expires_at"]) == naive.replace(tzinfo=UTC)
    # an id past 64 bits is a 422, not a database error
    assert c.delete(f"{API}/users/me/tokens/{2**64}", headers=alice).status_code == 422


def test_the_configured_admin_token_is_no_user(stack):
    c = stack.client
    for method, path in (
        ("GET", "/users/me/tokens"),
        ("POST", "/users/me/tokens"),
        ("DELETE", "/users/me/tokens/1"),
    ):
        r = c.request(method, f"{API}{path}", headers=stack.admin)
        assert r.status_code == 400 and "/users/{user_id}/tokens" in r.json()["detail"], r.text
    _, uid = make_user(stack, "tok-admin-made")
    made = mint(stack, stack.admin, {"role": "viewer"}, path=f"/users/{uid}/tokens")
    assert made["user_id"] == uid and made["role"] == "viewer"
    # the old form: no body at all
    plain = mint(stack, stack.admin, path=f"/users/{uid}/tokens")
    assert plain["user_id"] == uid and plain["token"].startswith("dlo_")


def test_last_used_at_is_written_at_most_once_a_minute(stack):
    c = stack.client
    alice, _ = make_user(stack, "tok-used")
    token = token_of(alice)
    assert row_of(stack, token).last_used_at is None
    assert c.get(f"{API}/projects", headers=alice).status_code == 200
    first = row_of(stack, token)
    assert first.last_used_at is not None
    for _ in range(3):
        assert c.get(f"{API}/projects", headers=alice).status_code == 200
    again = row_of(stack, token)
    assert again.last_used_at == first.last_used_at and again.updated_at == first.updated_at
    # once it is older than the resolution, the next request refreshes it
    old = datetime.now(UTC) - timedelta(seconds=LAST_USED_RESOLUTION_S + 5)
    set_token(stack, first.id, last_used_at=old)
    assert c.get(f"{API}/projects", headers=alice).status_code == 200
    assert as_utc(row_of(stack, token).last_used_at) > old + timedelta(seconds=5)


def test_reads_do_not_wait_for_a_writer_to_note_the_token(stack):
    """While another connection holds the database's write lock (SQLite) or the token's row
    (PostgreSQL), a GET with a recently used token answers: it writes nothing. Before, it
    updated last_used_at and waited behind the lock (SQLite: for the busy timeout, then an
    error; PostgreSQL: until the lock went)."""
    alice, _ = make_user(stack, "tok-lock")
    assert stack.client.get(f"{API}/projects", headers=alice).status_code == 200  # noted now
    token_id = row_of(stack, token_of(alice)).id
    answers: list[int] = []
    with stack.runtime.engine.connect() as conn:
        if stack.kind == "sqlite":
            conn.exec_driver_sql("BEGIN IMMEDIATE")
        else:
            conn.execute(
                text("SELECT id FROM api_tokens WHERE id = :id FOR UPDATE"), {"id": token_id}
            )
        worker = threading.Thread(
            target=lambda: answers.append(
                stack.client.get(f"{API}/projects", headers=alice).status_code
            )
        )
        worker.start()
        worker.join(timeout=60)  # a bound, not a timing: a request that waits would never end
        finished = not worker.is_alive()
        conn.rollback()
    worker.join()
    assert finished and answers == [200], answers


def _cli(stack, *args: str) -> subprocess.CompletedProcess:
    env = dict(stack.env, PYTHONPATH=str(REPO))
    env.pop("DLOLAB_ADMIN_TOKEN", None)
    return subprocess.run(
        [sys.executable, "-m", "backend.cli", "--log-level", "warning", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_creates_lists_and_revokes_tokens(stack):
    c = stack.client
    _, uid = make_user(stack, "tok-cli")
    made = _cli(stack, "create-token", str(uid), "--name", "robot", "--role", "viewer",
                "--expires-in", "3600")  # fmt: skip
    assert made.returncode == 0, made.stderr
    token = made.stdout.split("token: ")[1].split()[0]
    assert "role=viewer" in made.stdout
    me = c.get(f"{API}/users/me", headers=bearer(token)).json()
    assert me["id"] == uid and me["role"] == "viewer"
    listed = _cli(stack, "list-tokens", str(uid))
    assert listed.returncode == 0, listed.stderr
    robot = [line.split("\t") for line in listed.stdout.splitlines() if "\trobot\t" in line]
    assert len(robot) == 1 and robot[0][2] == "viewer" and robot[0][-1] == "no"
    assert token not in listed.stdout
    revoked = _cli(stack, "revoke-token", str(uid), robot[0][0])
    assert revoked.returncode == 0, revoked.stderr
    r = c.get(f"{API}/users/me", headers=bearer(token))
    assert r.status_code == 401 and r.json()["detail"] == "token revoked"
    # refused requests name the reason and exit non-zero
    bad = _cli(stack, "revoke-token", str(uid), "999999")
    assert bad.returncode == 2 and "not found" in bad.stderr
    bad = _cli(stack, "create-token", str(uid), "--expires-at", "2001-01-01T00:00:00")
    assert bad.returncode == 2 and "expires_at" in bad.stderr
