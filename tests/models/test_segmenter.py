"""models.segmenter: shapes, the grouping post-process, save/load, and the TorchScript export
giving the predictor's masks."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from models.segmenter import (
    InstancePrediction,
    SegmenterNet,
    SegmenterPredictor,
    export_torchscript,
    group_instances,
    load_segmenter,
    save_segmenter,
    segmenter_bytes,
)

torch.set_num_threads(1)


def _predictor(seed: int = 0, long_side: int = 96) -> SegmenterPredictor:
    torch.manual_seed(seed)
    net = SegmenterNet(width=4, embed_dim=3)
    with torch.no_grad():  # a foreground everywhere, so the grouping has pixels to group
        net.head_fg.bias.fill_(2.0)
    manifest = {"net": net.config(), "input_long_side": long_side}
    return SegmenterPredictor(net.eval(), manifest, device="cpu")


def test_net_shapes_and_config():
    net = SegmenterNet(width=4, embed_dim=5)
    logits, emb = net(torch.rand(2, 3, 48, 64))
    assert logits.shape == (2, 1, 48, 64) and emb.shape == (2, 5, 48, 64)
    assert net.config() == {"width": 4, "embed_dim": 5}


def test_predictor_works_at_the_images_resolution():
    pred = _predictor()
    rgb = np.random.default_rng(0).integers(0, 255, (75, 130, 3), dtype=np.uint8)
    prob, emb = pred.forward(rgb)
    assert prob.shape == (75, 130) and emb.shape == (3, 75, 130)
    pred.set_image(rgb)
    out = pred.predict(min_area_px=10)
    assert out and all(isinstance(p, InstancePrediction) for p in out)
    assert all(p.mask.shape == (75, 130) and p.mask.dtype == bool for p in out)
    assert all(0.0 <= p.score <= 1.0 for p in out)
    with pytest.raises(ValueError, match="rgb"):
        pred.set_image(rgb[..., 0])


def test_group_instances_splits_two_embedding_clusters():
    prob = np.zeros((20, 30), np.float32)
    emb = np.zeros((2, 20, 30), np.float32)
    prob[5, :] = prob[:, 10] = 0.9  # two crossing lines
    emb[0, 5, :] = 3.0  # the row's pixels (crossing included) in one cluster
    emb[1, :, 10] = 3.0
    emb[:, 5, 10] = (3.0, 0.0)
    got = group_instances(prob, emb, min_area_px=5)
    assert len(got) == 2
    row = np.zeros((20, 30), bool)
    row[5, :] = True
    col = np.zeros((20, 30), bool)
    col[:, 10] = True
    col[5, 10] = False
    assert sorted(int(g.mask.sum()) for g in got) == [19, 30]
    assert any(np.array_equal(g.mask, row) for g in got)
    assert any(np.array_equal(g.mask, col) for g in got)
    assert group_instances(np.zeros((4, 4)), np.zeros((2, 4, 4))) == []


def test_save_load_roundtrip_gives_the_same_masks(tmp_path):
    pred = _predictor(1)
    rgb = np.random.default_rng(1).integers(0, 255, (64, 80, 3), dtype=np.uint8)
    save_segmenter(tmp_path / "s.pt", pred.net.state_dict(), pred.manifest)
    for loaded in (
        load_segmenter(tmp_path / "s.pt"),
        load_segmenter(segmenter_bytes(pred.net.state_dict(), pred.manifest)),
    ):
        a, b = pred(rgb, min_area_px=5), loaded(rgb, min_area_px=5)
        assert len(a) == len(b) > 0
        assert all(np.array_equal(x.mask, y.mask) for x, y in zip(a, b, strict=True))


def test_torchscript_export_gives_the_predictors_masks():
    pred = _predictor(2, long_side=80)
    rgb = np.random.default_rng(2).integers(0, 255, (90, 120, 3), dtype=np.uint8)
    buf = io.BytesIO()
    export_torchscript(pred, buf)
    buf.seek(0)
    ts = torch.jit.load(buf).eval()
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        prob, emb = ts(x)
    assert prob.shape == (1, 1, 90, 120)
    cell = group_instances(prob[0, 0].numpy(), emb[0].numpy(), min_area_px=5)
    ours = pred(rgb, min_area_px=5)
    assert len(cell) == len(ours) > 0
    for a, b in zip(cell, ours, strict=True):
        inter = (a.mask & b.mask).sum()
        assert inter / max((a.mask | b.mask).sum(), 1) > 0.99
