"""The `label` job: project every instance into every image, correct, and make the masks."""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import closing
from typing import Any

import numpy as np
from sqlalchemy import delete, select

from backend.imaging import decode_rgb
from backend.jobs.context import JobContext
from backend.orm import Annotation, Camera, Image, Instance, Mask, Project
from backend.services.correction import get_corrector
from backend.services.labeling import calibration_of, camera_intrinsics
from backend.storage import read_bytes
from workers.labeling.coco import encode_rle, rle_area, rle_bbox
from workers.labeling.pipeline import (
    Annotation2D,
    Instance3D,
    centreline_from_touch_points,
    label_image,
)
from workers.labeling.processes import CorrectorProcesses, shared_processes
from workers.labeling.threads import default_threads, ordered_map
from workers.labeling.views import LazyView, correct_and_refine, refined_view_masks

log = logging.getLogger("dlolab.jobs.label")

DECODED_CACHE_BYTES = 512 << 20  # decoded images a label job keeps for reuse, at most


def instances_in_robot_frame(project: Project, rows: list[Instance]) -> list[Instance3D]:
    """Pen points -> robot frame -> centreline (diameter/2 below the touched tops)."""
    calib = calibration_of(project)
    T_rt = np.asarray(calib["T_robot_tracker"], dtype=np.float64)
    out = []
    for inst in rows:
        P = np.asarray(inst.points, dtype=np.float64)
        if inst.frame == "tracker":
            P = P @ T_rt[:3, :3].T + T_rt[:3, 3]
        C = centreline_from_touch_points(P, inst.diameter, table_z=calib["table_z"])
        out.append(Instance3D(id=inst.id, centreline_robot=C, diameter_m=inst.diameter))
    return out


def spread_views(indices: list[int], limit: int) -> list[int]:
    """At most `limit` of `indices`, evenly spread along the recording (all when limit <= 0)."""
    if limit <= 0 or len(indices) <= limit:
        return list(indices)
    picks = np.unique(np.round(np.linspace(0, len(indices) - 1, limit)).astype(int))
    return [indices[i] for i in picks]


def mask_row(
    m: Any,
    image_id: int,
    categories: dict[int, str],
    common: dict[str, Any],
    *,
    correction: str,
    refined: bool,
) -> dict[str, Any]:
    """One LabelMask -> the column values of its Mask row: `common` (project, job, model...)
    plus this mask's; `categories` by instance id (2D annotations: by -id); refined: the
    instance masks come from the multi-view refinement."""
    rle = encode_rle(m.mask)
    inst = m.source == "instance"
    return dict(
        common,
        image_id=image_id,
        source=m.source,
        instance_id=m.source_id if inst else None,
        annotation_id=None if inst else m.source_id,
        category=categories[m.source_id if inst else -m.source_id],
        rle=rle,
        area=rle_area(rle),
        bbox=rle_bbox(rle),
        score=float(m.score),
        correction=correction + ("+refine" if refined and inst else ""),
        info={"depth_m": m.depth} if m.depth is not None else {},
    )


def label_processes(runtime: Any, corrector: Any | None, threads: int) -> CorrectorProcesses | None:
    """The worker processes a label job runs its CNN work in, started once per process (on 2
    cores two processes do 2x the work of one, two threads 1.3-1.5x: the GIL); None (threads)
    with DLOLAB_JOB_POOL=threads, one worker, no corrector, or where processes cannot start."""
    if corrector is None or threads < 2 or runtime.settings.job_pool != "processes":
        return None
    try:
        return shared_processes(corrector, threads)
    except (RuntimeError, OSError) as exc:
        log.info("label.processes_unavailable reason=%s; using threads", exc)
        return None


def start_label_processes(runtime: Any) -> None:
    """Start the label jobs' worker processes now (a worker at start-up: its first job then
    does not wait the ~2-3 s they take)."""
    if runtime.settings.job_pool == "processes":
        threads = runtime.settings.job_threads or default_threads()
        label_processes(runtime, get_corrector(runtime) if threads > 1 else None, threads)


def _mapped(results: Iterator[Any], fn: Callable[[int, Any], Any]) -> Iterator[Any]:
    """fn(i, result) for each of `results`; closing this closes `results` (cancels its work)."""
    with closing(results):
        for i, r in enumerate(results):
            yield fn(i, r)


def run_label(ctx: JobContext) -> dict[str, Any]:
    """Label the project's images; masks of earlier label jobs on these images are replaced."""
    t0 = time.perf_counter()
    want = ctx.params.get("correction", "cnn")
    with ctx.runtime.session_factory() as s:
        project = s.get(Project, ctx.project_id)
        calib = calibration_of(project)
        stmt = select(Image).where(Image.project_id == project.id).order_by(Image.id)
        if ctx.params.get("image_ids"):
            stmt = stmt.where(Image.id.in_(ctx.params["image_ids"]))
        images = list(s.execute(stmt).scalars())
        cameras = {
            c.id: camera_intrinsics(c)
            for c in s.execute(select(Camera).where(Camera.project_id == project.id)).scalars()
        }
        inst_rows = list(
            s.execute(
                select(Instance).where(Instance.project_id == project.id).order_by(Instance.id)
            ).scalars()
        )
        instances = instances_in_robot_frame(project, inst_rows)
        categories = {i.id: i.category for i in inst_rows}
        annotations: dict[int, list[Annotation2D]] = defaultdict(list)
        for a in s.execute(select(Annotation).where(Annotation.project_id == project.id)).scalars():
            annotations[a.image_id].append(
                Annotation2D(id=a.id, uv=np.asarray(a.points, float), width_px=a.width_px)
            )
            categories[-a.id] = a.category
    corrector = get_corrector(ctx.runtime) if want == "cnn" else None
    used = "cnn" if corrector is not None else "none"
    model = getattr(corrector, "model_name", None) if corrector else None
    sha = getattr(corrector, "weights_sha256", None) if corrector else None
    T_fc = np.asarray(calib["T_flange_camera"], dtype=np.float64)
    images_dir = ctx.runtime.settings.images_dir
    refine = bool(ctx.params.get("refine", True)) and corrector is not None and bool(instances)
    threads = ctx.runtime.settings.job_threads or default_threads()
    procs = label_processes(ctx.runtime, corrector, threads)

    common = dict(
        project_id=project.id, origin="machine", model=model, weights_sha256=sha, job_id=ctx.job_id
    )

    def rows_of(image_id: int, masks: list[Any], *, refined: bool = False) -> list[dict[str, Any]]:
        """Masks -> Mask rows (RLE-encoded where they are made, in the worker threads)."""
        return [
            mask_row(m, image_id, categories, common, correction=used, refined=refined)
            for m in masks
        ]

    decoded: dict[str, np.ndarray] = {}  # the refinement's views: the CNN looks at them 3 times
    keep_decoded: set[str] = set()

    def load(key: str) -> np.ndarray:
        img = decoded.get(key)
        if img is None:
            img = decode_rgb(read_bytes(images_dir, key))
            if key in keep_decoded:
                decoded[key] = img
        return img

    per_image: dict[int, list[dict[str, Any]]] = {}
    # Pass 1: masks (or, with refinement, the 2D annotations' masks; the 3D instances of posed
    # views are corrected and refined across views below).
    views: list[tuple[int, str, Any, np.ndarray]] = []  # (image id, key, intr, T_robot_camera)
    loaders: list[Any] = []
    is_posed = [im.camera_id in cameras and im.T_robot_flange is not None for im in images]
    # With refinement the CNN runs on an even spread of at most `refine_views` posed views;
    # every view's instance masks then come from the refined geometry.
    chosen = (
        set(
            spread_views(
                [k for k, p in enumerate(is_posed) if p], int(ctx.params.get("refine_views", 8))
            )
        )
        if refine
        else set()
    )
    # decoded once for all the refinement rounds and the polish, up to DECODED_CACHE_BYTES
    budget = DECODED_CACHE_BYTES
    for k in sorted(chosen):
        budget -= images[k].width * images[k].height * 3
        if budget < 0:
            break
        keep_decoded.add(images[k].storage_key)
    tasks: list[tuple[int, str | None, dict[str, Any]]] = []  # (image id, key to load, args)
    for k, image in enumerate(images):
        intr = cameras.get(image.camera_id) if image.camera_id else None
        posed = is_posed[k]
        T_rc = np.asarray(image.T_robot_flange, float) @ T_fc if posed else None
        anns = annotations.get(image.id, [])
        if refine and posed and instances:
            views.append((image.id, image.storage_key, intr, T_rc))
            loaders.append((lambda key=image.storage_key: load(key)) if k in chosen else None)
            posed = False  # its instance masks come from the refined geometry in pass 2
        if (posed and instances) or anns:
            wants_pixels = corrector is not None
            tasks.append(
                (
                    image.id,
                    image.storage_key if wants_pixels else None,
                    dict(
                        image_shape=(image.height, image.width),
                        intr=intr if posed else None,
                        T_robot_camera=T_rc,
                        instances=instances if posed else [],
                        annotations=anns,
                    ),
                )
            )

    def label_one(task: tuple[int, str | None, dict[str, Any]]) -> list[dict[str, Any]]:
        image_id, key, args = task
        pixels = load(key) if key is not None else None
        masks = label_image(**args, image=pixels, correct=corrector if pixels is not None else None)
        return rows_of(image_id, masks)

    if procs is not None:
        work = _mapped(
            procs.labelled((args, None if key is None else load(key)) for _, key, args in tasks),
            lambda j, masks: rows_of(tasks[j][0], masks),
        )
    else:
        work = ordered_map(label_one, tasks, threads=threads)
    # (closing: a cancelled job's exception stops the pending work at once)
    with closing(work) as done:
        for j, (task, rows_j) in enumerate(zip(tasks, done, strict=True)):
            per_image[task[0]] = rows_j
            ctx.progress(
                (j + 1) / len(tasks) * (0.2 if views else 0.99), f"image {j + 1}/{len(tasks)}"
            )
    stages = {"load_and_pass_one": time.perf_counter() - t0}
    refine_info: dict[str, Any] = {}
    if views:
        t1 = time.perf_counter()
        rounds = int(ctx.params.get("refine_rounds", 2))
        res = correct_and_refine(
            [LazyView(intr, T, ld) for (_, _, intr, T), ld in zip(views, loaders, strict=True)],
            instances,
            corrector,
            rounds=rounds,
            extra_rounds=int(ctx.params.get("refine_extra_rounds", 2)),
            table_z=calib["table_z"],
            progress=lambda f: ctx.progress(0.2 + 0.65 * f, "correcting and refining views"),
            threads=threads,
            processes=procs,
        )
        refine_info = {
            "fallback": res.fallback,
            "inlier_fraction": float(res.inlier_fraction),
            "views": len(views),
            "rounds": int(res.stats.get("rounds", rounds)),
            "median_view_rms_px": float(np.nanmedian(res.per_view_rms_px))
            if len(res.per_view_rms_px)
            else None,
            # the largest of the views' own pose corrections (the reported flange poses' errors)
            "max_view_correction_deg": max(res.stats.get("view_rotation_deg") or [0.0]),
            "max_view_correction_mm": 1000 * max(res.stats.get("view_translation_m") or [0.0]),
        }
        stages["correct_and_refine"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        # Polish: one more CNN pass in every posed view from the refined geometry (within a
        # pixel or two of the DLO now); off, the masks are the refined 3D tubes.
        polish = bool(ctx.params.get("polish", True))
        # a refinement that fell back refined nothing: each view gets its own CNN correction
        own_cnn = polish or res.fallback is not None
        refined_masks = res.fallback is None

        def pass_two(k: int) -> list[dict[str, Any]]:
            image_id, key, intr, _ = views[k]
            pixels = load(key) if own_cnn else None
            masks = refined_view_masks(
                res, k, intr, image=pixels, correct=corrector if own_cnn else None
            )
            return rows_of(image_id, masks, refined=refined_masks)

        if procs is not None:
            items = (
                (res, k, intr, load(key) if own_cnn else None, own_cnn)
                for k, (_, key, intr, _) in enumerate(views)
            )
            work = _mapped(
                procs.refined_masks(items),
                lambda k, masks: rows_of(views[k][0], masks, refined=refined_masks),
            )
        else:
            work = ordered_map(pass_two, range(len(views)), threads=threads)
        with closing(work) as done:
            for k, rows_k in enumerate(done):
                image_id = views[k][0]
                per_image[image_id] = rows_k + per_image.get(image_id, [])
                ctx.progress(0.85 + 0.14 * (k + 1) / len(views), f"masks {k + 1}/{len(views)}")
        decoded.clear()
        refine_info["polished"] = polish
        stages["polish" if polish else "tube_masks"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    rows = [row for image_rows in per_image.values() for row in image_rows]
    # One transaction: the new masks replace the machine masks of these images, or nothing changes.
    with ctx.runtime.session_factory.begin() as s:
        ids = [im.id for im in images]
        for chunk in range(0, len(ids), 500):
            s.execute(
                delete(Mask).where(
                    Mask.image_id.in_(ids[chunk : chunk + 500]), Mask.origin == "machine"
                )
            )
        s.add_all([Mask(**row) for row in rows])
    stages["write"] = time.perf_counter() - t1
    seconds = time.perf_counter() - t0
    return {
        "images": len(images),
        "masks": len(rows),
        "correction": used,
        "correction_requested": want,
        "refined": bool(views),
        "refinement": refine_info,
        "model": model,
        "weights_sha256": sha,
        # the corrector encoder's precision: float32, bfloat16 or int8 (DLOLAB_CORRECTOR_DTYPE)
        "network_dtype": getattr(corrector, "precision", None),
        "seconds": round(seconds, 3),
        "images_per_s": round(len(images) / max(seconds, 1e-9), 2),
        "threads": threads,
        "pool": "processes" if procs is not None else "threads",
        "stage_seconds": {k: round(v, 3) for k, v in stages.items()},
    }
