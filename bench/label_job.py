"""The label job and the correct route through the real app: images/s, latency and IoU."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

LABEL_VARIANTS = (  # (correction, refine, refine_views, polish)
    ("none", False, 0, False),
    ("cnn", False, 0, False),
    ("cnn", True, 8, False),
    ("cnn", True, 8, True),
)


def bench_label_job(
    *,
    n_views: int = 12,
    seed: int = 2024,
    corrector_options: dict[str, Any] | None = None,
    variants: tuple[tuple[str, bool, int, bool], ...] = LABEL_VARIANTS,
    repeats: int = 3,
) -> dict[str, Any]:
    """images/s of the real label job (960x540, 3 DLOs), without and with the CNN, with the
    settings' job workers (DLOLAB_JOB_THREADS; default one per core, at most 4) in worker
    processes (DLOLAB_JOB_POOL; started before the jobs, `processes_start_s`) or threads.

    Each variant runs `repeats` times in turn (variant by variant, round after round):
    images_per_s is the median, images_per_s_runs every run, stage_seconds the median run's.
    A shared machine's speed swings by a third from minute to minute; one run each ranked the
    variants by the minute they ran in."""
    if repeats < 1:
        raise ValueError("repeats: must be >= 1")
    import torch

    from backend.demo import create_scene_project
    from backend.jobs.label import start_label_processes
    from backend.jobs.runner import run_here
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings
    from workers.synth.scene import make_scene

    torch.set_num_threads(1)
    out: dict[str, Any] = {"images": n_views, "size": "960x540", "dlos": 3}
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(data_dir=Path(tmp))
        runtime = build_runtime(settings)
        upgrade(settings, engine=runtime.engine)
        scene = make_scene(
            seed,
            n_dlos=3,
            n_views=n_views,
            image_size=(960, 540),
            operator_error_m=0.002,
            calib_error=(0.6, 0.004),
        )
        with runtime.session_factory() as s:
            pid = create_scene_project(s, settings, scene, name="bench")
        if corrector_options:
            from workers.labeling.correction import CorrectorOptions, load_default_corrector

            options = CorrectorOptions(**corrector_options)
            runtime.cache["corrector"] = load_default_corrector(options=options)
        # the jobs' worker processes start once per process (a worker starts them at start-up)
        t0 = time.perf_counter()
        start_label_processes(runtime)
        out["processes_start_s"] = round(time.perf_counter() - t0, 2)
        runs: dict[str, list[dict[str, Any]]] = {}
        for _ in range(repeats):
            for correction, refine, refine_views, polish in variants:
                params = {
                    "kind": "label",
                    "correction": correction,
                    "refine": refine,
                    "refine_views": refine_views,
                    "polish": polish,
                    "image_ids": None,
                }
                job = run_here(runtime, pid, params)
                with runtime.session_factory() as s:
                    iou = _job_iou(s, pid, scene)
                key = correction + (f"+refine(views={refine_views or 'all'})" if refine else "")
                key += "+polish" if polish else ""
                runs.setdefault(key, []).append(
                    {
                        "status": job.status,
                        "images_per_s": job.result.get("images_per_s"),
                        "correction_used": job.result.get("correction"),
                        "mean_iou": iou,
                        "threads": job.result.get("threads"),
                        "pool": job.result.get("pool"),
                        "stage_seconds": job.result.get("stage_seconds"),
                        "error": job.error,
                    }
                )
        for key, rs in runs.items():
            ok = [r for r in rs if r["images_per_s"] is not None]
            ok.sort(key=lambda r: r["images_per_s"])
            mid = ok[(len(ok) - 1) // 2] if ok else rs[-1]  # (the lower median: a run's own)
            out[key] = dict(mid, images_per_s_runs=[r["images_per_s"] for r in rs])
            # the masks are the same in every run: a difference would be a bug worth seeing
            out[key]["mean_iou_runs_differ"] = len({r["mean_iou"] for r in rs}) > 1
        runtime.engine.dispose()
    return out


def bench_correct_request(*, seed: int = 2025, repeats: int = 5) -> dict[str, Any]:
    """Latency of `POST .../images/{iid}/correct` through the real app (SQLite, in process) on a
    960x540 image with 3 DLOs: 10 clicks per DLO shifted 4 px to one side plus 1.5 px jitter
    (the corrector bench's protocol); one DLO's clicks per request (a person clicking), and the
    image's 3 saved annotations in one request. Target: within a second."""
    import cv2
    import numpy as np
    import torch
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.migrate import upgrade
    from backend.runtime import build_runtime
    from backend.settings import Settings
    from models.polylines import polyline_tangents
    from workers.labeling.coco import decode_rle
    from workers.labeling.masks import mask_iou
    from workers.labeling.projection import project_points
    from workers.synth.scene import make_single_image

    torch.set_num_threads(1)
    api, token = "/api/v1", "bench-admin"
    h = {"Authorization": f"Bearer {token}"}
    rgb, gt, scene = make_single_image(
        seed, n_dlos=3, image_size=(960, 540), diameter_range=(0.005, 0.012)
    )
    rng = np.random.default_rng(seed)
    clicks, widths = [], []
    for k, dlo in enumerate(scene.dlos):
        uv, _ = project_points(dlo.centreline_robot, scene.T_robot_camera(0), scene.intrinsics)
        uv = uv[np.isfinite(uv).all(1) & (uv > 8).all(1) & (uv < [951, 531]).all(1)]
        if len(uv) < 10 or gt[k].sum() < 200:
            continue
        length = float(np.linalg.norm(np.diff(uv, axis=0), axis=1).sum())
        pick = uv[np.linspace(0, len(uv) - 1, 10).round().astype(int)]
        tg = polyline_tangents(pick)
        shifted = pick + 4.0 * np.stack([tg[:, 1], -tg[:, 0]], 1) + rng.normal(0, 1.5, pick.shape)
        clicks.append((k, np.clip(shifted, 0, [959, 539])))
        widths.append(float(gt[k].sum()) / length)
    out: dict[str, Any] = {"size": "960x540", "dlos": len(clicks), "clicks_per_dlo": 10}
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(data_dir=Path(tmp), admin_token=token)
        runtime = build_runtime(settings)
        upgrade(settings, engine=runtime.engine)
        with TestClient(create_app(settings, runtime=runtime)) as c:
            pid = c.post(
                f"{api}/projects", json={"name": "bench", "categories": ["cable"]}, headers=h
            ).json()["id"]
            _, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            iid = c.post(
                f"{api}/projects/{pid}/images",
                headers=h,
                files={"file": ("v.png", png.tobytes(), "image/png")},
            ).json()["id"]
            for (_, pts), w in zip(clicks, widths, strict=True):
                c.post(
                    f"{api}/projects/{pid}/images/{iid}/annotations",
                    headers=h,
                    json={"category": "cable", "width_px": w, "points": pts.tolist()},
                ).raise_for_status()
            url = f"{api}/projects/{pid}/images/{iid}/correct"

            def post(body: dict[str, Any]) -> tuple[float, dict[str, Any]]:
                t0 = time.perf_counter()
                r = c.post(url, headers=h, json=body)
                r.raise_for_status()
                return time.perf_counter() - t0, r.json()

            # the first request loads the network
            first, _ = post({"points": clicks[0][1].tolist(), "width_px": widths[0]})
            one, ious = [], []
            for _ in range(repeats):
                for (k, pts), w in zip(clicks, widths, strict=True):
                    s, body = post({"points": pts.tolist(), "width_px": w})
                    one.append(s)
                    ious.append(mask_iou(decode_rle(body["masks"][0]["rle"]), gt[k]))
            spline_ious = [
                mask_iou(
                    decode_rle(
                        post({"points": p.tolist(), "width_px": w, "correction": "none"})[1][
                            "masks"
                        ][0]["rle"]
                    ),
                    gt[k],
                )
                for (k, p), w in zip(clicks, widths, strict=True)
            ]
            every = [post({})[0] for _ in range(repeats)]
        runtime.engine.dispose()

    def ms(seconds: float) -> float:
        return round(1000 * float(seconds), 1)

    out.update(
        first_request_ms=ms(first),
        one_dlo_ms_p50=ms(np.median(one)),
        one_dlo_ms_max=ms(np.max(one)),
        image_annotations_ms_p50=ms(np.median(every)),
        image_annotations_ms_max=ms(np.max(every)),
        mean_iou_cnn=round(float(np.mean(ious)), 4),
        mean_iou_spline=round(float(np.mean(spline_ious)), 4),
    )
    return out


def _job_iou(session: Any, project_id: int, scene: Any) -> float:
    """Mean instance IoU of a project's machine masks against the scene's coverage ground truth."""
    import numpy as np
    from sqlalchemy import select

    from backend.orm import Image, Instance, Mask
    from workers.labeling.coco import decode_rle
    from workers.labeling.masks import mask_iou

    images = list(
        session.execute(
            select(Image.id).where(Image.project_id == project_id).order_by(Image.id)
        ).scalars()
    )
    instances = list(
        session.execute(
            select(Instance.id).where(Instance.project_id == project_id).order_by(Instance.id)
        ).scalars()
    )
    ious = []
    for view, image_id in enumerate(images):
        gt = scene.gt_masks(view)
        masks = {
            m.instance_id: m
            for m in session.execute(
                select(Mask).where(Mask.image_id == image_id, Mask.source == "instance")
            ).scalars()
        }
        for k, inst_id in enumerate(instances):
            if gt[k].sum() < 50:
                continue
            m = masks.get(inst_id)
            pred = decode_rle(m.rle) if m is not None else np.zeros_like(gt[k])
            ious.append(mask_iou(pred, gt[k]))
    return round(float(np.mean(ious)), 4)
