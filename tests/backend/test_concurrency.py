"""Concurrent writers through the app (real threads against the TestClient's server, on SQLite
and PostgreSQL): no lost update, no duplicated step, no 5xx."""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

API = "/api/v1"
THREADS = 8


def _png(h: int = 60, w: int = 80) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.zeros((h, w, 3), np.uint8))
    assert ok
    return buf.tobytes()


def _in_threads(n: int, work: Callable[[int], Any]) -> list[Any]:
    """work(k) in n threads released together; their results (or the exception they raised)."""
    barrier = threading.Barrier(n)
    out: list[Any] = [None] * n

    def run(k: int) -> None:
        barrier.wait()
        try:
            out[k] = work(k)
        except Exception as exc:  # noqa: BLE001 - the test reports it
            out[k] = exc

    threads = [threading.Thread(target=run, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    errors = [r for r in out if isinstance(r, Exception)]
    assert not errors, errors
    return out


@pytest.fixture(scope="module")
def annotation_url(stack) -> Callable[[], str]:
    c, h = stack.client, stack.admin
    pid = c.post(f"{API}/projects", json={"name": "conc", "categories": ["cable"]}, headers=h)
    pid = pid.json()["id"]
    image = c.post(
        f"{API}/projects/{pid}/images", headers=h, files={"file": ("a.png", _png(), "image/png")}
    )
    iid = image.json()["id"]

    def new() -> str:
        r = c.post(
            f"{API}/projects/{pid}/images/{iid}/annotations",
            headers=h,
            json={"category": "cable", "width_px": 3.0, "points": [[1, 1], [2, 1]]},
        )
        assert r.status_code == 201, r.text
        return f"{API}/projects/{pid}/annotations/{r.json()['id']}"

    return new


def test_concurrent_patches_with_if_match_lose_no_accepted_change(stack, annotation_url):
    """Each client appends its own points to the annotation's polyline: read, PATCH with
    If-Match, on 409 read again and retry. Exactly one PATCH wins each version, every other
    is a 409, and the final polyline holds every accepted point."""
    c, h = stack.client, stack.admin
    url = annotation_url()
    appends = 3

    def client(k: int) -> dict[str, Any]:
        ledger: dict[str, Any] = {"won": [], "conflicts": 0, "statuses": Counter()}
        for j in range(appends):
            point = [10.0 + k, 10.0 + j]
            while True:
                got = c.get(url, headers=h)
                assert got.status_code == 200, got.text
                version = got.json()["version"]
                assert got.headers["etag"] == f'"{version}"'
                body = {"points": [*got.json()["points"], point]}
                r = c.patch(url, headers={**h, "If-Match": str(version)}, json=body)
                ledger["statuses"][r.status_code] += 1
                if r.status_code == 200:
                    assert r.json()["version"] == version + 1
                    ledger["won"].append((version, tuple(point)))
                    break
                assert r.status_code == 409, r.text
                assert "version" in r.json()["detail"]
                ledger["conflicts"] += 1
        return ledger

    ledgers = _in_threads(THREADS, client)
    statuses = sum((lg["statuses"] for lg in ledgers), Counter())
    assert set(statuses) <= {200, 409}, statuses
    won = [w for lg in ledgers for w in lg["won"]]
    # exactly one winner per version: 1 -> 2, 2 -> 3, ... with no version won twice
    assert sorted(v for v, _ in won) == list(range(1, THREADS * appends + 1))
    final = c.get(url, headers=h).json()
    assert final["version"] == THREADS * appends + 1
    # every accepted change is in the final row, in the order of the versions that took it
    appended = [tuple(p) for p in final["points"][2:]]
    assert appended == [p for _, p in sorted(won)]
    assert statuses[409] == sum(lg["conflicts"] for lg in ledgers)


def test_concurrent_patches_without_if_match_are_200_or_409(stack, annotation_url):
    """Old clients (no If-Match): every PATCH applies or is a 409, never a 5xx; the version
    counts the applied ones."""
    c, h = stack.client, stack.admin
    url = annotation_url()

    def client(k: int) -> list[int]:
        return [
            c.patch(url, headers=h, json={"width_px": 10.0 + k + j / 10}).status_code
            for j in range(4)
        ]

    codes = Counter(code for codes in _in_threads(THREADS, client) for code in codes)
    assert set(codes) <= {200, 409}, codes
    assert c.get(url, headers=h).json()["version"] == 1 + codes[200]


def test_concurrent_deletes_of_one_annotation_are_204_or_404(stack, annotation_url):
    url = annotation_url()
    codes = Counter(
        _in_threads(THREADS, lambda _: stack.client.delete(url, headers=stack.admin).status_code)
    )
    assert codes[204] >= 1 and set(codes) <= {204, 404}, codes
    assert stack.client.get(url, headers=stack.admin).status_code == 404


def test_concurrent_observations_take_consecutive_indices(stack):
    """One session, observations posted at once: each is a step with its own index (0, 1, ...,
    no gap, none twice) or a 409 that recorded nothing; never a 500. On PostgreSQL the
    session's row lock serialises them: every one is recorded."""
    from workers.planning.simsystem import SimulatedRope

    c, h = stack.client, stack.admin
    r = c.post(
        f"{API}/planning/sessions",
        headers=h,
        json={"length": 0.3, "mass": 0.05, "kd": 10.0, "kb": 0.5, "target": "U"},
    )
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    shape = SimulatedRope(0.3, 0.05, 10.0, 0.5, seed=1, centre=(0.45, 0.0)).observe().tolist()
    n = 6

    def post(k: int) -> tuple[int, Any]:
        r = c.post(
            f"{API}/planning/sessions/{sid}/observations",
            headers=h,
            json={"shape": shape, "plan": k % 2 == 0},
        )
        return r.status_code, r.json()

    results = _in_threads(n, post)
    codes = Counter(code for code, _ in results)
    assert set(codes) <= {201, 409}, results
    recorded = sorted(body["index"] for code, body in results if code == 201)
    steps = c.get(f"{API}/planning/sessions/{sid}/steps", headers=h).json()
    assert [s["index"] for s in steps] == recorded == list(range(len(recorded)))
    for code, body in results:
        if code == 409:
            assert "post the observation again" in body["detail"]
    if stack.kind == "postgres":
        assert codes[201] == n, results
    # one more after the race: the next index
    r = c.post(f"{API}/planning/sessions/{sid}/observations", headers=h, json={"shape": shape})
    assert r.status_code == 201 and r.json()["index"] == len(recorded)
