"""Planning routes through HTTP: contract validation, model answers, perception, sessions, jobs."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from models.simulator import simulate
from workers.planning.estimation import split_ratio
from workers.planning.targets import target_shape

API = "/api/v1"
PARAMS = {"kd": 10.0, "kb": 0.5, "length": 0.3, "mass": 0.05}


def straight(length=0.3, n=16, y=0.0):
    return [[0.3 + length * i / (n - 1), y] for i in range(n)]


def test_simulate_matches_the_model(stack):
    body = {
        "shape": straight(),
        "action": {"edge": 7, "dx": 0.03, "dy": 0.05, "dtheta": 0.3},
        "params": PARAMS,
    }
    r = stack.client.post(f"{API}/planning/simulate", json=body, headers=stack.admin)
    assert r.status_code == 200, r.text
    got = np.array(r.json()["shape"])
    want = simulate(
        torch.tensor([straight()], dtype=torch.float64),
        torch.tensor([7]),
        torch.tensor([[0.03, 0.05, 0.3]], dtype=torch.float64),
        torch.tensor([[10.0, 0.5, 0.3, 0.05]], dtype=torch.float64),
    )[0].numpy()
    assert got.shape == (16, 2) and np.allclose(got, want, atol=1e-9)
    # The grasped edge's midpoint moved by (dx, dy).
    mid0 = (np.array(straight()[7]) + np.array(straight()[8])) / 2
    assert np.linalg.norm((got[7] + got[8]) / 2 - mid0 - [0.03, 0.05]) < 0.01
    assert r.json()["model"]["kind"] == "simulator"


def test_any_polyline_is_resampled(stack):
    body = {
        "shape": [[0.3, 0.0], [0.6, 0.0]],
        "action": {"edge": 0, "dx": 0.0, "dy": 0.0, "dtheta": 0.0},
        "params": PARAMS,
    }
    r = stack.client.post(f"{API}/planning/simulate", json=body, headers=stack.admin)
    assert r.status_code == 200, r.text
    shape = np.array(r.json()["shape"])
    assert shape.shape == (16, 2) and np.allclose(shape[:, 0], np.linspace(0.3, 0.6, 16), atol=2e-3)


@pytest.mark.parametrize(
    "change,field",
    [
        ({"params": {**PARAMS, "kd": 31}}, "kd"),
        ({"params": {**PARAMS, "kb": 0.01}}, "kb"),
        ({"params": {**PARAMS, "length": 0.6}}, "length"),
        ({"params": {**PARAMS, "mass": 0.2}}, "mass"),
        ({"action": {"edge": 15, "dx": 0, "dy": 0, "dtheta": 0}}, "edge"),
        ({"action": {"edge": 3, "dx": 0.08, "dy": 0.08, "dtheta": 0}}, "dx"),
        ({"action": {"edge": 3, "dx": 0, "dy": 0, "dtheta": 0.9}}, "dtheta"),
        ({"shape": straight(0.4)}, "shape"),
        ({"shape": [[0.1, 0.2]]}, "shape"),
        ({"shape": [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]]}, "0"),
    ],
)
def test_contract_ranges_are_422(stack, change, field):
    body = {
        "shape": straight(),
        "action": {"edge": 7, "dx": 0.03, "dy": 0.0, "dtheta": 0.0},
        "params": PARAMS,
        **change,
    }
    for route in ("simulate", "predict"):
        r = stack.client.post(f"{API}/planning/{route}", json=body, headers=stack.admin)
        assert r.status_code == 422, (route, r.text)
        assert field in [str(x) for x in r.json()["detail"][0]["loc"]], r.json()


def test_planning_needs_auth(stack):
    assert stack.client.post(f"{API}/planning/simulate", json={}).status_code == 401


@pytest.mark.usefixtures("shipped_weights")
def test_predict_is_close_to_simulate(stack):
    body = {
        "shape": straight(),
        "action": {"edge": 4, "dx": 0.02, "dy": 0.06, "dtheta": -0.4},
        "params": PARAMS,
    }
    sim = np.array(
        stack.client.post(f"{API}/planning/simulate", json=body, headers=stack.admin).json()[
            "shape"
        ]
    )
    r = stack.client.post(f"{API}/planning/predict", json=body, headers=stack.admin)
    assert r.status_code == 200, r.text
    assert r.json()["model"]["kind"] == "neural" and len(r.json()["model"]["weights_sha256"]) == 64
    assert np.linalg.norm(np.array(r.json()["shape"]) - sim, axis=1).mean() < 0.01


def _observations(kd, kb, length=0.3, n=5, seed=0):
    rng = np.random.default_rng(seed)
    obs = []
    shape = np.array(straight(length))
    for _ in range(n):
        ang = rng.uniform(-math.pi, math.pi)
        mag = rng.uniform(0.04, 0.09)
        a = {
            "edge": int(rng.integers(0, 15)),
            "dx": mag * math.cos(ang),
            "dy": mag * math.sin(ang),
            "dtheta": float(rng.uniform(-0.7, 0.7)),
        }
        final = simulate(
            torch.tensor(shape[None]),
            torch.tensor([a["edge"]]),
            torch.tensor([[a["dx"], a["dy"], a["dtheta"]]]),
            torch.tensor([[kd, kb, length, 0.05]], dtype=torch.float64),
        )[0].numpy()
        obs.append({"initial": shape.tolist(), "action": a, "final": final.tolist()})
        shape = final
    return obs


def test_estimate_returns_ratio_and_rule(stack):
    obs = _observations(8.0, 0.6, n=3)
    r = stack.client.post(
        f"{API}/planning/estimate",
        headers=stack.admin,
        json={"observations": obs, "length": 0.3, "mass": 0.05, "method": "grid"},
    )
    assert r.status_code == 200, r.text
    est = r.json()
    kd_exact, kb_exact = split_ratio(0.6 / 8.0)  # the split rule on the true ratio
    assert est["kd"] == pytest.approx(kd_exact, rel=0.25) and est["kb"] == pytest.approx(
        kb_exact, rel=0.25
    ), est
    assert est["ratio"] == pytest.approx(est["kb"] / est["kd"], rel=1e-6)
    assert abs(est["ratio"] / (0.6 / 8.0) - 1) < 0.25, est["ratio"]
    assert "split_rule" in est and est["loss_curve"]
    bad = {"observations": obs, "length": 0.3, "mass": 0.05, "method": "magic"}
    assert (
        stack.client.post(f"{API}/planning/estimate", json=bad, headers=stack.admin).status_code
        == 422
    )


def test_best_action_is_valid_with_grasp_poses(stack):
    target = target_shape("U", 0.3, centre=(0.45, 0.0))
    r = stack.client.post(
        f"{API}/planning/best-action",
        headers=stack.admin,
        json={
            "shape": straight(),
            "target": target.tolist(),
            "params": PARAMS,
            "restarts": 2,
            "steps": 10,
        },
    )
    assert r.status_code == 200, r.text
    out = r.json()
    a = out["action"]
    assert 0 <= a["edge"] <= 14 and math.hypot(a["dx"], a["dy"]) <= 0.10 + 1e-9
    assert abs(a["dtheta"]) <= math.pi / 4 + 1e-9
    s = np.array(straight())
    mid = (s[a["edge"]] + s[a["edge"] + 1]) / 2
    assert out["grasp_before"]["x"] == pytest.approx(mid[0]) and out["grasp_before"][
        "yaw"
    ] == pytest.approx(0)
    assert out["grasp_after"]["x"] == pytest.approx(mid[0] + a["dx"])
    assert out["predicted_error"] < float(np.linalg.norm(s - target, axis=1).mean())


def _render_rope_mask():
    intr = {"width": 640, "height": 480, "fx": 600.0, "fy": 600.0, "cx": 319.5, "cy": 239.5}
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down from z = 0.8
    T[:3, 3] = [0.45, 0.0, 0.8]
    s = np.linspace(0, 1, 200)
    xy = np.stack([0.3 + 0.3 * s, 0.05 * np.sin(2 * np.pi * s)], 1)
    pc = (np.column_stack([xy, np.zeros(len(s))]) - T[:3, 3]) @ T[:3, :3]
    uv = pc[:, :2] / pc[:, 2:] * 600 + [319.5, 239.5]
    mask = np.zeros((480, 640), np.uint8)
    cv2.polylines(mask, [np.round(uv * 4).astype(np.int32)], False, 255, thickness=8, shift=2)
    ok, png = cv2.imencode(".png", mask)
    return png.tobytes(), intr, T, xy


def test_perceive_mask(stack):
    png, intr, T, xy = _render_rope_mask()
    meta = {"intrinsics": intr, "T_robot_camera": T.tolist(), "table_z": 0.0}
    r = stack.client.post(
        f"{API}/planning/perceive",
        headers=stack.admin,
        files={"file": ("m.png", png, "image/png")},
        data={"meta": json.dumps(meta)},
    )
    assert r.status_code == 200, r.text
    shape = np.array(r.json()["shape"])
    assert shape.shape == (16, 2) and shape[0, 0] < shape[-1, 0]  # node 0: the smaller x end
    true_len = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
    assert r.json()["length"] == pytest.approx(true_len, rel=0.05)
    # Reversed order when `previous` says so.
    meta["previous"] = shape[::-1].tolist()
    r2 = stack.client.post(
        f"{API}/planning/perceive",
        headers=stack.admin,
        files={"file": ("m.png", png, "image/png")},
        data={"meta": json.dumps(meta)},
    )
    assert np.allclose(np.array(r2.json()["shape"]), shape[::-1], atol=1e-6)
    r3 = stack.client.post(
        f"{API}/planning/perceive-all",
        headers=stack.admin,
        files={"file": ("m.png", png, "image/png")},
        data={"meta": json.dumps(meta)},
    )
    assert len(r3.json()["dlos"]) == 1
    bad = stack.client.post(
        f"{API}/planning/perceive",
        headers=stack.admin,
        files={"file": ("m.png", b"nope", "image/png")},
        data={"meta": json.dumps(meta)},
    )
    assert bad.status_code == 422
    meta["T_robot_camera"] = [[1, 0], [0, 1]]
    bad = stack.client.post(
        f"{API}/planning/perceive",
        headers=stack.admin,
        files={"file": ("m.png", png, "image/png")},
        data={"meta": json.dumps(meta)},
    )
    assert bad.status_code == 422 and "T_robot_camera" in bad.json()["detail"][0]["loc"]


def test_a_mask_is_its_non_zero_pixels_at_any_depth(stack):
    """The same rope as an 8-bit mask of 255s, a 16-bit mask of 1s (an instance-label PNG:
    read as 8-bit grey it was all 0), an RGB mask of one dim channel and an RGBA mask on an
    opaque black ground: the same perceived shape."""
    png, intr, T, _ = _render_rope_mask()
    on = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED) > 0
    rgb = np.zeros((*on.shape, 3), np.uint8)
    rgb[on, 0] = 1
    rgba = np.dstack([rgb * 255, np.full(on.shape, 255, np.uint8)])
    meta = {"intrinsics": intr, "T_robot_camera": T.tolist(), "table_z": 0.0}
    shapes = []
    for img in (on.astype(np.uint8) * 255, on.astype(np.uint16), rgb, rgba):
        r = stack.client.post(
            f"{API}/planning/perceive",
            headers=stack.admin,
            files={"file": ("m.png", cv2.imencode(".png", img)[1].tobytes(), "image/png")},
            data={"meta": json.dumps(meta)},
        )
        assert r.status_code == 200, (img.dtype, img.shape, r.text)
        shapes.append(np.array(r.json()["shape"]))
    for s in shapes[1:]:
        assert np.array_equal(s, shapes[0])


@pytest.mark.parametrize("density", [0.3, 0.5])
def test_a_noise_mask_is_a_422_at_once(stack, density):
    """Random pixels are no DLOs: a 422 saying why, in well under a second (the skeleton's
    thousands of pieces, or one crossing of thousands of branches, ran for minutes)."""
    _, intr, T, _ = _render_rope_mask()
    noise = (np.random.default_rng(0).random((480, 640)) < density).astype(np.uint8) * 255
    ok, png = cv2.imencode(".png", noise)
    meta = {"intrinsics": intr, "T_robot_camera": T.tolist(), "table_z": 0.0}
    for route in ("perceive", "perceive-all"):
        r = stack.client.post(
            f"{API}/planning/{route}",
            headers=stack.admin,
            files={"file": ("noise.png", png.tobytes(), "image/png")},
            data={"meta": json.dumps(meta)},
        )
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["loc"] == ["body", "file"]
        assert "is it a DLO mask?" in r.json()["detail"][0]["msg"]


def test_session_closed_loop(stack):
    from workers.planning.simsystem import SimulatedRope

    r = stack.client.post(
        f"{API}/planning/sessions",
        headers=stack.admin,
        json={
            "length": 0.3,
            "mass": 0.05,
            "kd": 10.0,
            "kb": 0.5,
            "target": "U",
            "target_centre": [0.45, 0.0],
        },
    )
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert r.json()["params_source"] == "given" and len(r.json()["target"]) == 16
    rope = SimulatedRope(0.3, 0.05, 10.0, 0.5, seed=1, centre=(0.45, 0.0))
    errors = []
    obs = rope.observe()
    for _ in range(3):
        step = stack.client.post(
            f"{API}/planning/sessions/{sid}/observations",
            headers=stack.admin,
            json={"shape": obs.tolist()},
        )
        assert step.status_code == 201, step.text
        errors.append(step.json()["error"])
        obs = rope.execute(step.json()["action"])
    steps = stack.client.get(f"{API}/planning/sessions/{sid}/steps", headers=stack.admin).json()
    assert [s["index"] for s in steps] == [0, 1, 2]
    final = float(np.linalg.norm(rope.state - np.array(r.json()["target"]), axis=1).mean())
    assert final < errors[0] * 0.9, (errors, final)
    assert (
        stack.client.get(
            f"{API}/planning/sessions/{sid}", headers={"Authorization": "Bearer x"}
        ).status_code
        == 401
    )


def test_session_learns_from_its_steps(stack):
    """A mid-range session (kb/kd 0.05) on a stiff rope (kb/kd 0.4) through the routes: every
    executed step is an observation, the estimate moves toward the hidden ratio, each step
    names the estimate it planned with and its robot plan, and the error falls."""
    from workers.planning.simsystem import SimulatedRope

    kd, kb = 3.0, 1.2
    body = {"length": 0.3, "mass": 0.05, "target": "U", "target_centre": [0.45, 0.0]}
    body |= {"table_z": 0.1, "diameter": 0.012, "approach_height": 0.08, "tolerance": 0.002}
    r = stack.client.post(f"{API}/planning/sessions", headers=stack.admin, json=body)
    assert r.status_code == 201, r.text
    sid, target = r.json()["id"], np.array(r.json()["target"])
    assert r.json()["params_source"] == "mid" and r.json()["status"] == "active"
    rope = SimulatedRope(0.3, 0.05, kd, kb, seed=2, centre=(0.45, 0.0))
    obs, steps = rope.observe(), []
    for _ in range(4):
        step = stack.client.post(
            f"{API}/planning/sessions/{sid}/observations",
            headers=stack.admin,
            json={"shape": obs.tolist()},
        )
        assert step.status_code == 201, step.text
        steps.append(step.json())
        if step.json()["action"] is None:
            break
        obs = rope.execute(step.json()["action"])
    first, last = steps[0]["estimate"], steps[-1]["estimate"]
    assert first["n_observations"] == 0 and first["source"] == "mid"
    assert last["n_observations"] == len(steps) - 1 and last["source"] == "learned"
    assert steps[1]["executed_action"] == steps[0]["action"]
    hidden = math.log(kb / kd)
    assert abs(math.log(last["ratio"]) - hidden) < 0.5 * abs(math.log(first["ratio"]) - hidden)
    plan = steps[0]["plan"]
    assert plan["grasp"][2][3] == pytest.approx(0.1 + 0.006)
    assert plan["pre_grasp"][2][3] == pytest.approx(0.1 + 0.006 + 0.08)
    assert plan["gripper_width"] > 0.012 and plan["model"]["name"]
    final = float(np.linalg.norm(rope.state - target, axis=1).mean())
    assert final < steps[0]["error"] * 0.8, ([s["error"] for s in steps], final)
    sess = stack.client.get(f"{API}/planning/sessions/{sid}", headers=stack.admin).json()
    assert sess["params_source"] == "learned" and sess["kb"] / sess["kd"] == pytest.approx(
        last["ratio"], rel=0.05
    )
    # the action a cell reports is the one learned from; null: nothing ran
    moved = {"edge": 3, "dx": 0.05, "dy": 0.02, "dtheta": 0.1}
    before = rope.observe()
    after = rope.execute(moved)
    r1 = stack.client.post(
        f"{API}/planning/sessions/{sid}/observations",
        headers=stack.admin,
        json={"shape": before.tolist(), "executed_action": None, "plan": False},
    )
    r2 = stack.client.post(
        f"{API}/planning/sessions/{sid}/observations",
        headers=stack.admin,
        json={"shape": after.tolist(), "executed_action": moved},
    )
    assert r1.status_code == r2.status_code == 201, (r1.text, r2.text)
    assert r1.json()["executed_action"] is None and r2.json()["executed_action"] == moved
    assert r2.json()["estimate"]["n_observations"] == last["n_observations"] + 1


def test_session_holds_and_reaches(stack):
    """At the target the step has no action and says it is reached; an unreachable margin
    holds with the reason."""
    target = target_shape("L", 0.3, centre=(0.45, 0.0))
    body = {"length": 0.3, "mass": 0.05, "target": target.tolist(), "kd": 10.0, "kb": 0.5}
    r = stack.client.post(f"{API}/planning/sessions", headers=stack.admin, json=body)
    sid = r.json()["id"]
    step = stack.client.post(
        f"{API}/planning/sessions/{sid}/observations",
        headers=stack.admin,
        json={"shape": target.tolist()},
    ).json()
    assert step["action"] is None and step["plan"] is None
    assert step["hold_reason"].startswith("reached")
    sess = stack.client.get(f"{API}/planning/sessions/{sid}", headers=stack.admin).json()
    assert sess["status"] == "reached"
    body |= {"target": "U", "target_centre": [0.45, 0.0], "hold_margin": 0.05}
    sid = stack.client.post(f"{API}/planning/sessions", headers=stack.admin, json=body).json()["id"]
    step = stack.client.post(
        f"{API}/planning/sessions/{sid}/observations",
        headers=stack.admin,
        json={"shape": straight()},
    ).json()
    assert step["action"] is None and step["hold_reason"].startswith("hold")


def test_session_explores_first(stack):
    """explore: N makes the first N actions informative ones (mode "explore"), then the session
    plans toward the target."""
    from workers.planning.simsystem import SimulatedRope

    body = {"length": 0.3, "mass": 0.05, "target": "S", "target_centre": [0.45, 0.0], "explore": 2}
    sid = stack.client.post(f"{API}/planning/sessions", headers=stack.admin, json=body).json()["id"]
    rope = SimulatedRope(0.3, 0.05, 5.0, 0.1, seed=3, centre=(0.45, 0.0))
    obs, modes = rope.observe(), []
    for _ in range(3):
        step = stack.client.post(
            f"{API}/planning/sessions/{sid}/observations",
            headers=stack.admin,
            json={"shape": obs.tolist()},
        ).json()
        modes.append(step["info"]["mode"])
        assert step["info"].get("disagreement", 1.0) > 0
        obs = rope.execute(step["action"])
    assert modes == ["explore", "explore", "target"]


def test_dataset_job_writes_shards(stack, consumer):
    r = stack.client.post(
        f"{API}/datasets",
        headers=stack.admin,
        json={"n": 300, "seed": 3, "shard_size": 100, "chunks": 2},
    )
    assert r.status_code == 202, r.text
    ds = r.json()
    for jid in ds["manifest"]["jobs"]:
        assert stack.wait_job(jid, timeout=120)["status"] == "succeeded"
    status = stack.client.get(f"{API}/datasets/{ds['id']}", headers=stack.admin).json()
    assert status["status"] == "succeeded" and status["progress"] == 1.0
    from workers.synth.dlo_data import load_shards

    data, manifest = load_shards(status["path"])
    assert manifest["complete"] and data["init"].shape == (300, 16, 2)


def test_viewers_cannot_start_planning_work(stack):
    from tests.conftest import make_user

    viewer, _ = make_user(stack, "pviewer", role="viewer")
    body = {"length": 0.3, "mass": 0.05, "target": "I"}
    assert (
        stack.client.post(f"{API}/planning/sessions", json=body, headers=viewer).status_code == 403
    )
    r = stack.client.post(f"{API}/datasets", json={"n": 100}, headers=viewer)
    assert r.status_code == 403
    r = stack.client.post(f"{API}/planning/experiments", json={}, headers=viewer)
    assert r.status_code == 403
    # Reading the models is fine for a viewer.
    r = stack.client.post(
        f"{API}/planning/simulate",
        headers=viewer,
        json={
            "shape": straight(),
            "action": {"edge": 1, "dx": 0.01, "dy": 0, "dtheta": 0},
            "params": PARAMS,
        },
    )
    assert r.status_code == 200


def test_perceive_all_gives_each_dlo_its_visible_pixels_and_the_crossing_to_the_top(stack):
    """perceive-all with the photo: two rods, each with a COCO RLE of its visible pixels, the
    crossing's pixels in the rod on top's mask; without the photo they are shared; a photo of
    another size is a 422 naming `image`."""
    from pycocotools import mask as mask_utils

    from tests.workers.planning.test_perception_instances import H, W, _curve, _scene
    from workers.planning.instances import render_band

    mask, truth, rgb = _scene("b", 3)
    intr = {"width": W, "height": H, "fx": 600.0, "fy": 600.0, "cx": W / 2 - 0.5, "cy": H / 2 - 0.5}
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.45, 0.0, 0.8]
    meta = json.dumps({"intrinsics": intr, "T_robot_camera": T.tolist(), "table_z": 0.0})
    png = cv2.imencode(".png", mask.astype(np.uint8) * 255)[1].tobytes()
    photo = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()

    def post(**files: tuple[str, bytes, str]):
        return stack.client.post(
            f"{API}/planning/perceive-all",
            headers=stack.admin,
            files={"file": ("m.png", png, "image/png"), **files},
            data={"meta": meta},
        )

    r = post(image=("photo.png", photo, "image/png"))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["crossings"] == "on top" and len(out["dlos"]) == 2
    masks = [
        mask_utils.decode({**d["mask"], "counts": d["mask"]["counts"].encode()}) > 0
        for d in out["dlos"]
    ]
    assert not (masks[0] & masks[1]).any() and ((masks[0] | masks[1]) == mask).all()
    cross = render_band((H, W), _curve("a"), 11.0) & render_band((H, W), _curve("b"), 11.0)
    top = max(range(2), key=lambda j: (masks[j] & (truth == 2)).sum())  # rod b is on top
    assert masks[top][cross].mean() >= 0.9
    shared = post().json()
    assert shared["crossings"] == "shared" and len(shared["dlos"]) == 2
    small = cv2.imencode(".png", rgb[: H // 2])[1].tobytes()
    bad = post(image=("photo.png", small, "image/png"))
    assert bad.status_code == 422 and "image" in bad.text, bad.text
