"""The `train-segmenter` job: train a DLO instance segmenter on the project's current masks
(`backend.services.segmenters.training_masks`) and store it as a new model version.

It reads the images, builds one training sample per image (its masks), trains
(`workers.training.segmenter.train_segmenter`: the split into train and validation, the
augmentation and the best checkpoint are the trainer's), reports each epoch as the job's
progress (its message: epoch, losses, validation IoU) and writes the weights to storage and a
`segmenters` row: manifest (data, options, metrics, hashes), metrics and curve.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import cv2
import numpy as np

from backend.imaging import ImageRejected, decode_rgb
from backend.jobs.context import JobCancelled, JobContext, JobInputError
from backend.schemas_segmenter import TrainSegmenterParams
from backend.services.segmenters import (
    add_segmenter,
    finite_json,
    image_rows,
    no_training_data,
    store_model,
    training_masks,
)
from backend.storage import read_bytes
from workers.labeling.coco import decode_rle

log = logging.getLogger("dlolab.jobs.segmenter")

READ_BAND = (0.0, 0.08)  # the job's progress while it reads the images
TRAIN_BAND = (0.08, 0.97)  # ... while it trains (by epoch)
CANCEL_CHECK_S = 0.5  # the trainer asks after every batch; the database is asked this often


def downscaled(rgb: np.ndarray, masks: list[np.ndarray], long_side: int) -> tuple[Any, list[Any]]:
    """An image (H, W, 3) and its (H, W) bool masks at most `long_side` px on the longer side
    (INTER_AREA; a mask pixel is kept where at least half of it was the DLO's): what the job
    holds in memory for the trainer, which brings every image to its input size anyway."""
    h, w = rgb.shape[:2]
    if max(h, w) <= long_side:
        return rgb, masks
    s = long_side / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    return small, [
        cv2.resize(m.astype(np.float32), size, interpolation=cv2.INTER_AREA) >= 0.5 for m in masks
    ]


def epoch_message(row: dict[str, Any]) -> str:
    """A trainer's progress row -> the job's message: "epoch 3/10: train loss 0.41, val loss
    0.45, val IoU 0.62"."""

    def num(key: str, label: str, fmt: str) -> str:
        v = row.get(key)
        return f"{label} {v:{fmt}}" if isinstance(v, int | float) and v == v else ""

    parts = [
        num("train_loss", "train loss", ".4f"),
        num("val_loss", "val loss", ".4f"),
        num("val_iou", "val IoU", ".3f"),
    ]
    head = f"epoch {row.get('epoch')}/{row.get('epochs')}"
    return head + ": " + ", ".join(p for p in parts if p)


class _Stopper:
    """`should_stop` for the trainer: whether the job was cancelled, asked of the database at
    most every CANCEL_CHECK_S (the trainer asks after every batch). A lost job raises JobLost
    through it at once."""

    def __init__(self, ctx: JobContext) -> None:
        self.ctx = ctx
        self.cancelled = False
        self._asked = -1e9

    def __call__(self) -> bool:
        now = time.monotonic()
        if not self.cancelled and now - self._asked >= CANCEL_CHECK_S:
            self._asked = now
            try:
                self.ctx.check_cancelled()
            except JobCancelled:
                self.cancelled = True
        return self.cancelled


def read_samples(
    ctx: JobContext, params: TrainSegmenterParams
) -> tuple[list[Any], list[int], dict[str, Any]]:
    """The training samples (one per image: its masks), the image ids in their order, and the
    manifest's "data" (image and mask ids, counts, images left out and why)."""
    from workers.training.segmenter import TrainSample

    assert ctx.project_id is not None
    with ctx.runtime.session_factory() as s:
        data = training_masks(s, ctx.project_id, params.min_score, params.image_ids)
        reason = no_training_data(data, params.min_score)
        if reason is not None:
            raise JobInputError(reason)
        images = image_rows(s, sorted(data.masks))
        wanted = [
            (
                i,
                images[i].storage_key,
                [m.rle for m in data.masks[i]],
                [m.id for m in data.masks[i]],
            )
            for i in sorted(data.masks)
            if i in images
        ]
        described = {
            "min_score": params.min_score,
            "counts": dict(data.counts),
            "left_out": {str(k): v for k, v in sorted(data.left_out.items())},
        }
    keep_side = 2 * params.input_size
    samples, image_ids, mask_ids, unreadable = [], [], {}, {}
    for k, (image_id, key, rles, ids) in enumerate(wanted):
        try:
            rgb = decode_rgb(read_bytes(ctx.runtime.settings.images_dir, key))
        except (FileNotFoundError, ImageRejected) as exc:
            unreadable[str(image_id)] = f"its stored file does not read: {exc}"
            continue
        masks = [decode_rle(r) for r in rles]
        if any(m.shape != rgb.shape[:2] for m in masks):
            unreadable[str(image_id)] = "a mask's size is not the image's"
            continue
        rgb, masks = downscaled(rgb, masks, keep_side)
        samples.append(TrainSample(rgb=rgb, masks=masks))
        image_ids.append(image_id)
        mask_ids[str(image_id)] = ids
        lo, hi = READ_BAND
        ctx.progress(
            lo + (hi - lo) * (k + 1) / len(wanted), f"reading images {k + 1}/{len(wanted)}"
        )
    if not samples:
        raise JobInputError("no training image could be read: " + "; ".join(unreadable.values()))
    described.update(image_ids=image_ids, mask_ids=mask_ids, unreadable=unreadable)
    return samples, image_ids, described


def run_train_segmenter(ctx: JobContext) -> dict[str, Any]:
    """Train on the project's masks; a new model version (the project's first is made active)
    -> {"model_id", "metrics", ...}. A cancelled job stores nothing."""
    from workers.training.segmenter import SegmenterTrainOptions, train_segmenter

    if ctx.project_id is None:
        raise JobInputError("a train-segmenter job needs a project")
    t0 = time.perf_counter()
    params = TrainSegmenterParams.model_validate(ctx.params)
    samples, image_ids, data = read_samples(ctx, params)
    options = SegmenterTrainOptions(
        epochs=params.epochs,
        input_long_side=params.input_size,
        crop_px=params.crop_px,
        crops_per_image=params.crops_per_image,
        val_fraction=params.val_fraction,
        seed=params.seed,
        max_minutes=params.max_minutes,
    )
    lo, hi = TRAIN_BAND

    def progress(row: dict[str, Any]) -> None:
        done = float(row.get("epoch", 0)) / max(1.0, float(row.get("epochs") or params.epochs))
        ctx.progress(lo + (hi - lo) * done, epoch_message(row))

    stopper = _Stopper(ctx)
    ctx.progress(lo, f"training on {len(samples)} images")
    trained = train_segmenter(samples, options, progress=progress, should_stop=stopper)
    if stopper.cancelled:
        raise JobCancelled()
    manifest = dict(trained.manifest)
    trainer_data = dict(manifest.get("data") or {})
    val_idx = trainer_data.pop("val_indices", [])
    data["val_image_ids"] = [image_ids[i] for i in val_idx]
    data["train_image_ids"] = [i for k, i in enumerate(image_ids) if k not in set(val_idx)]
    manifest["data"] = {**trainer_data, **data}
    manifest["job"] = {"id": ctx.job_id, "params": params.model_dump()}
    manifest["project_id"] = ctx.project_id
    manifest = finite_json(manifest)
    metrics, curve = finite_json(dict(trained.metrics)), finite_json(list(trained.curve))
    key, sha = store_model(ctx.runtime.settings, trained.state_dict, manifest)
    with ctx.runtime.session_factory.begin() as s:
        ctx.fenced(s)  # (only the attempt that owns the job writes the version)
        row = add_segmenter(
            s,
            project_id=ctx.project_id,
            job_id=ctx.job_id,
            name=params.name,
            storage_key=key,
            sha256=sha,
            manifest={**manifest, "sha256": sha},
            metrics=metrics,
            curve=curve,
        )
        if not params.name:
            row.name = f"segmenter {row.id}"
        model_id, active = row.id, row.active
    log.info("segmenter.trained job_id=%s model_id=%s sha256=%s", ctx.job_id, model_id, sha)
    return {
        "model_id": model_id,
        "metrics": metrics,
        "active": active,
        "images": len(samples),
        "masks": sum(len(v) for v in data["mask_ids"].values()),
        "val_images": len(data["val_image_ids"]),
        "weights_sha256": sha,
        "seconds": round(time.perf_counter() - t0, 3),
    }
