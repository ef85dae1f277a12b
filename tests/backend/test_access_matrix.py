"""The whole route table, called as each kind of user, against docs/ACCESS.md's table.

Every operation of the app's OpenAPI schema must have a row in the table (a new route cannot be
forgotten), and every row an operation. Each route is called as the project's owner, an
annotator member, a viewer member, an annotator with a viewer membership, a stranger and an
admin user, on real fixture data and with a valid body, so that a 2xx is reachable for those
the table allows: the answer's class (2xx, 403 or 404) must be the table's.
"""

from __future__ import annotations

import io
import json
import re
import uuid
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from tests.conftest import REPO, make_user

API = "/api/v1"
DOC = REPO / "docs" / "ACCESS.md"
USERS = ("owner", "member", "viewer", "reader", "stranger", "admin")
ROW = re.compile(r"^\|\s*(GET|POST|PUT|PATCH|DELETE)\s*\|\s*`([^`]+)`\s*\|(.*)\|\s*$")


def documented() -> dict[tuple[str, str], dict[str, Any]]:
    """docs/ACCESS.md's table: (method, route) -> {user: "2xx"|"403"|"404", "limit": str}."""
    text = DOC.read_text()
    table = text.split("<!-- access-table: begin -->")[1].split("<!-- access-table: end -->")[0]
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    for line in table.splitlines():
        m = ROW.match(line.strip())
        if not m:
            continue
        cells = [c.strip() for c in m.group(3).split("|")]
        assert len(cells) == len(USERS) + 1, f"ACCESS.md row with {len(cells)} cells: {line}"
        assert all(c in ("2xx", "403", "404") for c in cells[: len(USERS)]), line
        key = (m.group(1), m.group(2))
        assert key not in rows, f"ACCESS.md lists {key} twice"
        rows[key] = {**dict(zip(USERS, cells, strict=False)), "limit": cells[-1]}
    return rows


def operations(app: Any) -> dict[tuple[str, str], dict[str, Any]]:
    """The app's operations from its OpenAPI schema: (method, route without /api/v1) -> op."""
    ops = {}
    for path, item in app.openapi()["paths"].items():
        for method, op in item.items():
            ops[(method.upper(), path.removeprefix(API))] = op
    return ops


# --- fixture data ---------------------------------------------------------------------------
W, H = 960, 540


def _png(width: int = W, height: int = H) -> bytes:
    img = np.full((height, width, 3), 180, np.uint8)
    cv2.line(img, (100, 100), (300, 200), (20, 20, 20), 5)
    return cv2.imencode(".png", img)[1].tobytes()


def _board_views() -> tuple[Any, Any, list, list]:
    from tests.backend.test_calibration_api import _views

    intr, board, _, flanges, corners = _views()
    return intr, board, flanges, corners


def _cloud() -> tuple[list, dict, list]:
    """A point cloud of a table with one rope on it, and the camera that sees it."""
    from tests.workers.planning.test_pointcloud import _h, synthetic_cloud

    cloud = synthetic_cloud(
        _h.rope_curve("arc"), table_z=0.0, radius=0.004, rng=np.random.default_rng(2)
    )
    return cloud.round(5).tolist(), _h.INTR, _h.camera_pose().tolist()


@dataclass
class World:
    """Users and resources of one project P owned by `owner`, plus the owner's own planning
    session, dataset and experiment job; everything made once per module."""

    stack: Any
    headers: dict[str, dict[str, str]] = field(default_factory=dict)
    ids: dict[str, int] = field(default_factory=dict)
    extra_user: int = 0
    project: int = 0
    camera: int = 0
    image: int = 0
    instance: int = 0
    annotation: int = 0
    mask: int = 0
    recording: int = 0
    segmenter: int = 0
    job: int = 0
    session: int = 0
    dataset: int = 0
    experiment: int = 0
    board: tuple = ()
    cloud: tuple = ()
    signin: str = ""

    def post(self, user: str, path: str, **kwargs: Any) -> dict[str, Any]:
        """A setup request that must succeed; its JSON."""
        r = self.stack.client.post(f"{API}{path}", headers=self.headers[user], **kwargs)
        assert r.status_code < 300, (path, r.status_code, r.text)
        return r.json()

    def add_members(self, project: int) -> None:
        for user, role in (("member", "annotator"), ("viewer", "viewer"), ("reader", "viewer")):
            body = {"user_id": self.ids[user], "role": role}
            self.post("owner", f"/projects/{project}/members", json=body)


def build_world(stack: Any, tmp: Path) -> World:
    w = World(stack=stack)
    w.headers["admin-token"] = stack.admin
    for user in USERS:
        role = {"viewer": "viewer", "admin": "admin"}.get(user, "annotator")
        w.headers[user], w.ids[user] = make_user(stack, f"acc-{user}", role=role)
    _, w.extra_user = make_user(stack, "acc-extra", role="viewer")
    w.project = w.post("owner", "/projects", json={"name": "P", "categories": ["cable"]})["id"]
    w.add_members(w.project)
    w.board = _board_views()
    intr = w.board[0]
    w.camera = w.post(
        "owner",
        f"/projects/{w.project}/cameras",
        json={"width": W, "height": H, "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy},
    )["id"]
    w.image = upload_image(w, "owner", "world.png")
    w.instance = w.post("owner", f"/projects/{w.project}/instances", json=INSTANCE)["id"]
    w.annotation = new_annotation(w)
    w.mask = new_mask(w, w.annotation)
    w.recording = w.post("owner", f"/projects/{w.project}/recordings", json={"name": "R"})["id"]
    w.segmenter = new_segmenter(w)
    w.job = w.post("owner", f"/projects/{w.project}/jobs", json=LABEL_JOB)["id"]
    w.session = w.post("owner", "/planning/sessions", json=SESSION)["id"]
    # a planned step 0 observed as a mask (its action's motion: GET .../steps/{index}/motion,
    # its mask: GET .../steps/{index}/mask.png)
    from tests.backend.test_planning_observations import META, png, render_mask

    w.post(
        "owner",
        f"/planning/sessions/{w.session}/observations",
        files={"file": ("m.png", png(render_mask(np.array(STRAIGHT))), "image/png")},
        data={"meta": json.dumps(META)},
    )
    w.dataset = w.post("owner", "/datasets", json=DATASET)["id"]
    w.experiment = experiment_with_plot(w, tmp)
    w.cloud = _cloud()
    return w


def upload_image(w: World, user: str, name: str) -> int:
    meta = {"camera_id": w.camera, "T_robot_flange": np.eye(4).tolist()}
    return w.post(
        user,
        f"/projects/{w.project}/images",
        files={"file": (name, _png(), "image/png")},
        data={"meta": json.dumps(meta)},
    )["id"]


def new_annotation(w: World) -> int:
    url = f"/projects/{w.project}/images/{w.image}/annotations"
    return w.post("owner", url, json=ANNOTATION)["id"]


def new_mask(w: World, annotation: int) -> int:
    body = {"source": "annotation", "source_id": annotation, "polygon": SQUARE}
    return w.post("owner", f"/projects/{w.project}/images/{w.image}/masks", json=body)["id"]


def new_segmenter(w: World) -> int:
    """An (untrained) segmenter model version of the project, stored as a train-segmenter job
    stores one (a direct insert: training takes a while)."""
    from backend.services.segmenters import add_segmenter, store_model
    from models.segmenter import SegmenterNet

    net = SegmenterNet(width=4, embed_dim=3)
    manifest = {"net": net.config(), "input_long_side": 64}
    key, sha = store_model(w.stack.settings, net.state_dict(), manifest)
    with w.stack.runtime.session_factory.begin() as s:
        row = add_segmenter(
            s,
            project_id=w.project,
            name="walked",
            storage_key=key,
            sha256=sha,
            manifest=manifest,
            metrics={},
            curve=[{"epoch": 1, "train_loss": 1.0, "val_iou": 0.1}],
        )
        return int(row.id)


def experiment_with_plot(w: World, tmp: Path) -> int:
    """A finished experiment job of the owner with a plot file (a direct insert: running the
    experiment takes minutes)."""
    from backend.orm import Job

    plot = tmp / "plot.png"
    plot.write_bytes(_png(40, 30))
    with w.stack.runtime.session_factory() as s:
        job = Job(
            kind="experiment",
            created_by=w.ids["owner"],
            status="succeeded",
            progress=1.0,
            params={"kind": "experiment"},
            result={"plot": str(plot)},
        )
        s.add(job)
        s.commit()
        return job.id


# --- valid bodies ---------------------------------------------------------------------------
SQUARE = [[10, 10], [50, 10], [50, 50], [10, 50]]
INSTANCE = {
    "category": "cable",
    "diameter": 0.005,
    "frame": "robot",
    "points": [[0.4, 0.0, 0.0], [0.5, 0.02, 0.0]],
}
ANNOTATION = {"category": "cable", "width_px": 5, "points": [[100, 100], [300, 200]]}
LABEL_JOB = {"kind": "label", "correction": "none"}
# a U: step 0 from STRAIGHT is far from it, so it is planned (an I there would be reached)
SESSION = {"length": 0.3, "mass": 0.05, "target": "U"}
DATASET = {"n": 100, "shard_size": 100}
PARAMS = {"kd": 10.0, "kb": 0.5, "length": 0.3, "mass": 0.05}
STRAIGHT = [[0.3 + 0.3 * i / 15, 0.0] for i in range(16)]
ACTION = {"edge": 7, "dx": 0.03, "dy": 0.0, "dtheta": 0.0}
EYE = np.eye(4).tolist()


def _mask_png_and_meta() -> dict[str, Any]:
    from tests.backend.test_planning_api import _render_rope_mask

    png, intr, T, _ = _render_rope_mask()
    meta = {"intrinsics": intr, "T_robot_camera": T.tolist(), "table_z": 0.0}
    return {"files": {"file": ("m.png", png, "image/png")}, "data": {"meta": json.dumps(meta)}}


def _estimate(_: World, __: str) -> dict[str, Any]:
    from tests.backend.test_planning_api import _observations

    obs = _observations(8.0, 0.6, n=2)
    return {"json": {"observations": obs, "length": 0.3, "mass": 0.05, "method": "grid"}}


def _best_action(_: World, __: str) -> dict[str, Any]:
    from workers.planning.targets import target_shape

    target = target_shape("U", 0.3, centre=(0.45, 0.0)).tolist()
    body = {"shape": STRAIGHT, "target": target, "params": PARAMS, "restarts": 1, "steps": 5}
    return {"json": body}


def _perceive_cloud(w: World, _: str) -> dict[str, Any]:
    points, intr, T = w.cloud
    meta = {"intrinsics": intr, "T_robot_camera": T, "table_z": 0.0}
    return {
        "files": {"file": ("c.json", json.dumps(points).encode(), "application/json")},
        "data": {"meta": json.dumps(meta)},
    }


def _import_zip(_: World, __: str) -> dict[str, Any]:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("poses.json", json.dumps({"imported.png": EYE}))
        z.writestr("imported.png", _png(64, 48))
    return {"files": {"file": ("rec.zip", buf.getvalue(), "application/zip")}}


def _ground_truth(w: World, _: str) -> dict[str, Any]:
    from workers.labeling.coco import encode_rle

    gt = np.zeros((H, W), bool)
    gt[95:105, 100:300] = True
    coco = {
        "images": [{"id": w.image, "file_name": "world.png", "width": W, "height": H}],
        "categories": [{"id": 1, "name": "cable"}],
        "annotations": [{"id": 1, "image_id": w.image, "category_id": 1, "iscrowd": 0,
                         "segmentation": encode_rle(gt)}],
    }  # fmt: skip
    return {"files": {"file": ("gt.json", json.dumps(coco).encode(), "application/json")}}


def _calibrate(w: World, _: str) -> dict[str, Any]:
    _, board, _, corners = w.board
    body = {
        "corners_px": corners,
        "board_cols": board.cols,
        "board_rows": board.rows,
        "square_m": board.square_m,
        "width": W,
        "height": H,
    }
    return {"json": body}


def _board_photos(w: World, _: str) -> dict[str, Any]:
    """Three rendered checkerboard photos and their board (the server finds the corners)."""
    from tests.backend.board_photos import BOARD, board_pngs

    files = [("files", (f"b{k}.png", b, "image/png")) for k, b in enumerate(board_pngs(3))]
    form = {"board_cols": BOARD.cols, "board_rows": BOARD.rows, "square_m": BOARD.square_m}
    return {"files": files, "data": {k: str(v) for k, v in form.items()}}


def _hand_eye(w: World, _: str) -> dict[str, Any]:
    _, board, flanges, corners = w.board
    body = {
        "T_robot_flange": flanges,
        "corners_px": corners,
        "camera_id": w.camera,
        "board_cols": board.cols,
        "board_rows": board.rows,
        "square_m": board.square_m,
    }
    return {"json": body}


PASSWORD = "walk the table"


def _login(w: World, _: str) -> dict[str, Any]:
    """The name and password of a user made for signing in (once per world)."""
    if not w.signin:
        w.signin = f"acc-signin-{uuid.uuid4().hex[:8]}"
        body = {"name": w.signin, "role": "viewer", "password": PASSWORD}
        w.post("admin-token", "/users", json=body)
    return {"json": {"name": w.signin, "password": PASSWORD}}


def _json(body: Any) -> Callable[[World, str], dict[str, Any]]:
    return lambda w, user: {"json": body(w, user) if callable(body) else body}


# (method, route) -> the request's keyword arguments (json / files / data)
BODIES: dict[tuple[str, str], Callable[[World, str], dict[str, Any]]] = {
    ("POST", "/users"): _json(
        lambda w, u: {"name": f"new-{uuid.uuid4().hex[:8]}", "role": "viewer"}
    ),
    ("POST", "/auth/login"): _login,
    ("POST", "/users/me/tokens"): _json({"name": "walk", "expires_in_s": 3600}),
    # the same password every time: the first call sets it, later ones give it as the current
    ("PUT", "/users/me/password"): _json({"current_password": PASSWORD, "password": PASSWORD}),
    ("PUT", "/users/{user_id}/password"): _json({"password": PASSWORD}),
    ("POST", "/users/{user_id}/tokens"): _json({"name": "walk"}),
    ("POST", "/projects"): _json({"name": "mine", "categories": ["cable"]}),
    ("PATCH", "/projects/{project_id}"): _json({"description": "walked"}),
    ("POST", "/projects/{project_id}/members"): _json(
        lambda w, u: {"user_id": w.extra_user, "role": "viewer"}
    ),
    ("POST", "/projects/{project_id}/jobs"): _json(LABEL_JOB),
    ("POST", "/projects/{project_id}/cameras"): _json(
        {"width": 64, "height": 48, "fx": 60, "fy": 60, "cx": 32, "cy": 24}
    ),
    ("PATCH", "/projects/{project_id}/cameras/{camera_id}"): _json({"name": "walked"}),
    ("POST", "/projects/{project_id}/cameras/calibrate"): _calibrate,
    ("POST", "/projects/{project_id}/cameras/calibrate/photos"): _board_photos,
    ("PUT", "/projects/{project_id}/calibration"): _json(
        {"T_robot_tracker": EYE, "T_flange_camera": EYE, "table_z": 0.0}
    ),
    ("POST", "/projects/{project_id}/calibration/tracker"): _json(
        {
            "tracker_points": [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]],
            "robot_points": [[0.5, 0, 0], [0.6, 0, 0], [0.5, 0.1, 0], [0.5, 0, 0.1]],
        }
    ),
    ("POST", "/projects/{project_id}/calibration/hand-eye"): _hand_eye,
    ("PUT", "/projects/{project_id}/trajectory"): _json({"poses": [{"T_robot_flange": EYE}]}),
    # a link to the 3D view on P: whoever may see P gets one
    ("POST", "/viewer/tickets"): _json(lambda w, u: {"project_id": w.project}),
    ("POST", "/projects/{project_id}/trajectory"): _json(
        {
            "center": [0.5, 0, 0],
            "axes": [0.3, 0.3, 0.3],
            "zenith": [0.3, 0.6],
            "azimuth": [0.0, 1.0],
            "count": 3,
        }
    ),
    ("POST", "/projects/{project_id}/images"): lambda w, u: {
        "files": {"file": ("walk.png", _png(64, 48), "image/png")}
    },
    ("POST", "/projects/{project_id}/images/import"): _import_zip,
    ("PATCH", "/projects/{project_id}/images/{image_id}"): _json(
        lambda w, u: {"camera_id": w.camera}
    ),
    ("POST", "/projects/{project_id}/instances"): _json(INSTANCE),
    ("PATCH", "/projects/{project_id}/instances/{instance_id}"): _json({"diameter": 0.006}),
    ("POST", "/projects/{project_id}/images/{image_id}/annotations"): _json(ANNOTATION),
    ("PATCH", "/projects/{project_id}/annotations/{annotation_id}"): _json({"width_px": 6}),
    ("POST", "/projects/{project_id}/images/{image_id}/masks"): _json(
        lambda w, u: {"source": "instance", "source_id": w.instance, "polygon": SQUARE}
    ),
    ("PATCH", "/projects/{project_id}/masks/{mask_id}"): _json({"polygon": SQUARE}),
    ("PUT", "/projects/{project_id}/masks/{mask_id}/review"): _json({"decision": "accepted"}),
    ("POST", "/projects/{project_id}/recordings"): _json({"name": "walked"}),
    ("PATCH", "/projects/{project_id}/recordings/{recording_id}"): _json({"name": "renamed"}),
    ("PUT", "/projects/{project_id}/recordings/{recording_id}/calibration"): _json(
        {"table_z": 0.01}
    ),
    ("POST", "/projects/{project_id}/images/{image_id}/correct"): _json(
        {"points": [[100, 100], [200, 150], [300, 200]], "width_px": 5, "correction": "none"}
    ),
    ("PUT", "/projects/{project_id}/ground-truth"): _ground_truth,
    ("POST", "/planning/simulate"): _json({"shape": STRAIGHT, "action": ACTION, "params": PARAMS}),
    ("POST", "/planning/predict"): _json({"shape": STRAIGHT, "action": ACTION, "params": PARAMS}),
    ("POST", "/planning/estimate"): _estimate,
    ("POST", "/planning/best-action"): _best_action,
    ("POST", "/planning/perceive"): lambda w, u: _mask_png_and_meta(),
    ("POST", "/planning/perceive-all"): lambda w, u: _mask_png_and_meta(),
    ("POST", "/planning/perceive-cloud"): _perceive_cloud,
    ("POST", "/planning/sessions"): _json(SESSION),
    ("POST", "/planning/sessions/{session_id}/observations"): _json(
        {"shape": STRAIGHT, "plan": False}
    ),
    ("POST", "/planning/experiments"): _json({"lengths": [0.3], "shapes": "I", "steps": 1}),
    ("POST", "/datasets"): _json(DATASET),
}


# --- path ids: the world's, or a fresh resource for a route that consumes its own ----------
def _fresh_project(w: World, _: str) -> dict[str, int]:
    pid = w.post("owner", "/projects", json={"name": "to delete"})["id"]
    w.add_members(pid)
    return {"project_id": pid}


def _fresh_member(w: World, _: str) -> dict[str, int]:
    _, uid = make_user(w.stack, "acc-leaving", role="annotator")
    w.post("owner", f"/projects/{w.project}/members", json={"user_id": uid, "role": "annotator"})
    return {"user_id": uid}


def _fresh_user(w: World, _: str) -> dict[str, int]:
    return {"user_id": make_user(w.stack, "acc-doomed", role="viewer")[1]}


def _fresh_token_of(owner_of: Callable[[str], str]) -> Callable[[World, str], dict[str, int]]:
    def fresh(w: World, user: str) -> dict[str, int]:
        uid = w.ids[owner_of(user)]
        token = w.post("admin-token", f"/users/{uid}/tokens", json={"name": "doomed"})
        return {"user_id": uid, "token_id": token["id"]}

    return fresh


def _fresh_job(w: World, _: str) -> dict[str, int]:
    return {"job_id": w.post("admin-token", f"/projects/{w.project}/jobs", json=LABEL_JOB)["id"]}


def _fresh_session(w: World, _: str) -> dict[str, int]:
    return {"session_id": w.post("owner", "/planning/sessions", json=SESSION)["id"]}


def _fresh_camera(w: World, _: str) -> dict[str, int]:
    body = {"width": 64, "height": 48, "fx": 60, "fy": 60, "cx": 32, "cy": 24}
    return {"camera_id": w.post("owner", f"/projects/{w.project}/cameras", json=body)["id"]}


def _fresh_image(w: World, _: str) -> dict[str, int]:
    return {"image_id": upload_image(w, "owner", "doomed.png")}


def _fresh_instance(w: World, _: str) -> dict[str, int]:
    return {"instance_id": w.post("owner", f"/projects/{w.project}/instances", json=INSTANCE)["id"]}


def _fresh_annotation(w: World, _: str) -> dict[str, int]:
    return {"annotation_id": new_annotation(w)}


def _fresh_mask(w: World, _: str) -> dict[str, int]:
    return {"mask_id": new_mask(w, new_annotation(w))}


def _fresh_recording(w: World, _: str) -> dict[str, int]:
    body = {"name": "doomed"}
    return {"recording_id": w.post("owner", f"/projects/{w.project}/recordings", json=body)["id"]}


FRESH: dict[tuple[str, str], Callable[[World, str], dict[str, int]]] = {
    ("DELETE", "/projects/{project_id}"): _fresh_project,
    ("DELETE", "/projects/{project_id}/members/{user_id}"): _fresh_member,
    ("DELETE", "/users/{user_id}"): _fresh_user,
    ("DELETE", "/users/{user_id}/tokens/{token_id}"): _fresh_token_of(lambda _: "owner"),
    ("DELETE", "/users/me/tokens/{token_id}"): _fresh_token_of(lambda user: user),
    ("POST", "/jobs/{job_id}/cancel"): _fresh_job,
    ("DELETE", "/planning/sessions/{session_id}"): _fresh_session,
    ("DELETE", "/projects/{project_id}/cameras/{camera_id}"): _fresh_camera,
    ("DELETE", "/projects/{project_id}/images/{image_id}"): _fresh_image,
    ("DELETE", "/projects/{project_id}/instances/{instance_id}"): _fresh_instance,
    ("DELETE", "/projects/{project_id}/annotations/{annotation_id}"): _fresh_annotation,
    ("DELETE", "/projects/{project_id}/masks/{mask_id}"): _fresh_mask,
    ("DELETE", "/projects/{project_id}/recordings/{recording_id}"): _fresh_recording,
}


def path_ids(w: World, key: tuple[str, str], user: str) -> dict[str, int]:
    """The ids a route's path is called with: the world's, a fresh resource where it consumes
    one; `job_id` of the plot route is the experiment's."""
    ids = {
        "project_id": w.project,
        "camera_id": w.camera,
        "image_id": w.image,
        "instance_id": w.instance,
        "annotation_id": w.annotation,
        "mask_id": w.mask,
        "recording_id": w.recording,
        "segmenter_id": w.segmenter,
        "job_id": w.experiment if "experiments" in key[1] else w.job,
        "session_id": w.session,
        "dataset_id": w.dataset,
        "user_id": w.ids["owner"],
        "index": 0,
    }
    if key in FRESH:
        ids.update(FRESH[key](w, user))
    return ids


def answer_class(status: int) -> str:
    return "2xx" if 200 <= status < 300 else str(status)


# --- the tests ------------------------------------------------------------------------------
def test_the_table_lists_every_route_and_only_routes(stack):
    ops = operations(stack.client.app)
    table = documented()
    missing = sorted(set(ops) - set(table))
    assert not missing, f"routes without a row in docs/ACCESS.md: {missing}"
    stale = sorted(set(table) - set(ops))
    assert not stale, f"docs/ACCESS.md rows for routes the app does not serve: {stale}"
    need_body = [k for k, op in ops.items() if op.get("requestBody", {}).get("required")]
    no_body = sorted(k for k in need_body if k not in BODIES)
    assert not no_body, f"routes that take a body without a valid one in BODIES: {no_body}"


@pytest.fixture(scope="module")
def world(stack, tmp_path_factory) -> World:
    return build_world(stack, tmp_path_factory.mktemp("access"))


@pytest.mark.parametrize("user", USERS)
def test_every_route_answers_each_user_as_the_table_says(stack, world, user):
    table = documented()
    wrong = []
    for key in sorted(operations(stack.client.app)):
        method, route = key
        url = API + route.format(**path_ids(world, key, user))
        kwargs = BODIES[key](world, user) if key in BODIES else {}
        r = stack.client.request(method, url, headers=world.headers[user], **kwargs)
        got, want = answer_class(r.status_code), table[key][user]
        if got != want:
            wrong.append(f"{method} {route}: {got} (table: {want}) {r.text[:200]}")
    assert not wrong, f"{user} on {stack.kind}:\n" + "\n".join(wrong)
