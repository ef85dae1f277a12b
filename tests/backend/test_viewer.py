"""The 3D view: elements from hand-made scene dicts and their diff, tickets (single use,
expiry, role cap, 404 for others'), and that a visitor who has not signed in is sent no
project name or data."""

from __future__ import annotations

import socket
import time
from datetime import timedelta

import numpy as np
import pytest

from backend.viewer.elements import (
    FRUSTUM_CHUNK,
    MAX_THUMBNAILS,
    build_elements,
    diff,
    matrices_to_wxyz,
    tube_mesh,
)
from backend.viewer.painter import nearest_on_ray


def _pose(x: float) -> list[list[float]]:
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]  # looking down
    T[:3, 3] = [x, 0.0, 0.5]
    return T.tolist()


def project_scene(n_images: int = 3) -> dict:
    """A hand-made project scene in the docs/SCENE.md format."""
    return {
        "kind": "project",
        "project": {"id": 1, "name": "hand-made"},
        "frame": "robot",
        "units": "m",
        "version": "v1",
        "robot": {"T_robot_base": np.eye(4).tolist()},
        "table": {"z": 0.0, "center": [0.4, 0.0, 0.0], "size": [0.8, 0.6]},
        "tracker": {"T_robot_tracker": np.eye(4).tolist()},
        "frustums": [
            {
                "image_id": 10 + k,
                "file_name": f"v{k}.png",
                "camera_id": 1,
                "T_robot_camera": _pose(0.01 * k),
                "fov_y": 0.8,
                "aspect": 1.5,
                "width": 640,
                "height": 480,
                "thumbnail_url": f"/projects/1/images/{10 + k}/thumbnail",
                "app_url": f"/#/p/1/i/{10 + k}",
                "n_masks": 2,
                "refined": {
                    "T_robot_camera": _pose(0.01 * k + 0.002),
                    "correction_mm": 2.0,
                    "correction_deg": 0.3,
                }
                if k == 0
                else None,
            }
            for k in range(n_images)
        ],
        "planned": [{"index": 0, "T_robot_camera": _pose(0.3), "fov_y": 0.8, "aspect": 1.5}],
        "instances": [
            {
                "id": 5,
                "category": "cable",
                "diameter": 0.006,
                "color": [200, 40, 40],
                "points_robot": [[0.3, 0.0, 0.006], [0.4, 0.02, 0.006], [0.5, 0.0, 0.006]],
                "centreline_robot": [[0.3, 0.0, 0.003], [0.4, 0.02, 0.003], [0.5, 0.0, 0.003]],
                "refined": {
                    "centreline_robot": [[0.3, 0.001, 0.003], [0.5, 0.001, 0.003]],
                    "job_id": 1,
                    "distance_mm": {"mean": 1.2, "max": 2.5},
                },
            }
        ],
        "refinement": None,
    }


def session_scene() -> dict:
    """A hand-made planning session scene with two steps."""
    line = [[0.3 + 0.02 * i, 0.0, 0.0] for i in range(16)]
    bent = [[0.3 + 0.02 * i, 0.001 * i * i, 0.0] for i in range(16)]
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
    plan = {k: T.tolist() for k in ("pre_grasp", "grasp", "place", "retreat")}
    step = {
        "index": 0,
        "error": 0.02,
        "observed": line,
        "predicted": bent,
        "action": {"edge": 3, "dx": 0.02, "dy": 0.03, "dtheta": 0.2},
        "grasped_edge": [3, 4],
        "arrow": {"from": [0.37, 0.0, 0.0], "to": [0.39, 0.03, 0.0]},
        "arc": {"center": [0.37, 0.0, 0.0], "radius": 0.03, "start": 0.0, "dtheta": 0.2},
        "plan": {**plan, "frame": "robot", "gripper_width": 0.02, "duration_s": 1.0},
        "hold_reason": None,
    }
    return {
        "kind": "session",
        "session": {"id": 3, "name": "s", "project_id": None, "length": 0.3, "mass": 0.05},
        "frame": "robot",
        "units": "m",
        "version": "s1",
        "table": {"z": 0.0, "center": [0.45, 0.0, 0.0], "size": [0.6, 0.6]},
        "target": bent,
        "steps": [step, {**step, "index": 1, "observed": bent, "arrow": None, "arc": None}],
    }


# --- pure: elements and their diff -----------------------------------------------------------


def test_project_elements_cover_every_layer():
    els = build_elements(project_scene())
    names = set(els)
    assert {"/table/plane", "/frames/robot", "/frames/tracker"} <= names
    assert {"/frustums/c0/mesh", "/frustums/c0/edges", "/planned/c0/mesh"} <= names
    assert "/refined_frustums/c0/mesh" in names and "/refined_frustums/labels/img10" in names
    assert {"/instances/i5/pen", "/instances/i5/tube", "/instances/i5/refined"} <= names
    assert "1.2 mm mean" in els["/instances/i5/refined_label"].args["text"]
    assert "2.0 mm 0.30 deg" == els["/refined_frustums/labels/img10"].args["text"]
    assert els["/frustums/c0/mesh"].meta["click_ids"] == [10, 11, 12]
    assert {f"/thumbnails/img{i}" for i in (10, 11, 12)} <= names
    assert els["/instances/i5/tube"].args["color"] == (200, 40, 40)


def test_layers_turn_elements_off():
    only = build_elements(project_scene(), {"frustums"})
    assert all(n.startswith("/frustums/") for n in only)
    assert build_elements(project_scene(), set()) == {}
    assert build_elements(None) == {}


def test_diff_adds_updates_and_removes_by_name():
    a = build_elements(project_scene())
    drawn = {n: e.digest for n, e in a.items()}
    assert diff(drawn, a).empty
    scene = project_scene()
    scene["instances"][0]["points_robot"][0][0] += 0.01
    scene["frustums"].pop()  # image 12 deleted
    b = build_elements(scene)
    d = diff(drawn, b)
    assert "/instances/i5/pen" in d.updated
    assert "/frustums/c0/mesh" in d.updated  # its chunk changed
    assert "/thumbnails/img12" in d.removed
    assert "/instances/i5/tube" not in d.updated  # the centreline did not move
    assert not d.added


def test_frustums_go_in_chunks_and_thumbnails_are_capped():
    n = FRUSTUM_CHUNK * 2 + 5
    els = build_elements(project_scene(n))
    meshes = [k for k in els if k.startswith("/frustums/") and k.endswith("/mesh")]
    assert len(meshes) == 3
    assert sum(len(els[m].meta["click_ids"]) for m in meshes) == n
    assert sum(k.startswith("/thumbnails/") for k in els) == min(n, MAX_THUMBNAILS)
    # one image more changes only the last chunk
    before = {k: e.digest for k, e in els.items() if k.startswith("/frustums/")}
    scene = project_scene(n + 1)
    after = {k: e for k, e in build_elements(scene).items() if k.startswith("/frustums/")}
    assert set(diff(before, after).updated) == {"/frustums/c2/mesh", "/frustums/c2/edges"}


def test_session_elements_follow_the_picked_step():
    scene = session_scene()
    last = build_elements(scene)
    assert {
        "/planning/target/nodes",
        "/planning/observed/links",
        "/planning/predicted/nodes",
    } <= set(last)
    assert "/planning/arrow" not in last  # step 1 has none
    first = build_elements(scene, step=0)
    assert {"/planning/arrow", "/planning/arc", "/planning/grasped_edge"} <= set(first)
    assert {f"/planning/gripper/{k}" for k in ("pre_grasp", "grasp", "place", "retreat")} <= set(
        first
    )
    seg = first["/planning/grasped_edge"].args["points"]
    assert np.allclose(seg[0, :, 0], [0.36, 0.38], atol=1e-6)
    arc = first["/planning/arc"].args["points"]
    assert np.allclose(np.linalg.norm(arc[:, :2] - [0.37, 0.0], axis=1), 0.03, atol=1e-5)
    assert d_changed(first, scene, step=1)


def d_changed(first: dict, scene: dict, *, step: int) -> bool:
    """Whether moving the slider to `step` changes the observed shape's nodes."""
    drawn = {n: e.digest for n, e in first.items()}
    return "/planning/observed/nodes" in diff(drawn, build_elements(scene, step=step)).updated


def test_geometry_helpers():
    from scipy.spatial.transform import Rotation

    R = Rotation.random(20, random_state=1).as_matrix()
    T = np.tile(np.eye(4), (20, 1, 1))
    T[:, :3, :3] = R
    q = matrices_to_wxyz(T)
    back = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    assert np.allclose(back, R, atol=1e-9) and (q[:, 0] >= 0).all()
    verts, faces = tube_mesh(np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0.05, 0]]), 0.003)
    assert verts.shape == (24, 3) and faces.max() < 24
    d = np.linalg.norm(verts[:8] - [0, 0, 0], axis=1)
    assert np.allclose(d, 0.003, atol=1e-6)
    with pytest.raises(ValueError, match="at least 2"):
        tube_mesh(np.zeros((1, 3)), 0.01)
    pos = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0]])
    assert nearest_on_ray([0.5, 0, 0], [0, 0, 1], pos) == 1
    assert nearest_on_ray([0.5, 0, 2], [0, 0, 1], pos) is None  # both behind the ray


# --- tickets ----------------------------------------------------------------------------------


def _headers(stack, name: str, role: str = "annotator") -> tuple[dict, int]:
    from tests.conftest import make_user

    return make_user(stack, name, role=role)


def _ticket_of(url: str) -> str:
    from urllib.parse import parse_qs, urlparse

    ws = parse_qs(urlparse(url).query)["websocket"][0]
    assert ws.startswith("ws://")
    return ws.rsplit("/ticket/", 1)[1]


def test_tickets_single_use_expiry_role_cap_and_404(stack):
    from backend.viewer.tickets import consume_ticket

    owner, owner_id = _headers(stack, "vt-owner")
    stranger, _ = _headers(stack, "vt-stranger")
    pid = stack.client.post(
        "/api/v1/projects", json={"name": "vt-project", "categories": ["c"]}, headers=owner
    ).json()["id"]
    r = stack.client.post("/api/v1/viewer/tickets", json={"project_id": pid}, headers=owner)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["url"].startswith(stack.settings.public_viewer_url + "/?websocket=")
    token = owner["Authorization"].split()[1]
    assert token not in body["url"]
    plain = _ticket_of(body["url"])
    with stack.runtime.session_factory() as s:
        used = consume_ticket(s, plain)
        assert used is not None and used.project_id == pid
        assert used.principal.user_id == owner_id and used.principal.role == "annotator"
        assert consume_ticket(s, plain) is None  # single use
    # others' projects and sessions: 404, as the API
    r = stack.client.post("/api/v1/viewer/tickets", json={"project_id": pid}, headers=stranger)
    assert r.status_code == 404
    r = stack.client.post("/api/v1/viewer/tickets", json={"session_id": 999999}, headers=owner)
    assert r.status_code == 404
    assert stack.client.post("/api/v1/viewer/tickets", json={}).status_code == 401
    # a viewer-capped token's ticket signs in as a viewer
    capped = stack.client.post(
        "/api/v1/users/me/tokens", json={"role": "viewer"}, headers=owner
    ).json()["token"]
    r = stack.client.post(
        "/api/v1/viewer/tickets",
        json={"project_id": pid},
        headers={"Authorization": f"Bearer {capped}"},
    )
    assert r.status_code == 201
    with stack.runtime.session_factory() as s:
        used = consume_ticket(s, _ticket_of(r.json()["url"]))
        assert used is not None and used.principal.role == "viewer"
    # expired after 60 s
    r = stack.client.post("/api/v1/viewer/tickets", headers=owner)
    assert r.status_code == 201
    plain = _ticket_of(r.json()["url"])
    with stack.runtime.session_factory() as s:
        from backend.orm import utcnow

        late = utcnow() + timedelta(seconds=61)
        assert consume_ticket(s, plain, now=late) is None
        assert consume_ticket(s, plain) is not None
        assert consume_ticket(s, "vt_not-a-ticket") is None


# --- the server: nothing before sign-in -------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture()
def viewer_app(tmp_path):
    """A ViewerApp on a fresh SQLite database with one project of 3 posed images."""
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings
    from backend.viewer.server import ViewerApp
    from bench.viewer import build_project

    settings = Settings(data_dir=tmp_path, admin_token="viewer-test-admin-token")
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    with runtime.session_factory() as s:
        pid = build_project(s, settings, n_images=3, n_instances=2)
    app = ViewerApp(settings, runtime.session_factory, port=_free_port())
    yield app, pid, runtime
    app.stop()
    runtime.engine.dispose()


def test_a_visitor_who_has_not_signed_in_gets_no_project(viewer_app):
    """A raw websocket client (as a browser's) receives the sign-in modal and nothing of the
    project: not its name, not a frustum."""
    import viser
    from websockets.sync.client import connect

    app, pid, _ = viewer_app
    app.poll_once()
    received = b""
    with connect(
        f"ws://127.0.0.1:{app.port}/",
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        open_timeout=10,
    ) as ws:
        deadline = time.time() + 2.0
        while time.time() < deadline:
            try:
                msg = ws.recv(timeout=0.3)
            except TimeoutError:
                continue
            received += msg if isinstance(msg, bytes) else msg.encode()
    assert b"viewer-bench" not in received
    assert b"CameraFrustum" not in received and b"BatchedMeshes" not in received
    # no visitor can open viser's public share tunnel to this loopback-bound server
    from viser import _messages

    handlers = app.server._websock_server._incoming_handlers
    assert _messages.ShareUrlRequest not in handlers
    # the server's shared scope holds nothing of it either
    persistent = app.server._websock_server._broadcast_buffer.message_from_id
    blob = repr(list(persistent.values())).encode()
    assert b"viewer-bench" not in blob and b"view0" not in blob


def test_sign_in_draws_only_what_the_principal_may_see(viewer_app):
    """A ClientView (drawn into the server's own scope here) signs in with a token, sees its
    own projects only, draws one, redraws on a change, and signs out to nothing."""
    from backend.orm import Instance, Project
    from backend.viewer.client import ClientView
    from bench.viewer import LocalClient

    app, pid, runtime = viewer_app
    with runtime.session_factory.begin() as s:
        from backend.auth import create_user

        user, token = create_user(s, name="viewer-user", role="viewer")
        uid = user.id
        mine = Project(name="mine", categories=["c"], owner_id=uid)
        s.add(mine)
        s.flush()
        mine_id = mine.id
    view = ClientView(app, LocalClient(app.server), address="test")
    view.show_sign_in()
    view._try_token("wrong")
    assert view.signed is None
    view._try_token(token)
    assert view.signed is not None and view.signed.principal.user_id == uid
    labels = set(view.choices)
    assert any("mine" in label for label in labels)
    assert not any("viewer-bench" in label for label in labels)
    view.open("project", pid)  # not theirs: nothing drawn
    assert view.painter.drawn == {}
    view.sign_out()
    # an admin sees the bench project and gets it drawn
    view._try_token("viewer-test-admin-token")
    view.open("project", pid)
    drawn = dict(view.painter.drawn)
    assert "/frustums/c0/mesh" in drawn and "/thumbnails/img1" in drawn
    assert any(n.startswith("/instances/") for n in drawn)
    assert view.refresh() is False  # nothing changed
    with runtime.session_factory.begin() as s:
        inst = s.query(Instance).filter(Instance.project_id == pid).first()
        inst.points = (np.asarray(inst.points) + [0, 0.01, 0]).tolist()
    assert view.refresh() is True
    changed = {n for n, d in view.painter.drawn.items() if drawn.get(n) != d}
    assert changed and not any(n.startswith("/frustums/") for n in changed)
    # a deleted instance leaves the view at the next poll
    with runtime.session_factory.begin() as s:
        gone = s.query(Instance).filter(Instance.project_id == pid).order_by(Instance.id).first()
        gone_prefix = f"/instances/i{gone.id}/"
        assert any(n.startswith(gone_prefix) for n in view.painter.drawn)
        s.delete(gone)
    assert view.refresh() is True
    assert not any(n.startswith(gone_prefix) for n in view.painter.drawn)
    assert any(n.startswith("/instances/") for n in view.painter.drawn)
    # a clicked frustum's panel: its image with its masks (in the instance's colour) and the
    # web app link
    from pycocotools import mask as mask_utils

    from backend.orm import Mask

    image_id = int(view.scene["frustums"][0]["image_id"])
    inst0 = view.scene["instances"][0]
    full = np.zeros((90, 160), np.uint8)
    full[:, :80] = 1  # the left half
    rle = mask_utils.encode(np.asfortranarray(full))
    rle["counts"] = rle["counts"].decode()
    with runtime.session_factory.begin() as s:
        s.add(
            Mask(
                project_id=pid,
                image_id=image_id,
                source="instance",
                instance_id=int(inst0["id"]),
                category="cable",
                rle=rle,
                area=int(full.sum()),
                bbox=[0, 0, 80, 90],
            )
        )
    view._picked(None, image_id)
    assert "Open in the web app" in view.controls["image_md"].content
    assert "1 masks" in view.controls["image_md"].content
    panel = view.controls["image"].image.astype(int)
    tint = np.asarray(inst0["color"]) - 128
    left, right = panel[:, :70].mean((0, 1)), panel[:, 90:].mean((0, 1))
    assert float((left - right) @ tint) > 0  # the masked half leans to the instance colour
    view.sign_out()
    assert view.painter.drawn == {} and view.signed is None
    assert any(f"#{mine_id})" in label for label in labels)


def test_a_ticket_link_signs_in_on_connect(viewer_app):
    """The websocket path /ticket/<t> signs the tab in on the ticket's project, once."""
    from backend.viewer.client import ClientView
    from backend.viewer.tickets import mint_ticket
    from bench.viewer import LocalClient

    app, pid, runtime = viewer_app
    with runtime.session_factory.begin() as s:
        from backend.auth import Principal, create_user

        user, _ = create_user(s, name="ticket-user", role="admin")
        principal = Principal(user_id=user.id, name=user.name, role="admin")
    with runtime.session_factory() as s:
        plain, _ = mint_ticket(s, principal, project_id=pid)

    client = LocalClient(app.server, client_id=12345)
    app.request_path = lambda _cid: f"/ticket/{plain}"  # type: ignore[method-assign]
    app._connected(client)
    view: ClientView = app.views[12345]
    assert view.signed is not None and view.choice is not None and view.choice.id == pid
    assert "/frustums/c0/mesh" in view.painter.drawn
    view.sign_out()
    app._connected(client)  # the same link again: used
    assert app.views[12345].signed is None


class _Handle:
    def __init__(self, log: list, name: str) -> None:
        self.log, self.name, self.clicks = log, name, []

    def on_click(self, cb):
        self.clicks.append(cb)
        return cb

    def remove(self) -> None:
        self.log.append(("remove", self.name))


class _Scene:
    """Records the painter's viser calls (any add_* method) and hands out handles."""

    def __init__(self) -> None:
        self.log: list = []
        self.handles: dict = {}

    def __getattr__(self, method: str):
        def add(name: str, *args, **kwargs):
            self.log.append((method, name))
            self.handles[name] = _Handle(self.log, name)
            return self.handles[name]

        return add


def test_painter_sends_the_difference_and_maps_clicks_to_images():
    from types import SimpleNamespace

    from backend.viewer.painter import Painter

    scene, picked = _Scene(), []
    painter = Painter(scene, on_pick=lambda client, image_id: picked.append(image_id))
    first = build_elements(project_scene())
    painter.draw(first)
    labels = {"/frames/robot/label", "/frames/tracker/label"}  # (children of their frames)
    assert {name for _, name in scene.log} == set(first) | labels
    scene.log.clear()
    assert painter.draw(first).empty and scene.log == []
    changed = project_scene()
    changed["frustums"].pop()
    painter.draw(build_elements(changed))
    assert ("remove", "/thumbnails/img12") in scene.log
    assert ("add_batched_meshes_simple", "/frustums/c0/mesh") in scene.log
    assert not any(name.startswith("/instances/") for _, name in scene.log)
    (click,) = scene.handles["/frustums/c0/mesh"].clicks
    click(
        SimpleNamespace(
            client=None, instance_index=1, ray_origin=(0, 0, 0), ray_direction=(0, 0, 1)
        )
    )
    # no instance index: the frustum nearest the ray (image 10 sits at x = 0, z = 0.5)
    click(
        SimpleNamespace(
            client=None, instance_index=None, ray_origin=(0, 0, 2), ray_direction=(0, 0, -1)
        )
    )
    assert picked == [11, 10]
    painter.clear()
    assert painter.drawn == {} and painter.handles == {}
