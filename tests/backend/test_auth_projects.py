"""Auth (401/403/404, roles, hashed tokens) and the project resource pattern, on both databases."""

from __future__ import annotations

from sqlalchemy import select

from backend.auth import hash_token
from backend.orm import ApiToken
from tests.conftest import make_user

API = "/api/v1"


def test_health_needs_no_auth(stack):
    r = stack.client.get(f"{API}/health")
    assert r.status_code == 200
    body = r.json()
    assert body["database"]["ok"] and body["queue"]["ok"]
    assert body["database"]["dialect"] == ("sqlite" if stack.kind == "sqlite" else "postgresql")
    assert body["queue"]["backend"] == ("SqliteHuey" if stack.kind == "sqlite" else "RedisHuey")


def test_missing_or_wrong_token_is_401(stack):
    c = stack.client
    assert c.get(f"{API}/projects").status_code == 401
    assert c.get(f"{API}/projects", headers={"Authorization": "Bearer nope"}).status_code == 401
    assert c.get(f"{API}/projects", headers={"Authorization": "Basic abc"}).status_code == 401
    r = c.get(f"{API}/projects", headers={"Authorization": "Bearer nope"})
    assert "detail" in r.json()


def test_tokens_are_stored_hashed(stack):
    headers, user_id = make_user(stack, "hashed")
    token = headers["Authorization"].split()[1]
    with stack.runtime.session_factory() as s:
        hashes = list(
            s.execute(select(ApiToken.token_hash).where(ApiToken.user_id == user_id)).scalars()
        )
    assert hashes == [hash_token(token)] and token not in hashes


def test_only_admin_creates_users(stack):
    headers, _ = make_user(stack, "annot")
    r = stack.client.post(f"{API}/users", json={"name": "x", "role": "viewer"}, headers=headers)
    assert r.status_code == 403
    r = stack.client.post(f"{API}/users", json={"name": "x", "role": "god"}, headers=stack.admin)
    assert r.status_code == 422


def test_project_crud_and_isolation(stack):
    c = stack.client
    alice, _ = make_user(stack, "alice")
    bob, bob_id = make_user(stack, "bob")
    r = c.post(
        f"{API}/projects", json={"name": "cables", "categories": ["cable", "rope"]}, headers=alice
    )
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    assert r.json()["categories"] == ["cable", "rope"]
    # Bob cannot see it: 404, and it is not in his list.
    assert c.get(f"{API}/projects/{pid}", headers=bob).status_code == 404
    assert pid not in [p["id"] for p in c.get(f"{API}/projects", headers=bob).json()["items"]]
    assert c.patch(f"{API}/projects/{pid}", json={"name": "x"}, headers=bob).status_code == 404
    # Alice adds Bob as a viewer: he sees it but cannot write.
    r = c.post(
        f"{API}/projects/{pid}/members", json={"user_id": bob_id, "role": "viewer"}, headers=alice
    )
    assert r.status_code == 201, r.text
    assert c.get(f"{API}/projects/{pid}", headers=bob).status_code == 200
    assert c.patch(f"{API}/projects/{pid}", json={"name": "x"}, headers=bob).status_code == 403
    assert c.delete(f"{API}/projects/{pid}", headers=bob).status_code == 403
    # Update and paginated list.
    r = c.patch(f"{API}/projects/{pid}", json={"name": "renamed"}, headers=alice)
    assert r.status_code == 200 and r.json()["name"] == "renamed"
    for i in range(3):
        c.post(f"{API}/projects", json={"name": f"p{i}"}, headers=alice)
    page = c.get(f"{API}/projects?offset=1&limit=2", headers=alice).json()
    assert page["total"] == 4 and len(page["items"]) == 2 and page["offset"] == 1
    # an offset past any database's integers: a 422, not the database's overflow
    r = c.get(f"{API}/projects?offset={10**20}", headers=alice)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "offset"]
    # Admin sees everything.
    assert c.get(f"{API}/projects/{pid}", headers=stack.admin).status_code == 200
    # Delete with everything in it.
    assert c.delete(f"{API}/projects/{pid}", headers=alice).status_code == 204
    assert c.get(f"{API}/projects/{pid}", headers=alice).status_code == 404


def test_viewer_cannot_create_projects(stack):
    viewer, _ = make_user(stack, "viewer", role="viewer")
    assert (
        stack.client.post(f"{API}/projects", json={"name": "v"}, headers=viewer).status_code == 403
    )


def test_bad_bodies_are_422_naming_the_field(stack):
    c = stack.client
    r = c.post(f"{API}/projects", json={"name": ""}, headers=stack.admin)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "name"
    r = c.post(f"{API}/projects", json={"name": "a", "categories": ["x", "x"]}, headers=stack.admin)
    assert r.status_code == 422 and "categories" in r.json()["detail"][0]["loc"]
    r = c.post(
        f"{API}/projects",
        content=b"{not json",
        headers={**stack.admin, "content-type": "application/json"},
    )
    assert r.status_code == 422
    assert c.get(f"{API}/projects?limit=0", headers=stack.admin).status_code == 422


def test_upload_limit_is_413(stack):
    limit = stack.settings.max_upload_bytes
    body = b"x" * (limit + 200 * 1024)
    r = stack.client.post(
        f"{API}/projects", content=body, headers={**stack.admin, "content-type": "application/json"}
    )
    assert r.status_code == 413 and "detail" in r.json()


def test_user_tokens_cli_path(stack):
    headers, user_id = make_user(stack, "tok")
    r = stack.client.post(f"{API}/users/{user_id}/tokens", headers=headers)
    assert r.status_code == 201
    second = {"Authorization": f"Bearer {r.json()['token']}"}
    assert stack.client.get(f"{API}/users/me", headers=second).json()["id"] == user_id
    other, other_id = make_user(stack, "other")
    assert stack.client.post(f"{API}/users/{other_id}/tokens", headers=headers).status_code == 403
