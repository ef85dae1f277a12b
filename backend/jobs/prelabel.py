"""A `label` job with `segmenter`: pre-label the project's images (or `image_ids`) with a
trained segmenter's instance masks, stored as machine masks with the model's score.

Each mask is its own DLO (`source` "segmenter", no instance or annotation), `model`
"segmenter:<id>", `weights_sha256` the model file's hash, `review` "pending": it enters the
review queue like any other machine mask. A new run replaces the segmenter's pending machine
masks of its images; the reviewed ones stay (accepted and rejected), and a prediction that
is one of them again (IoU >= REVIEWED_IOU, or that share of it inside one: `same_dlo`) is
not stored again: a rejected mask is never recreated, an accepted one never doubled. The
other label job's masks (instances, annotations) are left as they are, and a prediction of a
DLO one of them (not rejected) already covers is not stored either (the export would hold
the DLO twice).

Then, where a recording of the job's images has 3D instances and at least MIN_FIT_VIEWS posed
views with a segmenter mask, its instances are fitted to the masks across those views: the
label job's multi-view refinement with the masks as its observations (each projected point
snapped onto the mask: `workers.labeling.mask_snap`) and the pen touches as its priors; a
Refinement row records the refined centrelines and view poses (the 3D view draws them), the
result's `fitted` says what each recording's fit did.
"""

from __future__ import annotations

import time
from functools import partial
from typing import Any

import numpy as np
from sqlalchemy import and_, delete, or_, select

from backend.imaging import ImageRejected, decode_rgb
from backend.jobs.context import JobContext, JobInputError, keep_present
from backend.orm import Camera, Image, Instance, Mask, Project, Refinement, Segmenter
from backend.schemas_labeling import LabelJobParams
from backend.services.cameras import camera_intrinsics
from backend.services.instances import centrelines_in_robot_frame
from backend.services.recordings import calibrations_by_recording
from backend.services.segmenters import SOURCE, predict_instances
from backend.storage import read_bytes
from workers.labeling.coco import decode_rle, encode_rle, rle_area, rle_bbox

REVIEWED_IOU = 0.5  # a prediction this close to a reviewed segmenter mask is that DLO again
MIN_FIT_VIEWS = 2  # posed views with a segmenter mask a recording's instances are fitted over


def same_dlo(pred: np.ndarray, mask: np.ndarray) -> bool:
    """Whether a predicted (H, W) bool mask is the DLO of `mask` again: at least REVIEWED_IOU
    of the prediction inside it (a piece of that DLO, or the whole: an IoU >= REVIEWED_IOU
    implies it, as the intersection >= IoU x the union >= IoU x the prediction's area)."""
    area = int(pred.sum())
    return area > 0 and int(np.logical_and(pred, mask).sum()) >= REVIEWED_IOU * area


def new_predictions(found: list[Any], reviewed: list[np.ndarray]) -> tuple[list[Any], int]:
    """The predictions (models.segmenter.InstancePrediction) that are no reviewed mask of the
    image again (`same_dlo` with none), and how many were."""
    kept = [p for p in found if not any(same_dlo(p.mask, r) for r in reviewed)]
    return kept, len(found) - len(kept)


def _inputs(ctx: JobContext, params: LabelJobParams) -> tuple[Segmenter, list[Image], str]:
    """The model (the project's: JobInputError otherwise), the images in id order and the
    category the masks get (the project's first; "dlo" without one)."""
    with ctx.runtime.session_factory() as s:
        project = s.get(Project, ctx.project_id)
        wanted = params.segmenter
        if wanted == "active":  # (a job submitted through the API names the id already)
            wanted = s.execute(
                select(Segmenter.id).where(Segmenter.project_id == ctx.project_id, Segmenter.active)
            ).scalar()
        seg = None if wanted is None else s.get(Segmenter, wanted)
        if project is None or seg is None or seg.project_id != project.id:
            raise JobInputError(f"segmenter {params.segmenter} is not a model of this project")
        stmt = select(Image).where(Image.project_id == project.id).order_by(Image.id)
        if params.image_ids:
            stmt = stmt.where(Image.id.in_(params.image_ids))
        images = list(s.execute(stmt).scalars())
        category = (project.categories or ["dlo"])[0]
        s.expunge_all()
        return seg, images, category


def _reviewed(ctx: JobContext, image_ids: list[int]) -> dict[int, list[np.ndarray]]:
    """The masks of these images a prediction must not repeat, decoded: the segmenter's
    reviewed ones (accepted or rejected) and the other masks that are not rejected (an
    instance's or annotation's DLO already has its mask: a second one would be a second DLO in
    the export)."""
    out: dict[int, list[np.ndarray]] = {}
    with ctx.runtime.session_factory() as s:
        for i in range(0, len(image_ids), 500):
            rows = s.execute(
                select(Mask.image_id, Mask.rle).where(
                    Mask.image_id.in_(image_ids[i : i + 500]),
                    or_(
                        and_(Mask.source == SOURCE, Mask.review.in_(("accepted", "rejected"))),
                        and_(Mask.source != SOURCE, Mask.review != "rejected"),
                    ),
                )
            ).all()
            for image_id, rle in rows:
                out.setdefault(image_id, []).append(decode_rle(rle))
    return out


def _given(mask: np.ndarray) -> np.ndarray:
    """A view's loader for the fit: its segmenter mask (what `MaskSnapCorrector` reads)."""
    return mask


def fit_views(
    ctx: JobContext, images: list[Image], fg: dict[int, np.ndarray]
) -> list[tuple[int | None, list[Any], list[Any], list[tuple[int, Any, np.ndarray]], float]]:
    """What the 3D instances are fitted to, by recording: (recording id, its instances in
    the robot frame, their rows, its posed views of the job's images with a segmenter mask:
    (image id, intrinsics, T_robot_camera), its table height); only recordings with an
    instance and at least MIN_FIT_VIEWS such views."""
    out = []
    with ctx.runtime.session_factory() as s:
        project = s.get_one(Project, ctx.project_id)
        cams = s.execute(select(Camera).where(Camera.project_id == project.id)).scalars()
        cameras = {c.id: camera_intrinsics(c) for c in cams}
        rows = list(
            s.execute(
                select(Instance).where(Instance.project_id == project.id).order_by(Instance.id)
            ).scalars()
        )
        for rid, calib in calibrations_by_recording(s, project).items():
            mine = [r for r in rows if r.recording_id == rid]
            T_fc = np.asarray(calib["T_flange_camera"], dtype=np.float64)
            views = [
                (im.id, cameras[im.camera_id], np.asarray(im.T_robot_flange, float) @ T_fc)
                for im in images
                if im.recording_id == rid
                and im.camera_id in cameras
                and im.T_robot_flange is not None
                and fg.get(im.id) is not None
                and fg[im.id].any()
            ]
            if mine and len(views) >= MIN_FIT_VIEWS:
                insts = centrelines_in_robot_frame(mine, calib)
                out.append((rid, insts, mine, views, float(calib["table_z"])))
    return out


def fit_instances(
    ctx: JobContext, images: list[Image], fg: dict[int, np.ndarray]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Fit each recording's 3D instances to the segmenter's masks across its posed views:
    the multi-view refinement with the masks as its observations (`MaskSnapCorrector`), the
    pen touches its priors -> (the Refinement rows' values, what the result says of each)."""
    from workers.labeling.mask_snap import MaskSnapCorrector
    from workers.labeling.refine_options import RefineOptions
    from workers.labeling.views import LazyView, correct_and_refine
    from workers.viewing.scene import refinement_record

    records: list[dict[str, Any]] = []
    summary: list[dict[str, Any]] = []
    for rid, insts, _rows, views, table_z in fit_views(ctx, images, fg):
        lazy = [LazyView(intr, T, partial(_given, fg[i])) for i, intr, T in views]
        try:
            res = correct_and_refine(
                lazy,
                insts,
                MaskSnapCorrector(),
                rounds=2,
                extra_rounds=0,
                options=RefineOptions(table_z=table_z),
            )
        except (ValueError, np.linalg.LinAlgError) as exc:  # (the masks stay stored)
            summary.append({"recording_id": rid, "views": len(views), "error": str(exc)})
            continue
        record = refinement_record(res, [v[0] for v in views], [v[2] for v in views])
        record["info"] = {**record["info"], "fitted_to": SOURCE}
        records.append(record)
        summary.append(
            {
                "recording_id": rid,
                "views": len(views),
                "instances": len(insts),
                "fallback": res.fallback,
                "inlier_fraction": float(res.inlier_fraction),
            }
        )
    return records, summary


def run_prelabel(ctx: JobContext, params: LabelJobParams) -> dict[str, Any]:
    """Run the segmenter on the images and store its masks (see the module's docstring)."""
    t0 = time.perf_counter()
    seg, images, category = _inputs(ctx, params)
    settings = ctx.runtime.settings
    reviewed = _reviewed(ctx, [im.id for im in images])
    common = dict(
        project_id=ctx.project_id,
        source=SOURCE,
        category=category,
        origin="machine",
        correction=SOURCE,
        model=f"segmenter:{seg.id}",
        weights_sha256=seg.sha256,
        job_id=ctx.job_id,
    )
    rows: list[dict[str, Any]] = []
    fg: dict[int, np.ndarray] = {}
    unreadable: dict[str, str] = {}
    again = 0
    for k, im in enumerate(images):
        try:
            rgb = decode_rgb(read_bytes(settings.images_dir, im.storage_key))
        except (FileNotFoundError, ImageRejected) as exc:
            unreadable[str(im.id)] = str(exc)
            continue
        predicted = predict_instances(settings, seg, rgb)
        if predicted:  # (what the 3D instances are fitted to: every DLO pixel it found)
            fg[im.id] = np.logical_or.reduce([np.asarray(p.mask, bool) for p in predicted])
        found, n_again = new_predictions(predicted, reviewed.get(im.id, []))
        again += n_again
        for rank, p in enumerate(found):
            rle = encode_rle(np.asarray(p.mask, dtype=bool))
            rows.append(
                dict(
                    common,
                    image_id=im.id,
                    rle=rle,
                    area=rle_area(rle),
                    bbox=rle_bbox(rle),
                    score=float(p.score),
                    info={"segmenter_id": seg.id, "rank": rank},
                )
            )
        ctx.progress(0.02 + 0.9 * (k + 1) / max(1, len(images)), f"image {k + 1}/{len(images)}")
    ctx.progress(0.97, "fitting the 3D instances to the masks")
    records, fitted = fit_instances(ctx, images, fg)
    with ctx.runtime.session_factory.begin() as s:
        ctx.fenced(s)  # (only the attempt that owns the job writes)
        for record in records:
            s.add(Refinement(project_id=ctx.project_id, job_id=ctx.job_id, **record))
        rows, skipped = keep_present(s, rows, {"image_id": Image})
        if skipped:
            ctx.report["skipped"] = skipped
        ids = [im.id for im in images]
        for i in range(0, len(ids), 500):
            s.execute(
                delete(Mask).where(
                    Mask.image_id.in_(ids[i : i + 500]),
                    Mask.source == SOURCE,
                    Mask.origin == "machine",
                    Mask.review == "pending",
                )
            )
        s.add_all([Mask(**row) for row in rows])
    seconds = time.perf_counter() - t0
    return {
        "images": len(images),
        "masks": len(rows),
        "segmenter": seg.id,
        "model": common["model"],
        "weights_sha256": seg.sha256,
        "not_again": again,
        "fitted": fitted,
        "unreadable": unreadable,
        "seconds": round(seconds, 3),
        "images_per_s": round(len(images) / max(seconds, 1e-9), 2),
    }
