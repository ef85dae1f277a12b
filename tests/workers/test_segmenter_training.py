"""workers.training.segmenter: a tiny training run learns, is reproducible with its seed, and
the instance IoU metric matches masks one to one."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.segmenter import InstancePrediction, SegmenterPredictor
from workers.synth.scene import make_single_image
from workers.training.segmenter import (
    SegmenterTrainOptions,
    TrainSample,
    instance_iou,
    instance_ious,
    split_train_val,
    train_segmenter,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def samples() -> list[TrainSample]:
    out = []
    for s in range(6):
        rgb, gt, _ = make_single_image(
            3800 + s, n_dlos=2, image_size=(256, 144), diameter_range=(0.008, 0.014)
        )
        out.append(TrainSample(rgb, [m for m in gt if m.sum() > 30]))
    return out


def test_instance_iou_matches_one_to_one():
    a = np.zeros((10, 10), bool)
    a[:5] = True
    b = ~a
    assert instance_iou([b, a], [a, b]) == 1.0
    assert instance_ious([InstancePrediction(a, 0.9)], [a, b]) == [1.0, 0.0]
    half = a.copy()
    half[:, 5:] = False
    assert instance_iou([half], [a]) == pytest.approx(0.5)
    assert instance_iou([], []) == 1.0 and instance_iou([a], []) == 0.0


def test_split_is_deterministic_and_by_image():
    tr, va = split_train_val(10, 0.2, seed=3)
    assert (tr, va) == split_train_val(10, 0.2, seed=3)
    assert len(va) == 2 and sorted(tr + va) == list(range(10))
    assert split_train_val(10, 0.2, seed=4) != (tr, va)


def test_tiny_training_improves_validation_iou(samples):
    opts = SegmenterTrainOptions(
        epochs=10,
        input_long_side=160,
        crop_px=64,
        crops_per_image=4,
        batch=4,
        lr=6e-3,
        val_fraction=0.34,
        width=8,
        embed_dim=4,
        seed=0,
    )
    rows = []
    res = train_segmenter(samples, opts, progress=rows.append)
    assert [r["epoch"] for r in rows] == list(range(1, 11))
    assert set(rows[0]) >= {"epoch", "epochs", "train_loss", "val_loss", "val_iou"}
    assert res.metrics["val_iou"] > res.metrics["untrained_val_iou"] + 0.1
    assert res.curve[-1]["train_loss"] < res.curve[0]["train_loss"]
    m = res.manifest
    assert m["data"]["images"] == 6 and m["data"]["val_images"] == 2
    assert m["net"] == {"width": 8, "embed_dim": 4} and len(m["weights_sha256"]) == 64
    pred = SegmenterPredictor.from_state(res.state_dict, m, device="cpu")
    out = pred(samples[m["data"]["val_indices"][0]].rgb, min_area_px=20)
    assert out and out[0].mask.shape == (144, 256)


def test_same_seed_same_curve_and_stop(samples):
    opts = SegmenterTrainOptions(
        epochs=2,
        input_long_side=128,
        crop_px=64,
        crops_per_image=1,
        batch=2,
        width=4,
        embed_dim=2,
        val_fraction=0.34,
        seed=5,
    )
    a = train_segmenter(samples, opts)
    b = train_segmenter(samples, opts)
    keys = ("train_loss", "val_loss")
    assert [[r[k] for k in keys] for r in a.curve] == [[r[k] for k in keys] for r in b.curve]
    assert a.manifest["weights_sha256"] == b.manifest["weights_sha256"]
    stopped = train_segmenter(samples, opts, should_stop=lambda: True)
    assert len(stopped.curve) == 1 and stopped.metrics["stopped"] == "should_stop"
