"""Benchmark of the DLO segmenter (models.segmenter, workers.training.segmenter): trained on weak
labels vs on the ground truth of the same images, scored on images neither ever saw.

Two columns, each (a) weak labels and (b) ground-truth masks of the same training images, the
same options and seed, one throwaway model each (never shipped):
- synthetic: training recordings are workers.synth.scene scenes of seeds TRAIN_SEED + k (pen
  touches with operator error, a believed calibration off by CALIB_ERROR); (a) their labels are
  what DLO-WSL makes of the pen touches alone (`label_image` with the shipped corrector, no
  clicks); the test views are scenes of seeds TEST_SEED + k (a range no other bench, test or
  training set uses).
- mBEST: trained on ../shared/peerdata/mBEST ids 0-19 (S1-S3); (a) each rod's labels from
  clicks along it, one per 50 px at least (8-12, as bench/corrector.py places them), all shifted
  4 px to one side plus 1.5 px jitter, corrected by the service's corrector (`correct_clicks`);
  tested on ../shared/peerdata/mBEST_eval ids 20-39.
Scores: mean instance IoU (each true DLO against the prediction Hungarian-matched to it; 0 where
none) at the test image's resolution; (a)/(b) the deliverable's ratio (target >= 0.9).
Speed: training seconds per model, and images/s of inference (forward + instance grouping) at
960x540, wall clock with the machine's threads and per CPU second on one thread (a shared
machine's wall clock swings with its load; one thread's CPU time hardly does).
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from bench.corrector import centreline_pieces, draw_mask, make_clicks, peerdata_dir
from models.segmenter import SegmenterPredictor
from workers.training.segmenter import (
    SegmenterTrainOptions,
    TrainSample,
    instance_ious,
    train_segmenter,
)

TRAIN_SEED = 610_000  # training recordings' scene seeds: TRAIN_SEED + k
TEST_SEED = 620_000  # held-out scenes' seeds: TEST_SEED + k (used nowhere else)
CALIB_ERROR = (0.6, 0.004)  # (deg, m): the believed calibrations' error, as bench/label_job.py
OPERATOR_ERROR_M = 0.002
SCENE_KW: dict[str, Any] = dict(
    n_dlos=3, image_size=(960, 540), diameter_range=(0.005, 0.012), length_range=(0.25, 0.6)
)
MIN_AREA_PX = 50  # true instances smaller than this are not scored / not trained on


def bench_options(**overrides: Any) -> SegmenterTrainOptions:
    """The bench's training options: a few CPU minutes per model on two cores."""
    kw: dict[str, Any] = dict(
        epochs=16,
        input_long_side=320,
        crop_px=128,
        crops_per_image=3,
        batch=8,
        lr=4e-3,
        val_fraction=0.15,
        width=16,
        embed_dim=8,
        seed=0,
        max_minutes=60.0,  # a cap, not a budget: the epochs decide (a loaded machine is slower)
    )
    kw.update(overrides)
    return SegmenterTrainOptions(**kw)


# ----------------------------------------------------------------------------- data


def synthetic_data(
    n_train_scenes: int, n_test_scenes: int, n_views: int, corrector: Any
) -> tuple[list[TrainSample], list[TrainSample], list[tuple[np.ndarray, list[np.ndarray]]], dict]:
    """(weak train samples, ground-truth train samples of the same views, test views
    [(rgb, true masks)], label stats). Weak: DLO-WSL's masks from the pen touches alone."""
    from workers.labeling.masks import mask_iou
    from workers.labeling.pipeline import Instance3D, label_image
    from workers.synth.scene import make_scene

    weak, gt, label_ious = [], [], []
    t_label = 0.0
    for k in range(n_train_scenes):
        sc = make_scene(
            TRAIN_SEED + k,
            n_views=n_views,
            operator_error_m=OPERATOR_ERROR_M,
            calib_error=CALIB_ERROR,
            **SCENE_KW,
        )
        insts = [
            Instance3D(d.id, sc.centreline_believed(j), d.diameter_m) for j, d in enumerate(sc.dlos)
        ]
        for i in range(sc.n_views):
            rgb = sc.image(i)
            truth = sc.gt_masks(i)
            t0 = time.perf_counter()
            out = label_image(
                image_shape=sc.intrinsics.shape,
                intr=sc.intrinsics,
                T_robot_camera=sc.T_robot_camera_believed(i),
                instances=insts,
                annotations=[],
                image=rgb,
                correct=corrector,
            )
            t_label += time.perf_counter() - t0
            got = {o.source_id: o.mask for o in out}
            wm = [got[d.id] for d in sc.dlos if d.id in got and got[d.id].sum() >= MIN_AREA_PX]
            tm = [m for m in truth if m.sum() >= MIN_AREA_PX]
            for j, d in enumerate(sc.dlos):
                if truth[j].sum() >= MIN_AREA_PX:
                    label_ious.append(mask_iou(got.get(d.id, np.zeros_like(truth[j])), truth[j]))
            weak.append(TrainSample(rgb, wm))
            gt.append(TrainSample(rgb, tm))
    test = []
    for k in range(n_test_scenes):
        sc = make_scene(TEST_SEED + k, n_views=n_views, **SCENE_KW)
        for i in range(sc.n_views):
            test.append((sc.image(i), [m for m in sc.gt_masks(i) if m.sum() >= MIN_AREA_PX]))
    stats = {
        "train_images": len(weak),
        "test_images": len(test),
        "train_seeds": [TRAIN_SEED, TRAIN_SEED + n_train_scenes - 1],
        "test_seeds": [TEST_SEED, TEST_SEED + n_test_scenes - 1],
        "weak_label_iou": round(float(np.mean(label_ious)), 4),
        "label_seconds": round(t_label, 1),
    }
    return weak, gt, test, stats


def read_mbest(root: Path, ids: range) -> list[tuple[str, np.ndarray, list[np.ndarray]]]:
    """mBEST S1-S3 images of the given ids -> [(name, rgb, instance masks >= MIN_AREA_PX)]."""
    out = []
    for s in ("S1", "S2", "S3"):
        for n in ids:
            jp = root / s / "images" / f"img{n}.jpg"
            if not jp.exists():
                continue
            rgb = cv2.cvtColor(cv2.imread(str(jp)), cv2.COLOR_BGR2RGB)
            lab = cv2.imread(str(root / s / "labels_png" / f"img{n}.png"), cv2.IMREAD_UNCHANGED)
            masks = [lab == k for k in range(1, int(lab.max()) + 1)]
            out.append((f"{s}/img{n}", rgb, [m for m in masks if m.sum() >= MIN_AREA_PX]))
    return out


def click_labels(
    rgb: np.ndarray, masks: list[np.ndarray], corrector: Any, rng: np.random.Generator
) -> tuple[list[np.ndarray], float]:
    """One image's weak masks: per DLO, clicks along its centreline pieces (8-12, at least one
    per 50 px, all shifted 4 px to one side + 1.5 px jitter, as bench/corrector.py places them)
    through the service's `correct_clicks` (labelling spline + corrector), drawn at the corrected
    widths. -> (masks, seconds in the corrector)."""
    from workers.labeling.correction.corrector import correct_clicks

    prepared = corrector.prepare(rgb)
    out, secs = [], 0.0
    for mask in masks:
        pieces = [p for p in centreline_pieces(mask) if len(p) >= 2]
        if not pieces:
            continue
        lens = np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in pieces])
        width = float(mask.sum() / lens.sum())
        n_total = max(int(rng.integers(8, 13)), int(np.ceil(lens.sum() / 50.0)))
        side = float(rng.choice([-1.0, 1.0]))
        m = np.zeros(mask.shape, bool)
        for p, L in zip(pieces, lens, strict=True):
            clicks = make_clicks(p, max(2, int(round(n_total * L / lens.sum()))), side, rng)
            t0 = time.perf_counter()
            uv, w = correct_clicks(corrector, prepared, clicks, width)[:2]
            secs += time.perf_counter() - t0
            m |= draw_mask(uv, w, mask.shape)
        if m.sum() >= MIN_AREA_PX:
            out.append(m)
    return out, secs


def mbest_data(
    root: Path, train_ids: range, test_ids: range, corrector: Any, seed: int = 0
) -> tuple[list[TrainSample], list[TrainSample], list[tuple[np.ndarray, list[np.ndarray]]], dict]:
    """(weak train samples, ground-truth train samples, test [(rgb, true masks)], label stats)."""
    rng = np.random.default_rng(seed)
    weak, gt, label_ious, secs = [], [], [], 0.0
    for _, rgb, masks in read_mbest(root / "mBEST", train_ids):
        wm, dt = click_labels(rgb, masks, corrector, rng)
        secs += dt
        label_ious += instance_ious(wm, masks)
        weak.append(TrainSample(rgb, wm))
        gt.append(TrainSample(rgb, masks))
    test = [(rgb, m) for _, rgb, m in read_mbest(root / "mBEST_eval", test_ids)]
    stats = {
        "train_images": len(weak),
        "test_images": len(test),
        "train_ids": [train_ids.start, train_ids.stop - 1],
        "test_ids": [test_ids.start, test_ids.stop - 1],
        "weak_label_iou": round(float(np.mean(label_ious)), 4) if label_ious else None,
        "label_seconds": round(secs, 1),
    }
    return weak, gt, test, stats


# ----------------------------------------------------------------------------- scoring


def score(predictor: SegmenterPredictor, test: list[tuple[np.ndarray, list[np.ndarray]]]) -> float:
    """Mean instance IoU over every true instance of the test images."""
    ious: list[float] = []
    for rgb, masks in test:
        ious += instance_ious(predictor(rgb), masks)
    return round(float(np.mean(ious)), 4) if ious else float("nan")


def inference_speed(predictor: SegmenterPredictor, images: list[np.ndarray]) -> dict[str, float]:
    """Images/s of predictor(rgb) (forward + grouping) at 960x540: wall clock with the
    machine's threads, and 1 / CPU seconds per image on one thread."""
    imgs = [cv2.resize(im, (960, 540), interpolation=cv2.INTER_AREA) for im in images]
    predictor(imgs[0])  # warm-up
    t0 = time.perf_counter()
    for im in imgs:
        predictor(im)
    wall = (time.perf_counter() - t0) / len(imgs)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        c0 = time.process_time()
        for im in imgs:
            predictor(im)
        cpu = (time.process_time() - c0) / len(imgs)
    finally:
        torch.set_num_threads(threads)
    return {
        "images_per_s_wall": round(1.0 / wall, 2),
        "threads": threads,
        "images_per_s_one_core_cpu": round(1.0 / cpu, 2),
    }


def _train_and_score(
    samples: list[TrainSample],
    test: list[tuple[np.ndarray, list[np.ndarray]]],
    options: SegmenterTrainOptions,
) -> tuple[dict[str, Any], SegmenterPredictor]:
    res = train_segmenter(samples, options)
    pred = SegmenterPredictor.from_state(res.state_dict, res.manifest)
    return {
        "mean_instance_iou": score(pred, test),
        "val_iou": res.metrics["val_iou"],
        "best_epoch": res.metrics["best_epoch"],
        "train_seconds": res.metrics["train_seconds"],
    }, pred


def _column(weak, gt, test, stats, options) -> tuple[dict[str, Any], SegmenterPredictor]:
    a, pred = _train_and_score(weak, test, options)
    b, _ = _train_and_score(gt, test, options)
    ratio = a["mean_instance_iou"] / b["mean_instance_iou"] if b["mean_instance_iou"] else None
    col = {
        **stats,
        "a_weak_labels": a,
        "b_ground_truth": b,
        "ratio_a_over_b": round(ratio, 4) if ratio is not None else None,
        "target_ratio": 0.9,
    }
    return col, pred


def bench(
    *,
    n_train_scenes: int = 24,
    n_test_scenes: int = 6,
    n_views: int = 2,
    mbest_train_ids: range = range(0, 20),
    mbest_test_ids: range = range(20, 40),
    options: dict[str, Any] | None = None,
    threads: int | None = None,
    columns: tuple[str, ...] = ("synthetic", "mbest"),
) -> dict[str, Any]:
    """The `segmenter` section: the issue's table (synthetic and mBEST; (a) weak labels vs (b)
    ground truth; mean instance IoU, ratio), training seconds, inference images/s."""
    from workers.labeling.correction.corrector import load_default_corrector

    if threads:
        torch.set_num_threads(int(threads))
    opts = bench_options(**(options or {}))
    corrector = load_default_corrector()
    t0 = time.perf_counter()
    out: dict[str, Any] = {"options": asdict(opts), "torch_threads": torch.get_num_threads()}
    if "synthetic" in columns:
        weak, gt, test, stats = synthetic_data(n_train_scenes, n_test_scenes, n_views, corrector)
        out["synthetic"], pred = _column(weak, gt, test, stats, opts)
        out["inference_960x540"] = inference_speed(pred, [rgb for rgb, _ in test[:6]])
        out["inference_960x540"]["input_long_side"] = opts.input_long_side
    root = peerdata_dir()
    if "mbest" not in columns:
        pass
    elif (root / "mBEST").is_dir() and (root / "mBEST_eval").is_dir():
        data = mbest_data(root, mbest_train_ids, mbest_test_ids, corrector)
        out["mbest"], _ = _column(*data, opts)
    else:
        out["mbest"] = {"skipped": f"no mBEST / mBEST_eval under {root}"}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--train-scenes", type=int, default=24)
    ap.add_argument("--test-scenes", type=int, default=6)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--mbest-train", type=int, default=20, help="ids 0..N-1 of each set")
    ap.add_argument("--mbest-test", type=int, default=20, help="ids 20..20+N-1 of each set")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--columns", default="synthetic,mbest", help="synthetic, mbest or both")
    a = ap.parse_args()
    print(
        json.dumps(
            bench(
                n_train_scenes=a.train_scenes,
                n_test_scenes=a.test_scenes,
                n_views=a.views,
                mbest_train_ids=range(0, a.mbest_train),
                mbest_test_ids=range(20, 20 + a.mbest_test),
                options={"epochs": a.epochs} if a.epochs else None,
                threads=a.threads,
                columns=tuple(a.columns.split(",")),
            ),
            indent=2,
        )
    )
