"""Label a synthetic recording through the REST API and fetch its COCO export.

Shows the whole labelling loop a client runs (contract section 3, "Labelling"): create a project,
register its camera and calibration, import a recording (a zip of posed images plus
`poses.json`, `POST /projects/{pid}/images/import`), add the DLOs labelled once in 3D with the
tracker pen, start a label job, poll its progress and download the COCO export.

Against a running `make run` server (its URL and the admin token it prints):

    .venv/bin/python examples/01_label_recording.py \\
        --url http://127.0.0.1:8000 --token dlo_admin_...

Or fully in process (an app on a temporary SQLite data dir, as tests/conftest.py builds it, plus
one `backend.worker` process for the job):

    .venv/bin/python examples/01_label_recording.py --in-process --out /tmp/coco.json
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

IN_PROCESS_TOKEN = "example-admin-token"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Command-line options (small defaults: a quick run on a laptop CPU)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--url", help="base URL of a running server, e.g. http://127.0.0.1:8000")
    where.add_argument("--in-process", action="store_true", help="build the app in process")
    p.add_argument("--token", help="admin token (with --url; make run prints it)")
    p.add_argument("--views", type=int, default=2, help="images in the recording (default 2)")
    p.add_argument("--dlos", type=int, default=1, help="DLOs in the scene (default 1)")
    p.add_argument("--size", type=int, nargs=2, default=(480, 270), metavar=("W", "H"))
    p.add_argument("--seed", type=int, default=3, help="scene seed (default 3)")
    p.add_argument("--correction", choices=["cnn", "none"], default="cnn")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for the job")
    p.add_argument("--out", type=Path, help="write the COCO JSON here")
    args = p.parse_args(argv)
    if args.url and not args.token:
        p.error("--url needs --token")
    return args


def recording_zip(scene: Any, camera_id: int) -> bytes:
    """A recording archive: view_XX.png per view plus poses.json with each flange pose."""
    buf = io.BytesIO()
    entries = []
    with zipfile.ZipFile(buf, "w") as z:
        for i in range(scene.n_views):
            name = f"view_{i:02d}.png"
            z.writestr(name, scene.image_png(i))
            entries.append({"file": name, "T_robot_flange": scene.T_robot_flange(i).tolist()})
        z.writestr("poses.json", json.dumps({"camera_id": camera_id, "images": entries}))
    return buf.getvalue()


def _ok(r: Any, status: int) -> dict:
    """The JSON body of a response that must have `status`."""
    if r.status_code != status:
        raise RuntimeError(f"{r.request.method} {r.request.url}: {r.status_code} {r.text}")
    return r.json()


def create_labelled_project(client: Any, scene: Any) -> int:
    """Project, camera, calibration, the imported recording and the pen's instances -> pid."""
    pid = _ok(client.post("/projects", json={"name": "example", "categories": ["cable"]}), 201)[
        "id"
    ]
    cam = _ok(client.post(f"/projects/{pid}/cameras", json=scene.intrinsics.to_dict()), 201)["id"]
    calib = {
        "T_robot_tracker": scene.T_robot_tracker_believed.tolist(),
        "T_flange_camera": scene.T_flange_camera_believed.tolist(),
        "table_z": scene.table_z,
    }
    _ok(client.put(f"/projects/{pid}/calibration", json=calib), 200)
    files = {"file": ("recording.zip", recording_zip(scene, cam), "application/zip")}
    images = _ok(client.post(f"/projects/{pid}/images/import", files=files), 201)["images"]
    print(f"project {pid}: imported {len(images)} images")
    for dlo in scene.dlos:
        body = {
            "category": "cable",
            "diameter": dlo.diameter_m,
            "frame": "tracker",
            "points": dlo.keypoints_tracker.tolist(),
        }
        _ok(client.post(f"/projects/{pid}/instances", json=body), 201)
    return pid


def run_label_job(client: Any, pid: int, correction: str, timeout: float) -> dict:
    """Start a label job and poll GET /jobs/{id} until it ends, printing its progress."""
    job = _ok(
        client.post(f"/projects/{pid}/jobs", json={"kind": "label", "correction": correction}), 202
    )
    deadline, last = time.time() + timeout, None
    while job["status"] not in ("succeeded", "failed", "cancelled"):
        if time.time() > deadline:
            raise TimeoutError(f"job {job['id']} still {job['status']} after {timeout} s")
        time.sleep(0.3)
        job = _ok(client.get(f"/jobs/{job['id']}"), 200)
        if (job["status"], job.get("progress")) != last:
            last = (job["status"], job.get("progress"))
            print(f"job {job['id']}: {job['status']} progress={job.get('progress') or 0:.2f}")
    if job["status"] != "succeeded":
        raise RuntimeError(f"job {job['id']} {job['status']}: {job.get('error')}")
    return job


def label_recording(client: Any, args: argparse.Namespace) -> dict:
    """The whole loop on `client` (an httpx-style client whose base URL ends in /api/v1)."""
    from workers.synth.scene import make_scene

    scene = make_scene(args.seed, n_dlos=args.dlos, n_views=args.views, image_size=tuple(args.size))
    pid = create_labelled_project(client, scene)
    run_label_job(client, pid, args.correction, args.timeout)
    coco = _ok(client.get(f"/projects/{pid}/export/coco"), 200)
    print(
        f"COCO export: {len(coco['images'])} images, {len(coco['annotations'])} masks, "
        f"categories {[c['name'] for c in coco['categories']]}"
    )
    return coco


@contextlib.contextmanager
def in_process_client() -> Iterator[Any]:
    """A TestClient on an app built in process over a temporary data dir, with one worker
    process consuming that app's queue (both stopped on exit)."""
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings

    with tempfile.TemporaryDirectory(prefix="dlolab-example-") as tmp:
        settings = Settings(data_dir=Path(tmp), admin_token=IN_PROCESS_TOKEN)
        runtime = build_runtime(settings)
        upgrade(settings, engine=runtime.engine)
        env = {k: v for k, v in os.environ.items() if not k.startswith("DLOLAB_")}
        env.pop("DATABASE_URL", None)
        env.update(DLOLAB_DATA_DIR=tmp, DLOLAB_ADMIN_TOKEN=IN_PROCESS_TOKEN, PYTHONPATH=str(REPO))
        env.setdefault("DLOLAB_JOB_POOL", "threads")  # one small job: no process pool
        worker = subprocess.Popen(
            [sys.executable, "-m", "backend.worker"], cwd=REPO, env=env, stderr=subprocess.DEVNULL
        )
        try:
            app = create_app(settings, runtime=runtime)
            headers = {"Authorization": f"Bearer {IN_PROCESS_TOKEN}"}
            with TestClient(app, base_url="http://testserver/api/v1", headers=headers) as client:
                yield client
        finally:
            worker.send_signal(signal.SIGINT)
            try:
                worker.wait(timeout=10)
            except subprocess.TimeoutExpired:
                worker.kill()
                worker.wait()
            runtime.engine.dispose()


def main(argv: list[str] | None = None) -> dict:
    """Run the example; returns the COCO export (a dict)."""
    args = parse_args(argv)
    if args.in_process:
        with in_process_client() as client:
            coco = label_recording(client, args)
    else:
        import httpx

        headers = {"Authorization": f"Bearer {args.token}"}
        base = args.url.rstrip("/") + "/api/v1"
        with httpx.Client(base_url=base, headers=headers, timeout=60) as client:
            coco = label_recording(client, args)
    if args.out:
        args.out.write_text(json.dumps(coco))
        print(f"wrote {args.out}")
    return coco


if __name__ == "__main__":
    main()
