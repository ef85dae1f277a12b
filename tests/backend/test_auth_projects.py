"""Auth (401/403/404, roles, hashed tokens) and the project resource pattern, on both databases."""

from __future__ import annotations

import re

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


def test_only_the_owner_or_an_admin_deletes_a_project_or_changes_members(stack):
    c = stack.client
    owner, _ = make_user(stack, "own")
    member, member_id = make_user(stack, "mem")
    stranger, _ = make_user(stack, "str")
    _, third_id = make_user(stack, "third")
    pid = c.post(f"{API}/projects", json={"name": "mine"}, headers=owner).json()["id"]
    members = f"{API}/projects/{pid}/members"
    body = {"user_id": member_id, "role": "annotator"}
    assert c.post(members, json=body, headers=owner).status_code == 201
    # the annotator member edits the project but cannot delete it or manage its members
    assert c.patch(f"{API}/projects/{pid}", json={"name": "x"}, headers=member).status_code == 200
    assert c.delete(f"{API}/projects/{pid}", headers=member).status_code == 403
    add_third = {"user_id": third_id, "role": "annotator"}
    assert c.post(members, json=add_third, headers=member).status_code == 403
    promote = {"user_id": member_id, "role": "admin"}
    assert c.post(members, json=promote, headers=member).status_code == 403
    assert c.delete(f"{members}/{member_id}", headers=member).status_code == 403
    # a stranger is told nothing
    assert c.delete(f"{API}/projects/{pid}", headers=stranger).status_code == 404
    assert c.post(members, json=add_third, headers=stranger).status_code == 404
    # an owner's viewer-capped token cannot either
    capped = c.post(f"{API}/users/me/tokens", json={"role": "viewer"}, headers=owner).json()
    capped_h = {"Authorization": f"Bearer {capped['token']}"}
    assert c.delete(f"{API}/projects/{pid}", headers=capped_h).status_code == 403
    # the owner changes roles and removes members; an admin deletes
    r = c.post(members, json={"user_id": member_id, "role": "viewer"}, headers=owner)
    assert r.status_code == 201 and r.json()["role"] == "viewer"
    assert c.patch(f"{API}/projects/{pid}", json={"name": "y"}, headers=member).status_code == 403
    assert c.delete(f"{members}/{member_id}", headers=owner).status_code == 204
    assert c.get(f"{API}/projects/{pid}", headers=member).status_code == 404
    assert c.delete(f"{API}/projects/{pid}", headers=stack.admin).status_code == 204


def test_rate_limiter_buckets_refill_continuously():
    from backend.ratelimit import RateLimiter, retry_after_header

    now = [0.0]
    limiter = RateLimiter(3, clock=lambda: now[0])
    assert [limiter.take("a") for _ in range(3)] == [0.0, 0.0, 0.0]
    wait = limiter.take("a")
    assert wait == 20.0 and retry_after_header(wait) == "20"  # 3 a minute: one per 20 s
    assert limiter.take("b") == 0.0  # every caller has a bucket of its own
    now[0] = 19.0
    assert 0 < limiter.take("a") <= 1.0 and retry_after_header(0.01) == "1"
    now[0] = 20.0
    assert limiter.take("a") == 0.0 and limiter.take("a") > 0
    now[0] = 10_000.0  # a bucket holds at most its size
    assert [limiter.take("a") for _ in range(4)][-1] > 0
    assert RateLimiter(0).take("a") == 0.0  # 0: no limit


def test_cpu_heavy_routes_are_rate_limited_per_user(tmp_path):
    """With DLOLAB_RATE_CPU_PER_MIN=2: a user's third CPU-heavy request, on any of the routes
    docs/ACCESS.md marks `cpu`, gets 429 with Retry-After; other users, admins and the other
    routes are not limited. The limiter runs before the body is read: `{}` bodies suffice."""
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings
    from tests.backend.test_access_matrix import documented

    settings = Settings(data_dir=tmp_path, admin_token="rate-admin-token", rate_cpu_per_min=2)
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    admin = {"Authorization": "Bearer rate-admin-token"}
    cpu = [key for key, row in documented().items() if row["limit"] == "cpu"]
    assert len(cpu) >= 8
    with TestClient(create_app(settings, runtime=runtime)) as c:

        def user(name: str) -> dict[str, str]:
            r = c.post(f"{API}/users", json={"name": name, "role": "annotator"}, headers=admin)
            return {"Authorization": f"Bearer {r.json()['token']}"}

        def call(key: tuple[str, str], headers: dict[str, str]) -> object:
            url = API + key[1].format(project_id=1, image_id=1, session_id=1)
            return c.request(key[0], url, json={}, headers=headers)

        alice, bob = user("alice"), user("bob")
        assert [call(cpu[0], alice).status_code for _ in range(2)] == [422, 422]
        for key in cpu:
            r = call(key, alice)
            assert r.status_code == 429, (key, r.status_code, r.text)
            assert int(r.headers["retry-after"]) >= 1 and "rate limit" in r.json()["detail"]
        # no other route is limited (DELETEs left out: alice's token 1 is her own)
        others = [k for k in documented() if k not in cpu and k[0] != "DELETE"]
        for method, route in others:
            url = API + re.sub(r"\{[a-z_]+\}", "1", route)
            r = c.request(method, url, json={}, headers=alice)
            assert r.status_code != 429, (method, route)
        assert call(cpu[0], bob).status_code == 422  # bob has a bucket of his own
        assert all(call(cpu[0], admin).status_code != 429 for _ in range(5))
    runtime.engine.dispose()
