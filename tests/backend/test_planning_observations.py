"""A planning session's observations as the cell sees them (masks, RGB photos with a colour
key, point clouds) through the REST routes, bad observations, and sessions in projects."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from tests.conftest import make_user
from workers.labeling.coco import decode_rle

API = "/api/v1"
INTR = {"width": 640, "height": 480, "fx": 600.0, "fy": 600.0, "cx": 319.5, "cy": 239.5}
T = np.eye(4)
T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down from z = 0.8
T[:3, 3] = [0.45, 0.0, 0.8]
META = {"intrinsics": INTR, "T_robot_camera": T.tolist(), "table_z": 0.0}
RED, WOOD = [200, 40, 30], [170, 140, 100]


def _uv(xy: np.ndarray) -> np.ndarray:
    pc = (np.column_stack([xy, np.zeros(len(xy))]) - T[:3, 3]) @ T[:3, :3]
    return pc[:, :2] / pc[:, 2:] * 600 + [319.5, 239.5]


def _dense(nodes: np.ndarray) -> np.ndarray:
    """The 16 nodes' polyline, 10 points a link."""
    nodes = np.asarray(nodes, dtype=np.float64)
    t = np.linspace(0, len(nodes) - 1, 10 * (len(nodes) - 1) + 1)
    return np.stack([np.interp(t, np.arange(len(nodes)), nodes[:, k]) for k in (0, 1)], 1)


def render_mask(*shapes: np.ndarray, thickness: int = 8) -> np.ndarray:
    """The DLOs' shapes (robot xy, m) as the camera above sees them: (480, 640) uint8 0/255."""
    mask = np.zeros((480, 640), np.uint8)
    for s in shapes:
        uv = np.round(_uv(_dense(s)) * 4).astype(np.int32)
        cv2.polylines(mask, [uv], False, 255, thickness=thickness, shift=2)
    return mask


def png(img: np.ndarray) -> bytes:
    bgr = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    return cv2.imencode(".png", bgr)[1].tobytes()


def post_file(stack, sid, data: bytes, meta: dict, headers=None, name="m.png"):
    return stack.client.post(
        f"{API}/planning/sessions/{sid}/observations",
        headers=headers or stack.admin,
        files={"file": (name, data, "application/octet-stream")},
        data={"meta": json.dumps(meta)},
    )


def new_session(stack, headers=None, **extra):
    body = {"length": 0.3, "mass": 0.05, "target": "U", "target_centre": [0.45, 0.0]} | extra
    r = stack.client.post(f"{API}/planning/sessions", headers=headers or stack.admin, json=body)
    assert r.status_code == 201, r.text
    return r.json()


def _field(r) -> list[str]:
    return [".".join(map(str, e["loc"])) for e in r.json()["detail"]]


def test_session_on_masks_only_learns_and_the_error_falls(stack):
    """The simulator's rope rendered into masks is all the session gets: it perceives each,
    stores what it saw with the step, and the error falls."""
    from workers.planning.simsystem import SimulatedRope

    sess = new_session(stack, kd=10.0, kb=0.5)
    sid, target = sess["id"], np.array(sess["target"])
    rope = SimulatedRope(0.3, 0.05, 10.0, 0.5, seed=1, noise=0.0, centre=(0.45, 0.0))
    steps = []
    for _ in range(3):
        r = post_file(stack, sid, png(render_mask(rope.state)), META)
        assert r.status_code == 201, r.text
        step = r.json()
        steps.append(step)
        seen = np.array(step["observed"])
        assert np.linalg.norm(seen - rope.state, axis=1).mean() < 0.004  # node 0 kept
        obs = step["observation"]
        assert obs["kind"] == "mask" and obs["size"] == [640, 480]
        assert obs["length"] == pytest.approx(0.3, rel=0.05) and len(obs["dense_px"]) > 50
        assert decode_rle(obs["mask"]).sum() == (render_mask(rope.state) > 0).sum()
        if step["action"] is None:
            break
        rope.execute(step["action"])
    final = float(np.linalg.norm(rope.state - target, axis=1).mean())
    assert final < steps[0]["error"] * 0.9, ([s["error"] for s in steps], final)
    assert steps[1]["executed_action"] == steps[0]["action"]
    listed = stack.client.get(f"{API}/planning/sessions/{sid}/steps", headers=stack.admin).json()
    assert listed[0]["observation"]["mask"] == steps[0]["observation"]["mask"]
    m = stack.client.get(f"{API}/planning/sessions/{sid}/steps/0/mask.png", headers=stack.admin)
    assert m.status_code == 200 and m.headers["content-type"] == "image/png"
    got = cv2.imdecode(np.frombuffer(m.content, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert ((got > 0) == decode_rle(steps[0]["observation"]["mask"])).all()
    assert (
        stack.client.get(
            f"{API}/planning/sessions/{sid}/steps/9/mask.png", headers=stack.admin
        ).status_code
        == 404
    )


def test_bad_observations_are_422s_that_say_which_and_change_nothing(stack):
    sess = new_session(stack, kd=10.0, kb=0.5)
    sid = sess["id"]
    straight = np.stack([np.linspace(0.3, 0.6, 16), np.zeros(16)], 1)
    ok = post_file(stack, sid, png(render_mask(straight)), META)
    assert ok.status_code == 201, ok.text
    before = stack.client.get(f"{API}/planning/sessions/{sid}", headers=stack.admin).json()
    cases = {
        "several DLOs": render_mask(straight + [0, 0.08], straight - [0, 0.08]),
        "no DLO": np.zeros((480, 640), np.uint8),
        "length": render_mask(np.stack([np.linspace(0.35, 0.5, 16), np.zeros(16)], 1)),
    }
    for problem, mask in cases.items():
        r = post_file(stack, sid, png(mask), META)
        assert r.status_code == 422, (problem, r.text)
        assert _field(r) == ["body.file"], r.text
        assert r.json()["detail"][0]["msg"].startswith(problem), r.text
    # the wrong size, bad meta and an image without a colour key: named too
    r = post_file(stack, sid, png(np.zeros((10, 10), np.uint8)), META)
    assert r.status_code == 422 and _field(r) == ["body.file"] and "640x480" in r.text
    r = post_file(stack, sid, png(render_mask(straight)), {**META, "kind": "photo"})
    assert r.status_code == 422 and _field(r) == ["body.meta.kind"], r.text
    r = post_file(stack, sid, png(render_mask(straight)), {**META, "kind": "image"})
    assert r.status_code == 422 and _field(r) == ["body.meta.colour_key"], r.text
    r = post_file(stack, sid, b"nope", META)
    assert r.status_code == 422 and _field(r) == ["body.file"], r.text
    r = stack.client.post(
        f"{API}/planning/sessions/{sid}/observations",
        headers=stack.admin,
        files={"file": ("m.png", png(render_mask(straight)), "image/png")},
    )
    assert r.status_code == 422 and _field(r) == ["body.meta"], r.text
    r = stack.client.post(
        f"{API}/planning/sessions/{sid}/observations",
        headers=stack.admin,
        data={"meta": json.dumps(META)},
    )
    assert r.status_code == 422 and _field(r) == ["body.file"], r.text
    same = {"dlo": RED, "table": RED}
    r = post_file(
        stack, sid, png(render_mask(straight)), {**META, "kind": "image", "colour_key": same}
    )
    assert r.status_code == 422 and _field(r) == ["body.meta.colour_key"], r.text
    after = stack.client.get(f"{API}/planning/sessions/{sid}", headers=stack.admin).json()
    assert after == before
    steps = stack.client.get(f"{API}/planning/sessions/{sid}/steps", headers=stack.admin).json()
    assert len(steps) == 1


def _photo(shape: np.ndarray, rng) -> np.ndarray:
    """A photo of the rope (red) on a wooden table: a lighting gradient, a darker shadow
    band beside the rope, sensor noise."""
    m = render_mask(shape) > 0
    shadow = render_mask(shape + [0.004, -0.004], thickness=14) > 0
    img = np.empty((480, 640, 3), np.float64)
    img[:] = WOOD
    img[shadow] *= 0.75
    img[m] = RED
    light = np.linspace(0.8, 1.1, 640)[None, :, None]
    img = img * light + rng.normal(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_rgb_observation_with_the_sessions_colour_key(stack):
    r = stack.client.post(
        f"{API}/planning/sessions",
        headers=stack.admin,
        json={"length": 0.3, "mass": 0.05, "colour_key": {"dlo": WOOD, "table": WOOD}},
    )
    assert r.status_code == 422 and _field(r) == ["body.colour_key"], r.text
    r = stack.client.post(
        f"{API}/planning/sessions",
        headers=stack.admin,
        json={"length": 0.3, "mass": 0.05, "colour_key": {"dlo": [1, 2, 300], "table": WOOD}},
    )
    assert r.status_code == 422 and "colour_key" in _field(r)[0], r.text
    sess = new_session(stack, kd=10.0, kb=0.5, colour_key={"dlo": RED, "table": WOOD})
    assert sess["options"]["colour_key"] == {"dlo": RED, "table": WOOD}
    s = np.linspace(0, 1, 16)
    shape = np.stack([0.3 + 0.28 * s, 0.04 * np.sin(2 * np.pi * s)], 1)
    photo = _photo(shape, np.random.default_rng(0))
    r = post_file(stack, sess["id"], png(photo), {**META, "kind": "image"}, name="p.png")
    assert r.status_code == 201, r.text
    seen = np.array(r.json()["observed"])
    assert np.linalg.norm(seen - shape, axis=1).mean() < 0.005
    obs = r.json()["observation"]
    assert obs["kind"] == "image" and obs["colour_key"]["dlo"] == RED
    truth = render_mask(shape) > 0
    got = decode_rle(obs["mask"])
    iou = (got & truth).sum() / (got | truth).sum()
    assert iou > 0.8, iou
    # the key named roughly ("red" on "wood"): the colours are refined from the photo
    rough = {**META, "kind": "image", "colour_key": {"dlo": [255, 0, 0], "table": [200, 160, 120]}}
    r = post_file(stack, sess["id"], png(photo), {**rough, "plan": False})
    assert r.status_code == 201, r.text
    assert np.linalg.norm(np.array(r.json()["observed"]) - shape, axis=1).mean() < 0.005
    # an empty table, in uneven light: no DLO
    empty = _photo(shape + [5.0, 5.0], np.random.default_rng(1))  # (the rope out of view)
    r = post_file(stack, sess["id"], png(empty), {**META, "kind": "image"})
    assert r.status_code == 422 and r.json()["detail"][0]["msg"].startswith("no DLO"), r.text
    # a JPEG with the key in meta (another colour than the session's names)
    jpg = cv2.imencode(".jpg", cv2.cvtColor(photo, cv2.COLOR_RGB2BGR))[1].tobytes()
    meta = {**META, "kind": "image", "colour_key": {"dlo": RED, "table": WOOD}}
    r = stack.client.post(  # (meta as a file part, as some clients send it)
        f"{API}/planning/sessions/{sess['id']}/observations",
        headers=stack.admin,
        files={
            "file": ("p.jpg", jpg, "image/jpeg"),
            "meta": ("m.json", json.dumps(meta), "application/json"),
        },
    )
    assert r.status_code == 201, r.text
    assert r.json()["index"] == 2 and r.json()["observation"]["kind"] == "image"


def _cloud(shape: np.ndarray, rng) -> list:
    """Table grid (noisy) plus the upper half of a 4 mm tube along the rope, robot frame."""
    curve, radius = _dense(shape), 0.004
    X, Y = np.meshgrid(np.arange(0.15, 0.75, 0.004), np.arange(-0.25, 0.25, 0.004))
    table = np.stack([X.ravel(), Y.ravel(), rng.normal(0, 0.0005, X.size)], axis=1)
    d = np.gradient(curve, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    nrm = np.stack([-d[:, 1], d[:, 0]], axis=1)
    pts = []
    for a in np.linspace(0, math.pi, 9):
        z = np.full((len(curve), 1), radius * (1 + math.sin(a)))
        pts.append(np.hstack([curve + nrm * radius * math.cos(a), z]))
    return np.concatenate([table, *pts]).round(5).tolist()


def test_point_cloud_observation(stack):
    sess = new_session(stack, kd=10.0, kb=0.5)
    s = np.linspace(0, 1, 16)
    shape = np.stack([0.3 + 0.29 * s, 0.03 * np.sin(np.pi * s)], 1)
    cloud = json.dumps(_cloud(shape, np.random.default_rng(3))).encode()
    meta = {"kind": "cloud", "intrinsics": INTR, "T_robot_camera": T.tolist()}
    r = post_file(stack, sess["id"], cloud, meta, name="c.json")
    assert r.status_code == 201, r.text
    seen = np.array(r.json()["observed"])
    assert np.linalg.norm(seen - shape, axis=1).mean() < 0.006
    assert r.json()["observation"]["kind"] == "cloud"
    assert abs(r.json()["observation"]["table_z"]) < 0.002
    r = post_file(stack, sess["id"], b"not a cloud", meta, name="c.txt")
    assert r.status_code == 422 and _field(r) == ["body.file"], r.text


_PLY = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
BAD_PLYS = {  # malformed PLY files -> a word of the 422's message
    "no vertices in the body": (_PLY + "property float z\nend_header\n", "body holds 0"),
    "short vertex lines": (_PLY + "property float z\nend_header\n0 0\n1 1\n", "vertex line"),
    "a count that is no number": (_PLY.replace(" 2", " two") + "end_header\n", "element"),
    "a property without its name": (_PLY + "property float\nend_header\n", "property"),
    "an unknown type": (_PLY + "property half z\nend_header\n", "half"),
    "an unknown format": (_PLY.replace("ascii", "text") + "end_header\n", "format"),
}


@pytest.mark.parametrize("case", sorted(BAD_PLYS))
def test_a_malformed_ply_is_a_422_naming_file(stack, case):
    """Every malformed PLY is a 422 naming `file` and what is wrong, on the perceive route and
    as a session's observation (some raised IndexError: a 500)."""
    text, word = BAD_PLYS[case]
    meta = {"kind": "cloud", "intrinsics": INTR, "T_robot_camera": T.tolist()}
    sess = new_session(stack, kd=10.0, kb=0.5)
    r = post_file(stack, sess["id"], text.encode(), meta, name="c.ply")
    assert r.status_code == 422 and _field(r) == ["body.file"], r.text
    assert word in r.text, r.text
    r = stack.client.post(
        f"{API}/planning/perceive-cloud",
        headers=stack.admin,
        files={"file": ("c.ply", text.encode(), "application/octet-stream")},
        data={"meta": json.dumps(meta)},
    )
    assert r.status_code == 422 and _field(r) == ["body.file"], r.text
    steps = stack.client.get(f"{API}/planning/sessions/{sess['id']}/steps", headers=stack.admin)
    assert steps.status_code == 200 and steps.json() == [], steps.text  # nothing stored


def test_session_in_a_project_is_its_members(stack):
    owner, _ = make_user(stack, "ps-owner")
    member, mid = make_user(stack, "ps-member")
    viewer, vid = make_user(stack, "ps-viewer", role="viewer")
    stranger, _ = make_user(stack, "ps-stranger")
    pid = stack.client.post(
        f"{API}/projects", headers=owner, json={"name": "cell", "categories": ["rope"]}
    ).json()["id"]
    for uid, role in ((mid, "annotator"), (vid, "viewer")):
        r = stack.client.post(
            f"{API}/projects/{pid}/members", headers=owner, json={"user_id": uid, "role": role}
        )
        assert r.status_code < 300, r.text
    # a stranger cannot put a session in the project; the member can
    r = stack.client.post(
        f"{API}/planning/sessions",
        headers=stranger,
        json={"length": 0.3, "mass": 0.05, "project_id": pid},
    )
    assert r.status_code == 404, r.text
    sess = new_session(stack, headers=member, project_id=pid, kd=10.0, kb=0.5)
    sid = sess["id"]
    assert sess["project_id"] == pid
    own = new_session(stack, headers=member)  # without a project: the member's own
    straight = np.stack([np.linspace(0.3, 0.6, 16), np.zeros(16)], 1).tolist()
    for who, code in ((owner, 200), (member, 200), (viewer, 200), (stranger, 404)):
        for path in ("", "/steps", "/scene"):
            r = stack.client.get(f"{API}/planning/sessions/{sid}{path}", headers=who)
            assert r.status_code == code, (path, r.text)
        listed = stack.client.get(f"{API}/planning/sessions", headers=who).json()["items"]
        assert (sid in [s["id"] for s in listed]) == (code == 200)
        assert (own["id"] in [s["id"] for s in listed]) == (who is member)
        r = stack.client.post(f"{API}/viewer/tickets", headers=who, json={"session_id": sid})
        assert r.status_code == (201 if code == 200 else 404), r.text
    for who, code in ((viewer, 403), (stranger, 404), (owner, 201)):
        r = stack.client.post(
            f"{API}/planning/sessions/{sid}/observations", headers=who, json={"shape": straight}
        )
        assert r.status_code == code, r.text
    r = stack.client.get(f"{API}/planning/sessions/{own['id']}", headers=owner)
    assert r.status_code == 404
    for who, code in ((viewer, 403), (stranger, 404), (member, 204)):
        r = stack.client.delete(f"{API}/planning/sessions/{sid}", headers=who)
        assert r.status_code == code, r.text
