"""Tests of the column corrector network: shapes, decoding, checkpoints, shipped weights."""

import hashlib
import json

import numpy as np
import pytest
import torch

from models.corrector import (
    DEFAULT_WEIGHTS,
    CorrectorConfig,
    build_corrector,
    decode_columns,
    load_corrector,
    normalise_crops,
    save_checkpoint,
)


def test_output_shape_per_column():
    cfg = CorrectorConfig()
    net = build_corrector(cfg).eval()
    x = normalise_crops(torch.rand(5, 3, cfg.crop_size, cfg.crop_size) * 255)
    with torch.no_grad():
        y = net(x)
    assert y.shape == (5, cfg.crop_size)
    assert torch.isfinite(y).all()


def test_bad_config_rejected():
    with pytest.raises(ValueError, match="config"):
        build_corrector(CorrectorConfig(crop_size=50))


def test_decode_subpixel_peak():
    s = 48
    j = torch.arange(s, dtype=torch.float32)
    logits = -0.5 * ((j - 17.3) / 1.0) ** 2
    col, conf = decode_columns(logits[None].repeat(2, 1))
    assert abs(float(col[0]) - 17.3) < 0.15
    assert 0.9 < float(conf[0]) <= 1.0
    flat_col, flat_conf = decode_columns(torch.zeros(1, s))
    assert float(flat_conf[0]) < 0.2


def test_window_scales_with_width():
    cfg = CorrectorConfig()
    assert cfg.window_px(1.0) == cfg.window_min_px
    assert cfg.window_px(10.0) == pytest.approx(10.0 * cfg.window_factor)
    assert cfg.window_px(1000.0) == cfg.window_max_px
    w = cfg.window_px(np.array([1.0, 10.0]))
    assert w.shape == (2,)


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    net = build_corrector().eval()
    man = save_checkpoint(net, tmp_path / "c.pt", manifest={"seed": 3})
    net2, man2 = load_corrector(tmp_path / "c.pt")
    assert man2["weights_sha256"] == man["weights_sha256"]
    assert man2["seed"] == 3
    x = normalise_crops(torch.rand(3, 3, 48, 48) * 255)
    with torch.no_grad():
        a, b = net(x), net2(x)
    # weights are stored in float16: predictions agree closely
    assert torch.allclose(a, b, atol=0.05)
    assert (a.argmax(1) == b.argmax(1)).all()


def test_load_missing_raises(tmp_path):
    with pytest.raises(ValueError, match="path"):
        load_corrector(tmp_path / "nope.pt")


@pytest.mark.usefixtures("shipped_weights")
def test_shipped_weights_match_manifest():
    man = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    sha = hashlib.sha256(DEFAULT_WEIGHTS.read_bytes()).hexdigest()
    assert man["weights_sha256"] == sha
    assert DEFAULT_WEIGHTS.stat().st_size < 5 * 2**20
    net, man2 = load_corrector()
    assert man2["weights_sha256"] == sha
    assert man2["data_sources"]["real_photos_used_for_training"] is False


def test_rows_config_shapes_and_round_trip(tmp_path):
    """A network that sees only the centre rows (what ships): (B, 3, R, S) -> (B, S), saved and
    loaded with its row count."""
    cfg = CorrectorConfig(channels=(8, 16, 32, 48), crop_rows=24)
    net = build_corrector(cfg).eval()
    x = normalise_crops(torch.rand(4, 3, 24, cfg.crop_size) * 255)
    with torch.no_grad():
        y = net(x)
    assert y.shape == (4, cfg.crop_size)
    save_checkpoint(net, tmp_path / "r.pt")
    net2, _ = load_corrector(tmp_path / "r.pt")
    assert net2.config.rows == 24 and net2.config.channels == (8, 16, 32, 48)
    with torch.no_grad():
        assert (net2(x).argmax(1) == y.argmax(1)).all()
    with pytest.raises(ValueError, match="crop_rows"):
        build_corrector(CorrectorConfig(crop_rows=20))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("channels_last", [True, False])
def test_inference_ops_match_training_ops(dtype, channels_last):
    """In eval mode the row pooling and the max pooling take faster routes (a matrix product,
    element-wise maxima of strided views); they give the training-mode ops' logits."""
    from models.corrector import fold_batchnorm

    net, _ = load_corrector()
    net = fold_batchnorm(net)  # BatchNorm folded: train() changes nothing but the routes
    net.enc.to(dtype)
    g = torch.Generator().manual_seed(3)
    x = torch.randn(7, 3, net.config.rows, net.config.crop_size, generator=g).to(dtype)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        fast = net.eval()(x)
        reference = net.train()(x)
    assert fast.shape == reference.shape == (7, net.config.crop_size)
    assert fast.dtype == reference.dtype == torch.float32
    torch.testing.assert_close(fast, reference, rtol=1e-5, atol=1e-5)
    assert not torch.equal(fast, torch.zeros_like(fast))


def test_int8_encoder_follows_the_float_encoder_and_refuses_what_it_cannot_take():
    """int8_calibration -> Int8Encoder: each scale's activations close to float32's, the
    network's columns close too; an encoder with its BatchNorms, or qparams of another
    encoder, are refused."""
    from models.corrector import Int8Encoder, fold_batchnorm, int8_calibration

    if "x86" not in torch.backends.quantized.supported_engines:
        pytest.skip("no int8 engine")
    torch.manual_seed(0)
    net = fold_batchnorm(build_corrector(CorrectorConfig(channels=(8, 16, 32, 48), crop_rows=24)))
    x = normalise_crops(torch.rand(64, 3, 24, 48) * 255)
    qp = int8_calibration(net.enc, x)
    assert len(qp["convs"]) == 8 and all(s > 0 and 0 <= z <= 127 for s, z in qp["convs"])
    assert qp == int8_calibration(net.enc, x)  # deterministic
    q = Int8Encoder(net.enc, qp)
    with torch.no_grad():
        for a, b in zip(net.enc(x), q(x), strict=True):
            assert a.shape == b.shape and b.dtype == torch.float32
            assert (a - b).abs().mean() < 0.05 * a.abs().mean() + 1e-6
    with pytest.raises(ValueError, match="BatchNorm"):
        Int8Encoder(build_corrector(CorrectorConfig()).enc, qp)
    with pytest.raises(ValueError, match="qparams"):
        Int8Encoder(net.enc, {"input": qp["input"], "convs": qp["convs"][:-1]})


def test_shipped_int8_calibration_is_recorded_with_its_validation():
    man = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    int8 = man["int8"]
    assert len(int8["convs"]) == 2 * len(man["config"]["channels"])
    assert int8["calibration_crops"]["real_photos_used"] is False
    v = int8["validation"]
    # the int8 encoder's validation error is that of float32's (within 0.05 px)
    assert abs(v["int8"]["val_err_px_mean"] - v["float32"]["val_err_px_mean"]) < 0.05
    assert v["float32"]["val_err_px_mean"] == pytest.approx(
        man["metrics"]["val_err_px_mean"], abs=0.01
    )


def test_int8_encoder_is_packed_for_onednn_whatever_the_global_engine():
    """torch's "x86" engine packs int8 convs for fbgemm on CPUs without AVX512-VNNI (3x
    slower here); Int8Encoder packs them for oneDNN and leaves the global engine as it was."""
    from models.corrector import INT8_ENGINE, Int8Encoder, fold_batchnorm

    engines = torch.backends.quantized
    if not {INT8_ENGINE, "fbgemm"} <= set(engines.supported_engines):
        pytest.skip("no oneDNN / fbgemm int8 engine")
    net, man = load_corrector()
    net = fold_batchnorm(net)
    qp = man["int8"]
    g = torch.Generator().manual_seed(1)  # smooth random crops (pixel noise: no difference)
    x = torch.rand(64, 3, 6, 12, generator=g) * 255
    x = normalise_crops(torch.nn.functional.interpolate(x, size=(24, 48), mode="bilinear"))
    before = engines.engine
    try:
        engines.engine = INT8_ENGINE
        reference = Int8Encoder(net.enc, qp)
        engines.engine = "fbgemm"
        ours = Int8Encoder(net.enc, qp)
        assert engines.engine == "fbgemm"  # restored
        import models.corrector as corrector

        corrector.INT8_ENGINE = "fbgemm"
        try:
            fbgemm = Int8Encoder(net.enc, qp)
        finally:
            corrector.INT8_ENGINE = INT8_ENGINE
    finally:
        engines.engine = before
    with torch.no_grad():
        a, b, c = reference(x), ours(x), fbgemm(x)
    assert all(torch.equal(u, v) for u, v in zip(a, b, strict=True))
    assert not all(torch.equal(u, w) for u, w in zip(a, c, strict=True))  # (it can tell)
