"""schemathesis against the app's own OpenAPI schema, with a valid admin token, on SQLite and
on PostgreSQL: no operation answers a 5xx to anything its schema allows (positive cases) or to
what it forbids (negative cases). Bounded and deterministic: a few derandomized examples per
operation and mode; path ids hit seeded rows about half of the time."""

from __future__ import annotations

import collections
import json
import os
import re
from typing import Any

import cv2
import numpy as np
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error

API = "/api/v1"
# examples per operation and mode; DLOLAB_FUZZ_SCALE multiplies them for a deeper run
SCALE = int(os.environ.get("DLOLAB_FUZZ_SCALE", "1"))
EXAMPLES = {GenerationMode.POSITIVE: 6 * SCALE, GenerationMode.NEGATIVE: 4 * SCALE}


def _seed_rows(stack: Any) -> dict[str, int]:
    """One row of each kind a path id names (project, camera, image, instance, annotation,
    mask, job, planning session, dataset, user, token): the ids the generated cases reuse."""
    c, h = stack.client, stack.admin
    pid = c.post(
        f"{API}/projects", json={"name": "fuzz", "categories": ["cable", "dlo"]}, headers=h
    )
    pid = pid.json()["id"]
    cam = c.post(
        f"{API}/projects/{pid}/cameras",
        headers=h,
        json={"width": 30, "height": 20, "fx": 50, "fy": 50, "cx": 15, "cy": 10},
    ).json()["id"]
    ok, png = cv2.imencode(".png", np.full((20, 30, 3), 200, np.uint8))
    assert ok
    image = c.post(
        f"{API}/projects/{pid}/images",
        headers=h,
        files={"file": ("a.png", png.tobytes(), "image/png")},
        data={"meta": json.dumps({"camera_id": cam, "T_robot_flange": np.eye(4).tolist()})},
    ).json()["id"]
    inst = c.post(
        f"{API}/projects/{pid}/instances",
        headers=h,
        json={"category": "cable", "diameter": 0.005, "points": [[0, 0, 0], [0.1, 0, 0]]},
    ).json()["id"]
    ann = c.post(
        f"{API}/projects/{pid}/images/{image}/annotations",
        headers=h,
        json={"category": "cable", "width_px": 3, "points": [[2, 2], [25, 15]]},
    ).json()["id"]
    mask = c.post(
        f"{API}/projects/{pid}/images/{image}/masks",
        headers=h,
        json={"source": "annotation", "source_id": ann, "polygon": [[1, 1], [20, 1], [20, 10]]},
    ).json()["id"]
    job = c.post(f"{API}/projects/{pid}/jobs", json={"kind": "evaluate"}, headers=h).json()["id"]
    session = c.post(
        f"{API}/planning/sessions",
        json={"length": 0.3, "mass": 0.05, "kd": 5, "kb": 0.5},
        headers=h,
    ).json()["id"]
    dataset = c.post(f"{API}/datasets", json={"n": 100, "shard_size": 100}, headers=h).json()["id"]
    user = c.post(f"{API}/users", json={"name": "fuzz-user", "role": "annotator"}, headers=h)
    user = user.json()["id"]
    tokens = c.get(f"{API}/users/{user}/tokens", headers=h).json()
    items = tokens["items"] if isinstance(tokens, dict) else tokens
    ids = {
        "project_id": pid,
        "camera_id": cam,
        "image_id": image,
        "instance_id": inst,
        "annotation_id": ann,
        "mask_id": mask,
        "job_id": job,
        "session_id": session,
        "dataset_id": dataset,
        "user_id": user,
        "token_id": items[0]["id"],
    }
    assert all(isinstance(v, int) for v in ids.values()), ids
    return ids


def _order(operation: Any) -> tuple[int, int, str]:
    """Reads and writes first, then DELETEs, the deepest path first (so a deleted project
    takes its rows with it only at the very end)."""
    is_delete = operation.method.upper() == "DELETE"
    return (int(is_delete), -operation.path.count("/") if is_delete else 0, operation.label)


def _with_real_ids(strategy: Any, operation: Any, ids: dict[str, int], *, always: bool) -> Any:
    """Cases of the operation whose path ids are a seeded row's: each by a drawn flag, or
    (`always`, for the schema's own examples) all of them."""
    names = [n for n in re.findall(r"\{(\w+)\}", operation.path) if n in ids]
    if not names:
        return strategy

    def reuse(drawn: tuple[Any, dict[str, bool]]) -> Any:
        case, flags = drawn
        if case.path_parameters is not None:
            for name in names:
                if (always or flags[name]) and name in case.path_parameters:
                    case.path_parameters[name] = ids[name]
        return case

    flags = st.fixed_dictionaries({n: st.booleans() for n in names})
    return st.tuples(strategy, flags).map(reuse)


def _fuzz(operation: Any, mode: str, strategy: Any, examples: int, headers: dict[str, str]):
    """Run `examples` cases of the strategy; returns (status counts, server errors)."""
    counts: collections.Counter[int | str] = collections.Counter()
    errors: list[str] = []

    @settings(
        max_examples=examples,
        derandomize=True,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
        phases=[Phase.explicit, Phase.generate],
    )
    @given(case=strategy)
    def run(case: Any) -> None:
        try:
            response = case.call(headers=headers)
        except Exception as exc:  # noqa: BLE001 - an exception the app let out is a 500
            counts["exception"] += 1
            errors.append(f"{operation.label} [{mode}] raised {exc!r:.300}")
            return
        counts[response.status_code] += 1
        try:
            case.validate_response(response, checks=[not_a_server_error])
        except Exception:  # noqa: BLE001 - collected, reported together below
            errors.append(
                f"{operation.label} [{mode}] {response.status_code}: "
                f"{response.text[:300]} <- {case.as_curl_command(headers=None)[:400]}"
            )

    try:
        run()
    except Unsatisfiable:  # nothing to violate (GET /health has no parameters): no cases
        assert mode == GenerationMode.NEGATIVE.value, operation.label
    return counts, errors


def _strategies(schema: Any, operation: Any, ids: dict[str, int]):
    """(mode, strategy, examples) of an operation: the schema's own examples (each once),
    then positive and negative generated cases."""
    for example in schema.get_strategies_from_examples(operation):
        yield "examples", _with_real_ids(example, operation, ids, always=True), 1
    for mode, n in EXAMPLES.items():
        cases = operation.as_strategy(generation_mode=mode)
        yield mode.value, _with_real_ids(cases, operation, ids, always=False), n


def test_no_operation_answers_a_server_error(stack):
    ids = _seed_rows(stack)
    schema = schemathesis.openapi.from_asgi("/openapi.json", stack.client.app)
    operations = sorted((r.ok() for r in schema.get_all_operations()), key=_order)
    assert len(operations) > 60
    errors: list[str] = []
    never_accepted = []
    for operation in operations:
        accepted = False
        for mode, strategy, examples in _strategies(schema, operation, ids):
            counts, found = _fuzz(operation, mode, strategy, examples, stack.admin)
            errors += found
            if mode != GenerationMode.NEGATIVE.value:
                accepted |= any(isinstance(s, int) and s < 400 for s in counts)
        if not accepted:
            never_accepted.append(operation.label)
    # what no positive case got past (its limits live in code the schema cannot state, such
    # as a rotation's orthonormality or a shape's arc length): printed, for the record
    print(f"\n{stack.kind}: no positive case accepted by {len(never_accepted)}:", never_accepted)
    assert not errors, "\n".join(errors)
