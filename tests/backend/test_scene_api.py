"""The scene routes (docs/SCENE.md) on the demo project and on planning sessions: frustums,
centrelines, what a refined label job adds, access, versions, thumbnails and the stored
trajectory. SQLite only by default (the routes read what the other tests check on both);
DLOLAB_TEST_SCENE_DBS=sqlite,postgres runs them on PostgreSQL too."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest
from sqlalchemy import select

from tests.conftest import make_user
from workers.viewing.scene import distance_to_polyline

API = "/api/v1"
pytestmark = pytest.mark.parametrize(
    "stack", os.environ.get("DLOLAB_TEST_SCENE_DBS", "sqlite").split(","), indirect=True
)


def _png(h=60, w=90) -> bytes:
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = (0, 0, 255)
    ok, buf = cv2.imencode(".png", img)
    return buf.tobytes()


@pytest.fixture(scope="module")
def demo(stack):
    """The demo project (2 views, 3 cables) and its planning session, seeded on the stack."""
    from backend.demo import seed_demo
    from backend.orm import Job, PlanningSession

    pid = seed_demo(stack.settings, n_views=2)
    with stack.runtime.session_factory() as s:
        job_id = s.execute(select(Job.id).where(Job.project_id == pid)).scalar_one()
        sid = s.execute(select(PlanningSession.id)).scalar_one()
    return {"pid": pid, "job_id": job_id, "sid": sid}


def _scene(stack, pid, headers=None):
    r = stack.client.get(f"{API}/projects/{pid}/scene", headers=headers or stack.admin)
    assert r.status_code == 200, r.text
    return r.json()


def test_demo_scene_frustums_and_centrelines(stack, demo):
    c, h, pid = stack.client, stack.admin, demo["pid"]
    r = c.get(f"{API}/projects/{pid}/scene", headers=h)
    assert r.status_code == 200, r.text
    scene = r.json()
    assert r.headers["etag"] == f'"{scene["version"]}"'
    T_fc = np.asarray(
        c.get(f"{API}/projects/{pid}/calibration", headers=h).json()["T_flange_camera"]
    )
    images = c.get(f"{API}/projects/{pid}/images", headers=h).json()["items"]
    assert [f["image_id"] for f in scene["frustums"]] == [im["id"] for im in images]
    for f, im in zip(scene["frustums"], images, strict=True):
        want = np.asarray(im["T_robot_flange"]) @ T_fc
        assert np.abs(np.asarray(f["T_robot_camera"]) - want).max() < 1e-9
    assert len(scene["instances"]) == 3
    for inst in scene["instances"]:
        P, C = np.asarray(inst["points_robot"]), np.asarray(inst["centreline_robot"])
        assert distance_to_polyline(P, C).max() < inst["diameter"]
    # unchanged: 304 with the same tag (a weak or listed one too)
    for tag in (r.headers["etag"], f"W/{r.headers['etag']}", f'"x", {r.headers["etag"]}'):
        again = c.get(f"{API}/projects/{pid}/scene", headers={**h, "If-None-Match": tag})
        assert again.status_code == 304 and again.headers["etag"] == r.headers["etag"]
    stale = c.get(f"{API}/projects/{pid}/scene", headers={**h, "If-None-Match": '"old"'})
    assert stale.status_code == 200


def test_a_refined_label_job_adds_refined_lines_and_views(stack, demo):
    from backend.jobs.runner import execute_job
    from backend.orm import Refinement

    pid = demo["pid"]
    before = _scene(stack, pid)
    assert before["refinement"] is None
    assert all(i["refined"] is None for i in before["instances"])
    execute_job(stack.runtime, demo["job_id"])  # the seed's label job: cnn, refine
    job = stack.client.get(f"{API}/jobs/{demo['job_id']}", headers=stack.admin).json()
    assert job["status"] == "succeeded" and job["result"]["refined"] is True, job
    after = _scene(stack, pid)
    assert after["version"] != before["version"]
    assert after["refinement"]["job_id"] == demo["job_id"]
    for inst in after["instances"]:
        ref = inst["refined"]
        assert ref is not None and ref["job_id"] == demo["job_id"]
        d = distance_to_polyline(ref["centreline_robot"], inst["centreline_robot"]) * 1000
        assert ref["distance_mm"]["max"] == pytest.approx(d.max())
        assert 0 < ref["distance_mm"]["mean"] < 20  # moved, by millimetres
    for f in after["frustums"]:
        assert f["refined"] is not None and f["n_masks"] >= 1
        T0, T1 = np.asarray(f["T_robot_camera"]), np.asarray(f["refined"]["T_robot_camera"])
        mm = 1000 * np.linalg.norm(T1[:3, 3] - T0[:3, 3])
        assert f["refined"]["correction_mm"] == pytest.approx(mm)
        assert 0 < f["refined"]["correction_mm"] < 50
    with stack.runtime.session_factory() as s:
        rows = s.execute(select(Refinement).where(Refinement.project_id == pid)).scalars().all()
        assert len(rows) == 1 and rows[0].job_id == demo["job_id"]


def _project(stack, headers, name="scene"):
    r = stack.client.post(
        f"{API}/projects", json={"name": name, "categories": ["cable"]}, headers=headers
    )
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    cam = stack.client.post(
        f"{API}/projects/{pid}/cameras",
        json={"width": 90, "height": 60, "fx": 80, "fy": 80, "cx": 45, "cy": 30},
        headers=headers,
    )
    assert cam.status_code == 201, cam.text
    return pid, cam.json()["id"]


def _add_image(stack, headers, pid, cam, data=None, name="a.png"):
    meta = {"camera_id": cam, "T_robot_flange": np.eye(4).tolist()}
    media = "image/jpeg" if name.endswith(".jpg") else "image/png"
    r = stack.client.post(
        f"{API}/projects/{pid}/images",
        headers=headers,
        files={"file": (name, data or _png(), media)},
        data={"meta": json.dumps(meta) if cam else "{}"},
    )
    assert r.status_code == 201, r.text
    return r.json()["id"]


INSTANCE = {
    "category": "cable",
    "diameter": 0.01,
    "frame": "robot",
    "points": [[0.4, 0.0, 0.01], [0.5, 0.02, 0.01], [0.6, 0.0, 0.01]],
}


def test_a_user_sees_only_their_own_projects_scenes(stack):
    alice, _ = make_user(stack, "alice")
    bob, _ = make_user(stack, "bob")
    viewer, viewer_id = make_user(stack, "vera", role="viewer")
    pid, cam = _project(stack, alice)
    iid = _add_image(stack, alice, pid, cam)
    c = stack.client
    for path in ("scene", "trajectory", f"images/{iid}/thumbnail"):
        assert c.get(f"{API}/projects/{pid}/{path}", headers=alice).status_code == 200, path
        assert c.get(f"{API}/projects/{pid}/{path}", headers=bob).status_code == 404, path
        assert c.get(f"{API}/projects/{pid}/{path}", headers=viewer).status_code == 404, path
    body = {"poses": [{"T_robot_flange": np.eye(4).tolist()}]}
    assert c.put(f"{API}/projects/{pid}/trajectory", json=body, headers=bob).status_code == 404
    r = c.post(
        f"{API}/projects/{pid}/members",
        json={"user_id": viewer_id, "role": "viewer"},
        headers=alice,
    )
    assert r.status_code == 201, r.text
    assert _scene(stack, pid, viewer)["frustums"][0]["image_id"] == iid  # viewers read scenes
    assert c.put(f"{API}/projects/{pid}/trajectory", json=body, headers=viewer).status_code == 403
    # a session is its owner's
    r = c.post(
        f"{API}/planning/sessions",
        json={"length": 0.3, "mass": 0.05, "kd": 15, "kb": 0.75, "target": "I"},
        headers=alice,
    )
    sid = r.json()["id"]
    assert c.get(f"{API}/planning/sessions/{sid}/scene", headers=alice).status_code == 200
    assert c.get(f"{API}/planning/sessions/{sid}/scene", headers=bob).status_code == 404
    assert c.get(f"{API}/projects/999999/scene", headers=alice).status_code == 404
    assert c.get(f"{API}/projects/{2**63}/scene", headers=alice).status_code == 422


def test_version_changes_with_images_and_instances_and_not_otherwise(stack):
    from backend.services.scene import project_scene_version

    alice, _ = make_user(stack, "alice")
    pid, cam = _project(stack, alice, "versions")
    other, other_cam = _project(stack, alice, "other")
    c = stack.client

    def version():
        with stack.runtime.session_factory() as s:
            v = project_scene_version(s, pid)
        assert _scene(stack, pid, alice)["version"] == v
        return v

    seen = [version()]

    def changed():
        seen.append(version())
        assert seen[-1] != seen[-2], seen

    assert version() == seen[-1]  # reading changes nothing
    _add_image(stack, alice, other, other_cam)  # another project's image and trajectory
    c.put(f"{API}/projects/{other}/trajectory", json={"poses": []}, headers=alice)
    assert version() == seen[-1]
    iid = _add_image(stack, alice, pid, cam)
    changed()
    r = c.post(f"{API}/projects/{pid}/instances", json=INSTANCE, headers=alice)
    inst = r.json()["id"]
    changed()
    assert len(_scene(stack, pid, alice)["instances"]) == 1
    iid2 = _add_image(stack, alice, pid, cam)
    changed()
    assert c.delete(f"{API}/projects/{pid}/images/{iid2}", headers=alice).status_code == 204
    changed()
    assert seen[-1] == seen[-3]  # the same rows as before iid2: the same scene, the same tag
    r = c.patch(f"{API}/projects/{pid}/instances/{inst}", json={"diameter": 0.02}, headers=alice)
    assert r.status_code == 200, r.text
    changed()
    assert c.delete(f"{API}/projects/{pid}/instances/{inst}", headers=alice).status_code == 204
    changed()
    assert c.delete(f"{API}/projects/{pid}/images/{iid}", headers=alice).status_code == 204
    changed()
    c.put(f"{API}/projects/{pid}/trajectory", json={"poses": []}, headers=alice)
    changed()
    assert version() == seen[-1]


def test_thumbnails_are_small_jpegs_cached_by_sha_and_size(stack, exif_jpeg):
    alice, _ = make_user(stack, "alice")
    pid, cam = _project(stack, alice, "thumbs")
    iid = _add_image(stack, alice, pid, cam)
    c = stack.client
    url = f"{API}/projects/{pid}/images/{iid}/thumbnail"
    r = c.get(url, headers=alice)  # default: 128, more than the 90 x 60 image: as large as it
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    assert cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR).shape == (60, 90, 3)
    r = c.get(url, params={"size": 30}, headers=alice)
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (20, 30, 3)
    assert img[10, 5, 2] > 200 and img[10, 25, 2] < 50  # red left half (BGR), as stored
    sha = c.get(f"{API}/projects/{pid}/images/{iid}", headers=alice).json()["sha256"]
    cached = stack.settings.data_dir / "thumbnails" / f"{sha}-30.jpg"
    assert cached.read_bytes() == r.content
    # served from the cache: the stored file gone, the cached size still comes; a new one 410
    from backend.orm import Image

    with stack.runtime.session_factory() as s:
        key = s.get(Image, iid).storage_key
    (stack.settings.images_dir / key).unlink()
    assert c.get(url, params={"size": 30}, headers=alice).content == r.content
    assert c.get(url, params={"size": 31}, headers=alice).status_code == 410
    for bad in (8, 513, "x"):
        r = c.get(url, params={"size": bad}, headers=alice)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "size"]
    assert c.get(f"{API}/projects/{pid}/images/999999/thumbnail", headers=alice).status_code == 404
    # an EXIF orientation is not applied: the thumbnail has the stored pixel grid (as the frustum)
    grid = np.zeros((40, 80, 3), np.uint8)
    jpg_cam = c.post(
        f"{API}/projects/{pid}/cameras",
        json={"width": 80, "height": 40, "fx": 80, "fy": 80, "cx": 40, "cy": 20},
        headers=alice,
    ).json()["id"]
    jid = _add_image(stack, alice, pid, jpg_cam, exif_jpeg(grid, 6), name="r.jpg")
    r = c.get(f"{API}/projects/{pid}/images/{jid}/thumbnail?size=40", headers=alice)
    assert cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR).shape == (20, 40, 3)


def test_trajectory_put_and_get(stack):
    alice, _ = make_user(stack, "alice")
    pid, _ = _project(stack, alice, "trajectory")
    c = stack.client
    T_fc = np.eye(4)
    T_fc[:3, 3] = [0.0, 0.0, 0.1]
    c.put(
        f"{API}/projects/{pid}/calibration", json={"T_flange_camera": T_fc.tolist()}, headers=alice
    )
    empty = c.get(f"{API}/projects/{pid}/trajectory", headers=alice).json()
    assert empty["poses"] == [] and empty["request"] is None
    req = {
        "center": [0.5, 0, 0],
        "axes": [0.2, 0.2, 0.3],
        "zenith": [0.3, 0.6],
        "azimuth": [0, 3],
        "count": 7,
    }
    planned = c.post(f"{API}/projects/{pid}/trajectory", json=req, headers=alice).json()["poses"]
    r = c.put(f"{API}/projects/{pid}/trajectory", json=req, headers=alice)
    assert r.status_code == 200, r.text
    stored = c.get(f"{API}/projects/{pid}/trajectory", headers=alice).json()
    assert stored == r.json() and stored["request"] == req and len(stored["poses"]) == 7
    for got, want in zip(stored["poses"], planned, strict=True):
        assert np.allclose(got["T_robot_camera"], want["T_robot_camera"], atol=1e-12)
        assert np.allclose(got["T_robot_flange"], want["T_robot_flange"], atol=1e-12)
    scene = _scene(stack, pid, alice)
    assert [p["index"] for p in scene["planned"]] == list(range(7))
    assert np.allclose(scene["planned"][3]["T_robot_camera"], planned[3]["T_robot_camera"])
    # the poses POST gave, sent back as they are
    r = c.put(f"{API}/projects/{pid}/trajectory", json={"poses": planned[:2]}, headers=alice)
    assert r.status_code == 200 and r.json()["request"] is None and len(r.json()["poses"]) == 2
    assert len(_scene(stack, pid, alice)["planned"]) == 2
    # If-Match: only at that version
    version = r.json()["version"]
    stale = c.put(
        f"{API}/projects/{pid}/trajectory",
        json={"poses": []},
        headers={**alice, "If-Match": f'"{version - 1}"'},
    )
    assert stale.status_code == 409
    ok = c.put(
        f"{API}/projects/{pid}/trajectory",
        json={"poses": []},
        headers={**alice, "If-Match": f'"{version}"'},
    )
    assert ok.status_code == 200 and ok.json()["poses"] == []
    # bad input: 422 naming the field
    skew = np.eye(4)
    skew[0, 1] = 0.5
    r = c.put(
        f"{API}/projects/{pid}/trajectory",
        json={"poses": [{"T_robot_flange": np.eye(4).tolist()}, {"T_robot_flange": skew.tolist()}]},
        headers=alice,
    )
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "poses", "1", "T_robot_flange"]
    put = lambda body: c.put(f"{API}/projects/{pid}/trajectory", json=body, headers=alice)  # noqa: E731
    locs = lambda r: [e["loc"] for e in r.json()["detail"]]  # noqa: E731
    assert locs(put({**req, "count": 0})) == [["body", "count"]]
    assert locs(put({"poses": [{}] * 10_001})) == [["body", "poses"]]
    assert locs(put({"poses": [{"T_robot_flange": [[1.0]]}]})) == [
        ["body", "poses", 0, "T_robot_flange"]
    ]
    r = put({k: v for k, v in req.items() if k != "axes"})
    assert r.status_code == 422 and "axes: required" in r.text, r.text
    r = put({**req, "poses": []})
    assert r.status_code == 422 and "not both" in r.text, r.text
    assert c.get(f"{API}/projects/{pid}/trajectory", headers=alice).json()["poses"] == []


def test_session_scene_and_step_motion(stack, demo):
    c, h, sid = stack.client, stack.admin, demo["sid"]
    r = c.get(f"{API}/planning/sessions/{sid}/scene", headers=h)
    assert r.status_code == 200, r.text
    scene = r.json()
    session = c.get(f"{API}/planning/sessions/{sid}", headers=h).json()
    steps = c.get(f"{API}/planning/sessions/{sid}/steps", headers=h).json()
    steps = steps["items"] if isinstance(steps, dict) else steps
    assert np.allclose(np.asarray(scene["target"])[:, :2], session["target"])
    assert np.allclose(np.asarray(scene["target"])[:, 2], 0.0)
    s0, api0 = scene["steps"][0], steps[0]
    assert s0["index"] == 0 and np.allclose(np.asarray(s0["observed"])[:, :2], api0["observed"])
    assert np.allclose(np.asarray(s0["predicted"])[:, :2], api0["predicted"])
    a = api0["action"]
    assert s0["action"] == a and s0["grasped_edge"] == [a["edge"], a["edge"] + 1]
    obs = np.asarray(api0["observed"])
    mid = (obs[a["edge"]] + obs[a["edge"] + 1]) / 2
    assert np.allclose(s0["arrow"]["from"][:2], mid)
    assert np.allclose(np.subtract(s0["arrow"]["to"], s0["arrow"]["from"]), [a["dx"], a["dy"], 0])
    assert api0["plan"] == s0["plan"]  # the step's own plan (the session has the plane z = 0)
    grasp = np.asarray(s0["plan"]["grasp"])
    radius = session["options"].get("diameter", 0.0) / 2  # the grasp is on the centreline
    assert np.allclose(grasp[:3, 3], [*mid, radius]) and np.allclose(grasp[:3, 2], [0, 0, -1])
    # the motion under the step's action
    r = c.get(f"{API}/planning/sessions/{sid}/steps/0/motion", headers=h)
    assert r.status_code == 200, r.text
    frames = np.asarray(r.json()["frames"])
    assert frames.shape[1:] == (16, 3) and np.allclose(frames[0, :, :2], obs)
    assert np.allclose(frames[-1, :, :2], api0["predicted"], atol=0.02)  # the model's result
    # versions: an observation changes it; 304 while unchanged
    tag = r0 = c.get(f"{API}/planning/sessions/{sid}/scene", headers=h).headers["etag"]
    assert (
        c.get(
            f"{API}/planning/sessions/{sid}/scene", headers={**h, "If-None-Match": tag}
        ).status_code
        == 304
    )
    r = c.post(
        f"{API}/planning/sessions/{sid}/observations",
        json={"shape": api0["predicted"], "plan": False},
        headers=h,
    )
    assert r.status_code == 201, r.text
    scene = c.get(f"{API}/planning/sessions/{sid}/scene", headers=h)
    assert scene.headers["etag"] != r0 and len(scene.json()["steps"]) == 2
    last = scene.json()["steps"][1]
    assert last["plan"] is None and last["hold_reason"] and r.json()["plan"] is None
    assert c.get(f"{API}/planning/sessions/{sid}/steps/1/motion", headers=h).status_code == 404
    assert c.get(f"{API}/planning/sessions/{sid}/steps/9/motion", headers=h).status_code == 404
    assert c.get(f"{API}/planning/sessions/{sid}/steps/-1/motion", headers=h).status_code == 422


def test_the_refinement_row_is_written_only_by_the_attempt_that_owns_the_job(stack):
    """write_masks adds the Refinement row inside its fenced transaction: an attempt that lost
    the job writes none (nor masks), the owner writes it with the masks."""
    from types import SimpleNamespace

    from backend.jobs.context import JobLost
    from backend.jobs.label import write_masks
    from backend.orm import Refinement

    pid, _ = _project(stack, stack.admin, "fenced")

    class Ctx:
        runtime, job_id, report, lost = stack.runtime, None, {}, True

        def fenced(self, _session):
            if self.lost:
                raise JobLost("another attempt owns the job")

    ctx = Ctx()
    run = SimpleNamespace(ctx=ctx, inputs=SimpleNamespace(images=[], project_id=pid))
    record = {"instances": [{"id": 1, "centreline_robot": [[0, 0, 0]]}], "views": [], "info": {}}

    def rows():
        with stack.runtime.session_factory() as s:
            return s.execute(select(Refinement).where(Refinement.project_id == pid)).scalars().all()

    with pytest.raises(JobLost):
        write_masks(run, {}, record)  # type: ignore[arg-type]
    assert rows() == []
    ctx.lost = False
    assert write_masks(run, {}, record) == 0  # type: ignore[arg-type]
    assert [r.instances for r in rows()] == [record["instances"]]


def test_a_recording_with_its_own_calibration_is_drawn_with_it(stack):
    """An image and a tracker-frame instance of a recording that sets its own hand-eye and
    tracker calibration: the frustum is at T_robot_flange @ the recording's T_flange_camera, the
    pen points go through the recording's T_robot_tracker; the default recording's keep the
    project's; and setting the recording's calibration changes the scene's version."""
    from backend.services.scene import project_scene_version

    alice, _ = make_user(stack, "alice")
    pid, cam = _project(stack, alice, "recording-calibration")
    c = stack.client
    rid = c.post(f"{API}/projects/{pid}/recordings", json={"name": "B"}, headers=alice).json()["id"]

    def shifted(x=0.0, y=0.0, z=0.0):
        T = np.eye(4)
        T[:3, 3] = (x, y, z)
        return T

    flange = shifted(0.4, 0.0, 0.5)
    for recording in (None, rid):
        meta = {"camera_id": cam, "T_robot_flange": flange.tolist()}
        if recording:
            meta["recording_id"] = recording
        r = c.post(
            f"{API}/projects/{pid}/images",
            headers=alice,
            files={"file": ("a.png", _png(), "image/png")},
            data={"meta": json.dumps(meta)},
        )
        assert r.status_code == 201, r.text
        body = {**INSTANCE, "frame": "tracker"}
        if recording:
            body["recording_id"] = recording
        assert (
            c.post(f"{API}/projects/{pid}/instances", json=body, headers=alice).status_code == 201
        )
    with stack.runtime.session_factory() as s:
        before = project_scene_version(s, pid)
    own = {"T_flange_camera": shifted(z=0.1).tolist(), "T_robot_tracker": shifted(y=0.05).tolist()}
    r = c.put(f"{API}/projects/{pid}/recordings/{rid}/calibration", json=own, headers=alice)
    assert r.status_code == 200, r.text
    scene = _scene(stack, pid, alice)
    assert scene["version"] != before
    by_rec = {f["recording_id"]: f for f in scene["frustums"]}
    assert np.allclose(by_rec[None]["T_robot_camera"], flange)  # the project's: identity
    assert np.allclose(by_rec[rid]["T_robot_camera"], flange @ shifted(z=0.1))
    inst = {i["recording_id"]: np.asarray(i["points_robot"]) for i in scene["instances"]}
    pen = np.asarray(INSTANCE["points"])
    assert np.allclose(inst[None], pen) and np.allclose(inst[rid], pen + [0.0, 0.05, 0.0])
